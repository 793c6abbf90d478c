"""The viewer's default layout of a room's recording: the room in 3D with the status log,
the camera views and the plots.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from space.viz.names import CAPTURE_TIMELINE, path_part
from space.viz.scene import Scene


def blueprint(scene: Scene) -> rrb.Blueprint:
    """The default layout: the room in 3D with the status log below it, the camera views in
    a grid, and the four plots."""
    x, y, z = scene.size_m
    eye = rrb.archetypes.EyeControls3D(
        position=(x * 0.5, -0.8 * y, 2.1 * z),
        look_target=(x * 0.5, y * 0.5, 0.0),
        eye_up=(0.0, 0.0, 1.0),
    )
    room_view = rrb.Spatial3DView(
        origin="world", name=f"room {scene.room} (m, Z up)", eye_controls=eye
    )
    camera_views = [
        rrb.Spatial2DView(
            origin=f"world/cameras/{path_part(c.model.id)}",
            name=f"{c.model.id} ({c.pose_source})",
            visual_bounds=rrb.VisualBounds2D(
                x_range=(0.0, float(c.model.intrinsics.width)),
                y_range=(0.0, float(c.model.intrinsics.height)),
            ),
        )
        for c in scene.cameras
    ]
    legend = rrb.PlotLegend(corner="LeftTop")
    cameras_axis = rrb.ScalarAxis(range=(0.0, len(scene.cameras) + 0.5))
    plots = [
        rrb.TimeSeriesView(
            origin="plots/cameras",
            name="cameras per robot",
            axis_y=cameras_axis,
            plot_legend=legend,
        ),
        rrb.TimeSeriesView(
            origin="plots/residual_px", name="reprojection residual (px)", plot_legend=legend
        ),
        rrb.TimeSeriesView(
            origin="plots/latency_ms", name="latency capture → position (ms)", plot_legend=legend
        ),
        rrb.TimeSeriesView(
            origin="plots/error_mm", name="error against truth (mm)", plot_legend=legend
        ),
    ]
    left = rrb.Vertical(
        room_view, rrb.TextLogView(origin="logs", name="status"), row_shares=[5.0, 1.0]
    )
    right = rrb.Vertical(
        rrb.Grid(*camera_views, grid_columns=2) if camera_views else rrb.TextLogView(),
        rrb.Grid(*plots, grid_columns=2),
        row_shares=[1.0, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3.0, 2.0]),
        rrb.TimePanel(timeline=CAPTURE_TIMELINE),
        collapse_panels=True,
    )
