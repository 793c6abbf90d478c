"""``space bench paper``: the paper's protocol end to end in simulation, through frame folders.

1. Inverse response from a simulated exposure stack (its own seed).
2. Calibration captures at 250, 300, 350, 400 cm × t_n = 3..12 ms against t_r = 2 ms × three
   drive currents (another seed), fitted to eq. 4.
3. Experiment 1 (200–380 cm) and experiment 2 (400–600 cm) in 20 cm steps, t_r = 2 ms and
   t_n = 9, 10, 11 ms at the middle current (a third seed), measured with eq. 5.

Only frame folders pass between the simulator and the estimator.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from space.calibfile import CameraCalibration, MeasureSettings, write_calibration
from space.calibration.radiometric import RadiometricCalibration, calibrate_radiometric
from space.calibration.response import estimate_from_folder
from space.frames import read_frame_folder
from space.measure import BracketMeasurement, measure_folder
from space.sim.sessions import render_distance_series, render_response_stack

CALIBRATION_DISTANCES_M = (2.5, 3.0, 3.5, 4.0)
CALIBRATION_EXPOSURES_S = tuple(np.round(np.arange(2, 13) * 1e-3, 6))
CURRENTS_MA = (3.0, 5.0, 7.0)
TEST_CURRENT_MA = 5.0
TEST_EXPOSURES_S = (0.002, 0.009, 0.010, 0.011)
EXPERIMENT1_M = tuple(np.round(np.arange(200, 381, 20) / 100, 2))
EXPERIMENT2_M = tuple(np.round(np.arange(400, 601, 20) / 100, 2))

# The paper's Tables 1 and 2: real cm -> (estimated cm, abs err cm, rel err %).
PAPER_TABLE1 = {
    200: (204.4, 4.4, 2.2), 220: (223.5, 3.5, 1.6), 240: (245.1, 5.1, 2.1),
    260: (262.7, 2.7, 1.0), 280: (284.0, 4.0, 1.4), 300: (306.0, 6.0, 2.0),
    320: (327.5, 7.5, 2.3), 340: (345.6, 5.6, 1.6), 360: (367.7, 7.7, 2.1),
    380: (387.6, 7.6, 2.0),
}  # fmt: skip
PAPER_TABLE2 = {
    400: (412.2, 12.2, 3.1), 420: (425.6, 5.6, 1.3), 440: (452.6, 12.6, 2.9),
    460: (487.5, 27.5, 6.0), 480: (495.1, 15.1, 3.1), 500: (508.3, 8.3, 1.7),
    520: (543.1, 23.1, 4.4), 540: (567.5, 27.5, 5.1), 560: (568.0, 8.0, 1.4),
    580: (595.1, 15.1, 2.6), 600: (615.7, 15.7, 2.6),
}  # fmt: skip


BUDGET_DISTANCES_M = (2.0, 3.0, 4.0, 5.0, 6.0)


@dataclass(frozen=True)
class PaperBench:
    experiment1: list[dict]
    experiment2: list[dict]
    calibration: RadiometricCalibration
    response_residual: float
    profile: str
    renderer: str
    budget: list[dict] | None = None

    def to_json(self) -> dict:
        m = self.calibration.model
        return {
            "profile": self.profile,
            "renderer": self.renderer,
            "experiment1": self.experiment1,
            "experiment2": self.experiment2,
            "calibration": {
                **dict(zip(("k1", "k3", "k5", "k6"), (float(x) for x in m.k), strict=True)),
                "rms_residual": m.rms_residual,
                "rel_rms_residual": m.rel_model_sigma,
                "samples": len(self.calibration.samples.dt_s),
            },
            "figure2": self.calibration.figure2(2.5),
            "response_residual_rms": self.response_residual,
            **({"budget": self.budget} if self.budget is not None else {}),
            "max_rel_err_pct": {
                "experiment1": max(r["rel_err_pct"] for r in self.experiment1),
                "experiment2": max(r["rel_err_pct"] for r in self.experiment2),
            },
        }


def _rows(results: list[BracketMeasurement]) -> list[dict]:
    rows = []
    for r in results:
        real = 100 * float(r.true_distance_m)
        est = None if r.distance_m is None else 100 * r.distance_m
        err = None if est is None else abs(est - real)
        rows.append(
            {
                "real_cm": round(real, 3),
                "estimated_cm": None if est is None else round(est, 3),
                "abs_err_cm": None if err is None else round(err, 3),
                "rel_err_pct": float("inf") if err is None else round(100 * err / real, 4),
                "sigma_cm": None if r.sigma_m is None else round(100 * r.sigma_m, 3),
                "flags": list(r.flags),
            }
        )
    return rows


def run_paper_bench(
    workdir: Path | None = None,
    *,
    profile: str = "paper",
    renderer: str = "main",
    seed: int = 2009,
    settings: MeasureSettings | None = None,
    budget_repeats: int = 0,
) -> PaperBench:
    """Run the whole protocol; frame folders and calibration files go to ``workdir``.

    With ``budget_repeats`` > 0, that many brackets at each of 2–6 m split the error into its
    systematic part (mean error) and its statistical part (scatter), beside the mean σ the
    estimator reports.
    """
    settings = settings or MeasureSettings()
    with tempfile.TemporaryDirectory(prefix="space-bench-") as tmp:
        root = Path(workdir) if workdir else Path(tmp)
        common = {"profile": profile, "renderer": renderer}
        stack = render_response_stack(root / "stack", seed=seed + 1, **common)
        response_fit = estimate_from_folder(stack)
        calib_dir = render_distance_series(
            root / "calibration",
            seed=seed + 2,
            distances_m=CALIBRATION_DISTANCES_M,
            currents_ma=CURRENTS_MA,
            exposures_s=CALIBRATION_EXPOSURES_S,
            **common,
        )
        calibration = calibrate_radiometric(
            read_frame_folder(calib_dir), response_fit.response, settings
        )
        calib = CameraCalibration(
            camera="cam0",
            response=response_fit.response,
            response_info={
                "method": response_fit.method,
                "residual_rms": response_fit.residual_rms,
            },
            radiometric=calibration.model,
            radiometric_info={"samples": len(calibration.samples.dt_s)},
            settings=settings,
        )
        write_calibration(root / "cam0.toml", calib)
        tables = []
        for i, distances in enumerate((EXPERIMENT1_M, EXPERIMENT2_M)):
            folder = render_distance_series(
                root / f"experiment{i + 1}",
                seed=seed + 3 + i,
                distances_m=distances,
                currents_ma=(TEST_CURRENT_MA,),
                exposures_s=TEST_EXPOSURES_S,
                **common,
            )
            tables.append(_rows(measure_folder(read_frame_folder(folder), calib)))
        budget = None
        if budget_repeats > 0:
            folder = render_distance_series(
                root / "budget",
                seed=seed + 5,
                distances_m=BUDGET_DISTANCES_M,
                currents_ma=(TEST_CURRENT_MA,),
                exposures_s=TEST_EXPOSURES_S,
                repeats=budget_repeats,
                **common,
            )
            budget = _budget(measure_folder(read_frame_folder(folder), calib))
    return PaperBench(
        experiment1=tables[0],
        experiment2=tables[1],
        calibration=calibration,
        response_residual=response_fit.residual_rms,
        profile=profile,
        renderer=renderer,
        budget=budget,
    )


def _budget(results: list[BracketMeasurement]) -> list[dict]:
    rows = []
    for d in sorted({float(r.true_distance_m) for r in results}):
        got = [r for r in results if r.true_distance_m == d and r.distance_m is not None]
        est = np.array([r.distance_m for r in got])
        sig = np.array([r.sigma_m for r in got])
        rows.append(
            {
                "real_cm": round(100 * d, 3),
                "brackets": len(got),
                "mean_err_pct": round(100 * (est.mean() - d) / d, 4),
                "std_pct": round(100 * est.std(ddof=1) / d, 4) if len(got) > 1 else None,
                "mean_sigma_pct": round(100 * sig.mean() / d, 4),
            }
        )
    return rows


def _fmt(x: float | None, spec: str) -> str:
    return "   —  " if x is None else format(x, spec)


def format_report(bench: PaperBench) -> str:
    """Tables 1 and 2 in the paper's columns beside the paper's figures, and Figure 2's data."""
    lines = [
        f"space bench paper — profile {bench.profile!r}, renderer {bench.renderer!r}",
        "",
    ]
    for title, rows, paper in (
        ("Table 1 — experiment 1 (200–380 cm)", bench.experiment1, PAPER_TABLE1),
        ("Table 2 — experiment 2 (400–600 cm)", bench.experiment2, PAPER_TABLE2),
    ):
        lines += [
            title,
            f"{'Real (cm)':>9} {'Est. (cm)':>10} {'Abs. Err. (cm)':>14} {'Rel. Err. (%)':>13}"
            f" {'σ (cm)':>7} │ {'paper Est.':>10} {'Abs.':>5} {'Rel. %':>6}",
        ]
        for r in rows:
            p = paper.get(round(r["real_cm"]), (None, None, None))
            lines.append(
                f"{r['real_cm']:9.0f} {_fmt(r['estimated_cm'], '10.1f')} "
                f"{_fmt(r['abs_err_cm'], '14.2f')} {r['rel_err_pct']:13.2f} "
                f"{_fmt(r['sigma_cm'], '7.2f')} │ {_fmt(p[0], '10.1f')} {_fmt(p[1], '5.1f')} "
                f"{_fmt(p[2], '6.1f')}" + (f"  {','.join(r['flags'])}" if r["flags"] else "")
            )
        worst = max(r["rel_err_pct"] for r in rows)
        paper_worst = max(v[2] for v in paper.values())
        lines += [f"max relative error: {worst:.2f} % (paper: {paper_worst:.1f} %)", ""]
    if bench.budget:
        lines += [
            "Error budget — repeated brackets per distance (systematic vs statistical)",
            f"{'Real (cm)':>9} {'brackets':>8} {'mean err %':>10} {'scatter %':>9} "
            f"{'reported σ %':>12}",
        ]
        for row in bench.budget:
            lines.append(
                f"{row['real_cm']:9.0f} {row['brackets']:8d} {row['mean_err_pct']:10.3f} "
                f"{_fmt(row['std_pct'], '9.3f')} {row['mean_sigma_pct']:12.3f}"
            )
        lines.append("")
    m = bench.calibration.model
    k1, k3, k5, k6 = m.k
    lines += [
        f"Calibration: k1={k1:.6g} k3={k3:.6g} k5={k5:.6g} k6={k6:.6g}; "
        f"{len(bench.calibration.samples.dt_s)} samples, rms residual {m.rms_residual:.3g} "
        f"({100 * m.rel_model_sigma:.3f} % relative); response fit rms "
        f"{bench.response_residual:.3g}",
        "",
        "Figure 2 — ΔE_r against Δt at 250 cm (measured, modelled)",
        f"{'I (mA)':>7} {'Δt (ms)':>8} {'measured':>12} {'modelled':>12} {'diff %':>7}",
    ]
    for row in bench.calibration.figure2(2.5):
        diff = 100 * (row["measured"] - row["modelled"]) / row["modelled"]
        lines.append(
            f"{row['current_ma']:7.1f} {1e3 * row['dt_s']:8.1f} {row['measured']:12.6g} "
            f"{row['modelled']:12.6g} {diff:7.3f}"
        )
    return "\n".join(lines)
