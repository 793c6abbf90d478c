"""Figures of merit of the simulator's profiles: the paper bench's protocol corners and a
survey of the demo room, so the chosen numbers can be checked and reported.

Run ``python -m space.sim.figures [--renderer main|alt]`` to print them.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

import numpy as np

from space.geometry import Pose
from space.sim.scene import Emitter
from space.sim.sessions import bench_emitter, bench_pose, make_camera

# (distance m, exposure s, current mA): the corners of the paper's protocol.
PAPER_CORNERS = (
    (2.0, 0.011, 5.0),
    (2.5, 0.012, 7.0),
    (4.0, 0.012, 7.0),
    (6.0, 0.009, 5.0),
    (6.0, 0.011, 5.0),
    (6.0, 0.002, 5.0),
    (4.0, 0.002, 3.0),
)
ROOM_SIZE_M = (6.0, 5.0, 3.0)
ROOM_CAMERAS_M = ((0.2, 0.2, 2.8), (5.8, 0.2, 2.8), (5.8, 4.8, 2.8), (0.2, 4.8, 2.8))
ROOM_LOOK_AT_M = (3.0, 2.5, 0.0)
ROOM_EXPOSURES_S = (0.002, 0.009, 0.010, 0.011)


def _peak(image: np.ndarray, pixel: np.ndarray, half: int) -> tuple[int, int]:
    """Highest grey level and number of pixels at the top code within ``half`` of ``pixel``."""
    u, v = round(float(pixel[0])), round(float(pixel[1]))
    h, w = image.shape
    window = image[max(v - half, 0) : min(v + half + 1, h), max(u - half, 0) : min(u + half + 1, w)]
    top = np.iinfo(image.dtype).max
    return int(window.max()), int(np.count_nonzero(window == top))


def paper_corners(renderer: str = "main", profile: str = "paper", seed: int = 7) -> list[dict]:
    """Peak grey level (full-frame capture) at each of :data:`PAPER_CORNERS`."""
    R, t = bench_pose()
    cam = make_camera(renderer, profile, seed, R, t)
    rows = []
    for distance, exposure, current in PAPER_CORNERS:
        frame = cam.capture([bench_emitter(distance, current)], exposure, 0)
        truth = frame.truth[0]
        peak, saturated = _peak(frame.image, truth.pixel_px, 50)
        rows.append(
            {
                "distance_m": distance,
                "exposure_s": exposure,
                "current_ma": current,
                "peak_grey": peak,
                "saturated_px": saturated,
                "electrons": truth.electrons,
                "blur_diameter_px": truth.blur_diameter_px,
            }
        )
    return rows


def room_positions(step_m: float = 1.0, heights_m: Sequence[float] = (0.1, 0.5)) -> np.ndarray:
    """(N, 3) m grid of IRED positions over the demo room's floor."""
    xs = np.arange(step_m / 2, ROOM_SIZE_M[0], step_m)
    ys = np.arange(step_m / 2, ROOM_SIZE_M[1], step_m)
    return np.array([(x, y, h) for x in xs for y in ys for h in heights_m])


def room_survey(
    renderer: str = "main", profile: str = "room", current_ma: float = 5.0, seed: int = 5
) -> list[dict]:
    """Per camera and exposure: how the upward IREDs of :func:`room_positions` image."""
    rows = []
    for index, position in enumerate(ROOM_CAMERAS_M):
        pose = Pose.look_at(position, ROOM_LOOK_AT_M)
        cam = make_camera(
            renderer, profile, seed + index, pose.R_world_from_cam, pose.t_world_from_cam
        )
        for exposure in ROOM_EXPOSURES_S:
            peaks, saturated, distances, theta_c, theta_e = [], 0, [], [], []
            for p in room_positions():
                frame = cam.capture([Emitter(p, (0, 0, 1), current_ma)], exposure, full_frame=False)
                truth = frame.truth[0]
                if not truth.in_image:
                    continue
                peak, sat = _peak(frame.image, truth.pixel_px, 4)
                peaks.append(peak)
                saturated += sat > 0
                distances.append(truth.distance_m)
                theta_c.append(math.degrees(truth.theta_c_rad))
                theta_e.append(math.degrees(truth.theta_e_rad))
            rows.append(
                {
                    "camera": f"cam{index}",
                    "exposure_s": exposure,
                    "visible": len(peaks),
                    "positions": len(room_positions()),
                    "distance_m": (min(distances), max(distances)),
                    "theta_c_deg_max": max(theta_c),
                    "theta_e_deg": (min(theta_e), max(theta_e)),
                    "peak_grey_min_median_max": (
                        min(peaks),
                        float(np.median(peaks)),
                        max(peaks),
                    ),
                    "saturated_spots": saturated,
                }
            )
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--renderer", default="main", choices=("main", "alt"))
    args = parser.parse_args(argv)
    print(f"paper protocol corners ({args.renderer} renderer, full frames)")
    for r in paper_corners(args.renderer):
        print(
            f"  {r['distance_m']:.1f} m {1e3 * r['exposure_s']:4.0f} ms {r['current_ma']:.0f} mA: "
            f"peak grey {r['peak_grey']:3d}, saturated px {r['saturated_px']}, "
            f"{r['electrons']:9.0f} e-, blur {r['blur_diameter_px']:.1f} px"
        )
    print(f"room survey ({args.renderer} renderer, IREDs pointing up at 5 mA)")
    for r in room_survey(args.renderer):
        lo, med, hi = r["peak_grey_min_median_max"]
        print(
            f"  {r['camera']} {1e3 * r['exposure_s']:4.0f} ms: {r['visible']}/{r['positions']} "
            f"in view, d {r['distance_m'][0]:.1f}-{r['distance_m'][1]:.1f} m, "
            f"θc ≤ {r['theta_c_deg_max']:.0f}°, θe {r['theta_e_deg'][0]:.0f}-"
            f"{r['theta_e_deg'][1]:.0f}°, peak grey {lo}/{med:.0f}/{hi}, "
            f"saturated {r['saturated_spots']}"
        )


if __name__ == "__main__":
    main()
