"""Draw a lane graph to a PNG: lane surfaces, shaded junctions, signals, numbered spawn points and a route."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vlmrl.core.graph import LaneGraph
from vlmrl.maps.routing import RoutePlan

METRES_PER_INCH = 22.0
MAX_FIGURE_INCHES = 24.0


def lane_outline(graph: LaneGraph, lane: int) -> np.ndarray:
    """Closed polygon (n,2) of a lane's surface: the right edge forward, then the left edge back."""
    lo, hi = graph.lane_start[lane], graph.lane_start[lane + 1]
    centre, yaw, half = graph.points[lo:hi], graph.point_yaw[lo:hi], graph.point_width[lo:hi, None] / 2
    right = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    return np.concatenate([centre + half * right, (centre - half * right)[::-1]])


def junction_hulls(graph: LaneGraph) -> dict[int, np.ndarray]:
    """Convex hull of the surfaces of each junction's connectors: the junction area."""
    from scipy.spatial import ConvexHull

    hulls = {}
    for junction in np.unique(graph.lane_junction[graph.lane_junction >= 0]):
        outline = np.concatenate(
            [lane_outline(graph, i) for i in np.flatnonzero(graph.lane_junction == junction).tolist()]
        )
        hulls[int(junction)] = outline[ConvexHull(outline).vertices]
    return hulls


def render_map(graph: LaneGraph, out: Path, route: RoutePlan | None = None, title: str | None = None) -> Path:
    """Write the picture; y grows downward as in CARLA's left-handed frame, so the town looks as in CARLA."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    xmin, ymin, xmax, ymax = graph.bounds
    pad = 10.0
    scale = min(1.0 / METRES_PER_INCH, MAX_FIGURE_INCHES / max(xmax - xmin + 2 * pad, ymax - ymin + 2 * pad))
    fig, ax = plt.subplots(figsize=((xmax - xmin + 2 * pad) * scale + 1, (ymax - ymin + 2 * pad) * scale + 1))
    outlines = [lane_outline(graph, i) for i in range(graph.n_lanes)]
    ax.add_collection(PolyCollection(outlines, facecolors="#c9c9c9", edgecolors="none", zorder=1))
    hulls = junction_hulls(graph)
    ax.add_collection(
        PolyCollection(
            list(hulls.values()), facecolors="#f3b65a55", edgecolors="#d08a1c", linewidths=0.8, zorder=2
        )
    )
    for junction, hull in hulls.items():
        cx, cy = hull.mean(axis=0)
        ax.text(cx, cy, f"J{junction}", fontsize=5, color="#9a5d00", ha="center", va="center", zorder=6)
    centres = [graph.lane_points(i) for i in range(graph.n_lanes)]
    in_junction = graph.lane_junction >= 0
    ax.add_collection(
        LineCollection(
            [c for c, j in zip(centres, in_junction, strict=True) if not j],
            colors="#ffffff",
            linewidths=0.6,
            zorder=3,
        )
    )
    ax.add_collection(
        LineCollection(
            [c for c, j in zip(centres, in_junction, strict=True) if j],
            colors="#8a8a8a",
            linewidths=0.4,
            zorder=3,
        )
    )
    _draw_direction_arrows(ax, graph)
    if len(graph.signals):
        ax.scatter(
            graph.signals[:, 0],
            graph.signals[:, 1],
            s=14,
            marker="s",
            c="#d62728",
            zorder=7,
            label="traffic light",
        )
    if route is not None:
        ax.plot(
            route.waypoints[:, 0], route.waypoints[:, 1], color="#1f5fd6", linewidth=2.4, alpha=0.85, zorder=8
        )
        (start_x, start_y), (goal_x, goal_y) = route.waypoints[0], route.waypoints[-1]
        ax.scatter(start_x, start_y, s=60, c="#2ca02c", zorder=9, label="route start")
        ax.scatter(goal_x, goal_y, s=60, c="#d62728", marker="X", zorder=9, label="route goal")
    spawn = graph.spawn_points
    ax.quiver(
        spawn[:, 0], spawn[:, 1], np.cos(np.radians(spawn[:, 2])), np.sin(np.radians(spawn[:, 2])),
        angles="xy", scale_units="xy", scale=0.35, width=0.0025, color="#6a1b9a", zorder=10,
    )  # fmt: skip
    for i, (x, y, _) in enumerate(spawn):
        ax.text(x, y, str(i), fontsize=4.5, color="#4a0072", ha="left", va="bottom", zorder=11)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymax + pad, ymin - pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m, CARLA frame: grows downward)")
    ax.set_title(
        title
        or f"{graph.name}: {graph.n_lanes} lanes, {graph.n_junctions} junctions, {len(spawn)} spawn points"
    )
    if len(graph.signals) or route is not None:
        ax.legend(loc="upper right", fontsize=6)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=200, bbox_inches="tight")
    plt.close(fig)
    return out


def _draw_direction_arrows(ax, graph: LaneGraph) -> None:
    """A small arrow at the middle of each lane outside junctions, showing its driving direction."""
    mids = [
        (graph.lane_start[i] + graph.lane_start[i + 1]) // 2 for i in np.flatnonzero(graph.lane_junction < 0)
    ]
    if not mids:
        return
    xy, yaw = graph.points[mids], graph.point_yaw[mids]
    ax.quiver(
        xy[:, 0], xy[:, 1], np.cos(yaw), np.sin(yaw),
        angles="xy", scale_units="xy", scale=0.5, width=0.002, color="#555555", zorder=4,
    )  # fmt: skip
