"""The paper's protocol end to end (``space bench paper``) meets the product's targets.

Experiment 1 ≤ 1.0 % and experiment 2 ≤ 2.5 % maximum relative error with the paper profile's
non-idealities on, from the main renderer and from the independent second renderer; the
noise-free profile ≤ 0.1 %, where chain and model must agree.
"""

import json
import subprocess
import sys

import pytest

from space.apps.bench.paper import EXPERIMENT1_M, EXPERIMENT2_M, run_paper_bench


@pytest.mark.slow
@pytest.mark.parametrize(
    ("profile", "renderer", "limit1_pct", "limit2_pct"),
    [("paper", "main", 1.0, 2.5), ("paper", "alt", 1.0, 2.5), ("noise_free", "main", 0.1, 0.1)],
)
def test_paper_protocol_targets(profile, renderer, limit1_pct, limit2_pct):
    bench = run_paper_bench(profile=profile, renderer=renderer, seed=31)
    report = bench.to_json()
    assert [r["real_cm"] for r in report["experiment1"]] == pytest.approx(
        [100 * d for d in EXPERIMENT1_M]
    )
    assert [r["real_cm"] for r in report["experiment2"]] == pytest.approx(
        [100 * d for d in EXPERIMENT2_M]
    )
    assert report["max_rel_err_pct"]["experiment1"] <= limit1_pct
    assert report["max_rel_err_pct"]["experiment2"] <= limit2_pct
    # Figure 2's data: every calibration sample at 250 cm, for three currents.
    assert len(report["figure2"]) == 30
    assert {row["current_ma"] for row in report["figure2"]} == {3.0, 5.0, 7.0}


@pytest.mark.slow
def test_bench_json_shape(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "space.apps.cli",
            "bench",
            "paper",
            "--json",
            "--profile",
            "noise_free",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    report = json.loads(proc.stdout)
    row = report["experiment1"][0]
    assert {"real_cm", "estimated_cm", "abs_err_cm", "rel_err_pct"} <= row.keys()
    assert {"k1", "k3", "k5", "k6", "rms_residual"} <= report["calibration"].keys()
