"""``space bench fusion``: its scoring finds errors and swaps that are there, a short run gives
every figure with its baseline, and the real chain (rendered frames through calibrated camera
steps) runs and is scored."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from space.apps.bench import fusion as bench
from space.config import load_room
from space.fusion.step import FusionStep, camera_models
from space.messages import Position

KEYS = (
    "rmse_multi_m",
    "rmse_multi_dlt_m",
    "rel_err_single_pct",
    "identity_swaps",
    "observations_per_s",
    "latency_p50_ms",
    "latency_p99_ms",
)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> dict:
    room = bench.synthetic_room(load_room(bench.EXAMPLE_ROOM), tmp_path_factory.mktemp("bench"))
    cameras = camera_models(room)
    traffic = bench.synthetic_observations(room, cameras, 5.0, seed=3)
    truth_at = bench.robot_truth(room, bench.SYNTHETIC_START_S)
    frames = []
    for _, obs in traffic:
        truth = truth_at(obs.timestamp_ns)
        pixels, visible = cameras[obs.camera].project(np.array(list(truth.values())))
        pixels[~visible] = np.nan
        frames.append(bench.Frame(obs, dict(zip(truth, pixels, strict=True))))
    return {"room": room, "cameras": cameras, "frames": frames, "truth_at": truth_at}


def score(synthetic: dict, wrap=None, *, baseline: bool = False) -> dict:
    step = FusionStep(synthetic["room"], synthetic["cameras"])
    fused = step if wrap is None else (lambda obs: wrap(obs, step(obs)))
    centres = {c: m.centre_m for c, m in synthetic["cameras"].items()}
    scorer = bench.Scorer(fused, synthetic["cameras"], centres, synthetic["truth_at"])
    for frame in synthetic["frames"]:
        scorer.feed(frame)
    if baseline:
        scorer.baseline()
    return scorer.score.to_json()


@pytest.mark.slow
def test_scoring_sees_an_offset_and_a_swap_that_are_there(synthetic: dict) -> None:
    clean = score(synthetic, baseline=True)
    assert clean["rmse_multi_m"] < 0.005 and clean["identity_swaps"] == 0
    assert 0 < clean["rmse_multi_dlt_m"] < 0.02 and clean["dlt_points"] > 100
    assert 0 < clean["rmse_multi_snapshot_m"] < 0.02

    def shifted(obs, positions: list[Position]) -> list[Position]:
        return [dataclasses.replace(p, position_m=np.add(p.position_m, (0.0, 0.0, 0.02)))
                for p in positions]  # fmt: skip

    offset = score(synthetic, shifted)
    assert offset["rmse_multi_m"] == pytest.approx(math.hypot(0.02, clean["rmse_multi_m"]), 0.2)
    swap_after = synthetic["frames"][len(synthetic["frames"]) // 2].obs.timestamp_ns
    names = {"alpha": "charlie", "charlie": "alpha"}

    def swapped(obs, positions: list[Position]) -> list[Position]:
        if obs.timestamp_ns < swap_after:
            return positions
        return [dataclasses.replace(p, robot=names.get(p.robot, p.robot)) for p in positions]

    swaps = score(synthetic, swapped)
    assert swaps["identity_swaps"] == 2  # alpha took charlie's place and charlie alpha's
    assert swaps["mislabelled_positions"] > 30


@pytest.mark.slow
def test_positions_are_counted_by_the_cameras_they_name(synthetic: dict) -> None:
    clean = score(synthetic)
    assert clean["multi_positions"] > 100

    def named(cameras):
        def wrap(obs, positions: list[Position]) -> list[Position]:
            return [dataclasses.replace(p, cameras=cameras) for p in positions]

        return wrap

    one = score(synthetic, named(("cam0",)))
    assert one["multi_positions"] == 0 and one["single_positions"] >= clean["multi_positions"]
    none = score(synthetic, named(()))
    assert none["multi_positions"] == none["single_positions"] == 0
    assert none["bound_positions"] == clean["bound_positions"]


@pytest.mark.slow
def test_a_short_run_gives_every_figure_beside_its_baseline(tmp_path: Path) -> None:
    result = bench.run_fusion_bench(
        duration_s=6.0, single_s=4.0, latency_s=2.0, real_s=0.0, repeats=1, workdir=tmp_path
    )
    assert set(KEYS) <= set(result)
    json.dumps(result)
    assert result["rmse_multi_m"] < 0.005
    assert result["rmse_multi_dlt_m"] > 0
    assert 0 < result["rel_err_single_pct"] < 1.5
    assert result["identity_swaps"] == 0
    synthetic = result["synthetic"]
    assert synthetic["single_positions"] > 50 and synthetic["multi_positions"] > 300
    throughput = result["throughput"]
    assert result["observations_per_s"] == throughput["tracker_per_cpu_s"] > 0
    assert throughput["node_path_per_cpu_s"] > 0 and throughput["codec_per_cpu_s"] > 0
    # The node path's parts one observation at a time, hot: each a share of the whole path.
    hot = throughput["hot"]
    per_observation_ms = 1e3 * throughput["spots"] / throughput["node_path_per_wall_s"]
    per_observation_ms /= throughput["brackets"]
    assert set(hot) == {"decode_p50_ms", "fuse_p50_ms", "publish_p50_ms"}
    assert all(0 < v < 3 * per_observation_ms for v in hot.values())
    # The same parts, each observation after the node's idle time: never cheaper than hot.
    paused = throughput["after_pause"]
    assert paused.pop("pause_s") == 0.01 and set(paused) == set(hot)
    assert sum(paused.values()) > 0.8 * sum(hot.values())
    latency = result["latency"]
    for leg in ("node", "relay", "floor"):
        assert latency[leg]["samples"] > 50 and latency[leg]["exit_code"] == 0
        assert 0 < latency[leg]["p50_ms"] <= latency[leg]["p99_ms"] <= latency[leg]["max_ms"]
    # The floor is the node without its fusion step: its step a small part of the node's.
    floor_step_ms = latency["floor"]["stages"]["fuse"]["p50_ms"]
    assert floor_step_ms < 0.5 * latency["node"]["stages"]["fuse"]["p50_ms"]
    assert latency["floor_p99_ratio"] == latency["floor"]["p99_ms"] / latency["relay"]["p99_ms"]
    assert latency["floor"]["dropped"] == {}
    for leg in ("node", "relay", "floor"):
        received = latency[leg]["received"]
        assert latency[leg]["unstamped"] == 0 and received["samples"] == latency[leg]["samples"]
        # A position is published before it is received one hop further.
        assert latency[leg]["p50_ms"] < received["p50_ms"]
    assert latency["node"]["dropped"] == {}
    assert (result["latency_p50_ms"], result["latency_p99_ms"]) == (
        latency["node"]["p50_ms"],
        latency["node"]["p99_ms"],
    )
    assert result["real_chain"] is None
    text = bench.format_fusion_bench(result)
    for words in ("DLT", "1 camera", "identity swaps", "association + update", "relay", "p99",
                  "floor / relay"):  # fmt: skip
        assert words in text


@pytest.mark.slow
def test_the_real_chain_renders_calibrated_observations_and_scores_them(
    room_calibration, tmp_path: Path
) -> None:
    result = bench.run_real_chain(room_calibration, tmp_path, real_s=1.0, single_s=0.0)
    assert result["observations"] > 30 and result["positions"] > 20
    assert result["dlt_points"] > 30
    assert result["rmse_multi_dlt_m"] < 0.02  # calibrated cameras, correct association
    assert result["identity_swaps"] == 0
    assert not (tmp_path / "real").exists()  # the calibrated room was used as it is


def test_command_arguments() -> None:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--json", "--real-s", "0", "--latency-s", "5"])
    assert args.json and args.real_s == 0 and args.latency_s == 5 and args.duration_s == 60
