"""Static map layers (drivable area, lane markings) rasterised once per map and resolution, then cached;
the traffic lights' stop lines as world segments (their colour changes, their place does not).

Per step the renderers only crop these big images with one `cv2.warpAffine`; nothing static is redrawn.
Raster convention: column = (x - origin_x) * ppm, row = (y - origin_y) * ppm (pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vlmrl.maps.codes import MarkingType

MARGIN_M = 40.0  # empty border around the map's lanes, so views near the edge still crop inside the raster
DASH_ON_M = 3.0  # a broken marking is drawn 3 m on, 6 m off (CARLA's towns use about that)
DASH_PERIOD_M = 9.0
MARKING_SOLID = 255  # value of a solid marking in the marking layer
MARKING_BROKEN = 120  # value of a broken marking (the reference's convention)
SUBPIXEL_BITS = 3  # cv2 drawing with fractional coordinates (shift)

BROKEN_TYPES = {MarkingType.Broken, MarkingType.BrokenBroken, MarkingType.BottsDots}
SOLID_TYPES = {MarkingType.Solid, MarkingType.SolidSolid, MarkingType.SolidBroken, MarkingType.BrokenSolid}


@dataclass(frozen=True)
class StaticLayers:
    """Map-sized uint8 rasters stacked as (H, W, 2): road (255 drivable) and markings (255 solid, 120 broken)."""

    origin_xy: np.ndarray  # world position of pixel (0, 0)
    pixels_per_m: float
    stack: np.ndarray  # (H, W, 2) uint8: channel 0 road, channel 1 markings

    @property
    def road(self) -> np.ndarray:
        """(H, W) drivable-area view of the stack: 255 on a lane surface, 0 elsewhere."""
        return self.stack[..., 0]

    @property
    def markings(self) -> np.ndarray:
        """(H, W) lane-marking view of the stack: MARKING_SOLID, MARKING_BROKEN or 0."""
        return self.stack[..., 1]

    def map_to_world(self) -> np.ndarray:
        """2x3 affine matrix mapping raster (column, row) to world (x, y)."""
        k = 1.0 / self.pixels_per_m
        return np.array([[k, 0.0, self.origin_xy[0]], [0.0, k, self.origin_xy[1]]])


_CACHE: dict[tuple, StaticLayers] = {}


def graph_key(graph) -> tuple:
    """A cheap identity for a lane graph (its name, size and extent)."""
    return (graph.name, int(graph.points.shape[0]), tuple(round(float(b), 3) for b in graph.bounds))


def static_layers(graph, pixels_per_m: float) -> StaticLayers:
    """The cached static layers of `graph` at `pixels_per_m` (rasterised on first use)."""
    key = (graph_key(graph), float(pixels_per_m))
    if key not in _CACHE:
        _CACHE[key] = rasterise(graph, pixels_per_m)
    return _CACHE[key]


_STOP_LINES: dict[tuple, np.ndarray] = {}


def stop_line_segments(graph) -> np.ndarray:
    """(Q, 2, 2) world endpoints (left, right) of the stop line of each `graph.signal_lanes` row: across
    the governed lane's start (s = 0), one lane width wide (cached per map)."""
    key = graph_key(graph)
    if key not in _STOP_LINES:
        first = graph.lane_start[graph.signal_lanes[:, 1]]
        yaw = graph.point_yaw[first]
        right = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1) * (graph.point_width[first] / 2.0)[:, None]
        start = graph.points[first]
        _STOP_LINES[key] = np.stack([start - right, start + right], axis=1).reshape(-1, 2, 2)
    return _STOP_LINES[key]


def lane_edges(graph) -> tuple[np.ndarray, np.ndarray]:
    """Left and right lane-edge points (P,2) for every centre-line point."""
    right = np.stack([-np.sin(graph.point_yaw), np.cos(graph.point_yaw)], axis=1)
    half = (graph.point_width / 2.0)[:, None]
    return graph.points - right * half, graph.points + right * half


def rasterise(graph, pixels_per_m: float) -> StaticLayers:
    """Draw the drivable area and lane markings of every lane into map-sized rasters."""
    xmin, ymin, xmax, ymax = graph.bounds
    origin = np.array([xmin - MARGIN_M, ymin - MARGIN_M])
    width = int(np.ceil((xmax - xmin + 2 * MARGIN_M) * pixels_per_m)) + 1
    height = int(np.ceil((ymax - ymin + 2 * MARGIN_M) * pixels_per_m)) + 1
    road = np.zeros((height, width), np.uint8)
    markings = np.zeros((height, width), np.uint8)
    scale = pixels_per_m * (1 << SUBPIXEL_BITS)

    def to_pixels(xy: np.ndarray) -> np.ndarray:
        return np.round((xy - origin) * scale).astype(np.int32)

    left, right = lane_edges(graph)
    left_px, right_px = to_pixels(left), to_pixels(right)
    thickness = max(1, round(0.2 * pixels_per_m))
    broken_lines: list[np.ndarray] = []
    solid_lines: list[np.ndarray] = []
    for lane in range(len(graph.lane_start) - 1):
        a, b = int(graph.lane_start[lane]), int(graph.lane_start[lane + 1])
        for i in range(a, b - 1):
            quad = np.stack([left_px[i], left_px[i + 1], right_px[i + 1], right_px[i]])
            cv2.fillConvexPoly(road, quad, 255, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
        road_s = lane_road_s(graph, lane, a, b)
        for edge_px, marking in (
            (left_px, graph.lane_left_marking[lane]),
            (right_px, graph.lane_right_marking[lane]),
        ):
            kind = MarkingType(int(marking))
            if kind in SOLID_TYPES:
                solid_lines.append(edge_px[a:b])
            elif kind in BROKEN_TYPES:
                broken_lines.extend(dashes(edge_px[a:b], road_s))
    cv2.polylines(markings, broken_lines, False, MARKING_BROKEN, thickness, cv2.LINE_8, SUBPIXEL_BITS)
    cv2.polylines(markings, solid_lines, False, MARKING_SOLID, thickness, cv2.LINE_8, SUBPIXEL_BITS)
    return StaticLayers(origin_xy=origin, pixels_per_m=float(pixels_per_m), stack=np.dstack([road, markings]))


def lane_road_s(graph, lane: int, a: int, b: int) -> np.ndarray:
    """Distance along the lane's road (not its driving direction), so opposite lanes' dashes line up."""
    s = graph.point_s[a:b]
    return s if graph.lane_lane_id[lane] < 0 else graph.lane_length_m[lane] - s


def dashes(edge_px: np.ndarray, road_s: np.ndarray) -> list[np.ndarray]:
    """Split an edge polyline into the runs of points on a dash (3 m on, 6 m off), each run extended by one point."""
    on = np.concatenate([[False], np.mod(road_s, DASH_PERIOD_M) < DASH_ON_M, [False]]).astype(np.int8)
    edges = np.diff(on)
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [
        edge_px[a : min(b + 1, len(edge_px))]
        for a, b in zip(starts.tolist(), stops.tolist(), strict=True)
        if min(b + 1, len(edge_px)) - a >= 2
    ]
