"""The RGB top-down frame the VLM scores: road, markings, other vehicles and the ego in distinct colours.

Default 224 x 224 at 8 px/m (28 m square; 21 m ahead, 7 m behind, 14 m to each side), heading up.
The coloured static map is rasterised once per map at the frame's resolution (cached), so a frame
costs one nearest-neighbour `cv2.warpAffine` plus one `cv2.fillConvexPoly` per vehicle in view (two
for a moving one).

Motion cue: a still frame carries no speed, so every moving vehicle (the ego included) trails a tapered
band behind its rear bumper, in a paler shade of its colour, as long as the distance it covers in
TRAIL_SECONDS (capped at TRAIL_MAX_M): a car closing fast on a stopped one looks different from one
following slowly at the same gap. Trails are drawn under all boxes.

Walkers (env.pedestrians > 0) are small boxes in a person's colour (magenta, far from every other colour
of the frame), drawn over the vehicles, at least 0.5 m square; a frame without walkers is unchanged.
"""

from __future__ import annotations

import cv2
import numpy as np

from vlmrl.render.bev import Walkers, compose, fill_boxes
from vlmrl.render.geometry import ViewSpec, apply_affine, world_to_view
from vlmrl.render.static import MARKING_BROKEN, MARKING_SOLID, graph_key, static_layers

FRAME_SPEC = ViewSpec(size_px=224, pixels_per_m=8.0, behind_px=56)

# RGB colours of the frame
OFF_ROAD = (62, 82, 56)  # grass
ROAD = (88, 88, 92)
SOLID_MARKING = (235, 235, 235)  # white
BROKEN_MARKING = (236, 196, 48)  # yellow (Town01/02's dashed centre lines are yellow)
VEHICLE = (40, 110, 235)  # blue
EGO = (235, 45, 45)  # red
VEHICLE_TRAIL = (135, 180, 250)  # pale blue
EGO_TRAIL = (250, 150, 140)  # pale red
PEDESTRIAN = (215, 60, 215)  # magenta
MIN_WALKER_HALF_M = 0.25  # a walker is drawn at least 0.5 m square (4 x 4 px at 8 px/m)

TRAIL_SECONDS = 0.4  # a trail is the distance covered in this time (at 8 px/m: 3.2 px per m/s)
TRAIL_MAX_M = 6.0
TRAIL_MIN_M = 0.15  # slower vehicles (under 0.4 m/s) get no trail
TRAIL_WIDTH = (0.8, 0.3)  # trail width at the bumper and at its end, as fractions of the car's width

_RGB_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def coloured_map(graph, pixels_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(RGB map raster (H,W,3), its 2x3 raster->world matrix), cached per map and resolution."""
    key = (graph_key(graph), float(pixels_per_m))
    if key not in _RGB_CACHE:
        layers = static_layers(graph, pixels_per_m)
        rgb = np.empty(layers.road.shape + (3,), np.uint8)
        rgb[:] = OFF_ROAD
        rgb[layers.road > 0] = ROAD
        rgb[layers.markings == MARKING_BROKEN] = BROKEN_MARKING
        rgb[layers.markings == MARKING_SOLID] = SOLID_MARKING
        _RGB_CACHE[key] = (rgb, layers.map_to_world())
    return _RGB_CACHE[key]


class FrameRenderer:
    """Renders RGB frames (H, W, 3) uint8 of one map."""

    def __init__(self, graph, spec: ViewSpec = FRAME_SPEC) -> None:
        self.spec = spec
        self.rgb_map, self.map_to_world = coloured_map(graph, spec.pixels_per_m)

    def render(
        self,
        ego_xy: np.ndarray,
        ego_yaw_rad: float,
        ego_corners: np.ndarray,
        vehicles: np.ndarray,
        ego_speed_ms: float = 0.0,
        vehicle_speed_ms: np.ndarray | None = None,
        walkers: Walkers | None = None,
    ) -> np.ndarray:
        """One frame: ego_corners (4,2) and vehicles (A,4,2) are world corners (front-left, front-right,
        rear-right, rear-left, as `box_corners` gives them); speeds (m/s, default 0) set the trails;
        walkers (default none) are drawn last."""
        size = self.spec.size_px
        world_view = world_to_view(self.spec, ego_xy, ego_yaw_rad)
        frame = cv2.warpAffine(
            self.rgb_map,
            compose(world_view, self.map_to_world),
            (size, size),
            flags=cv2.INTER_NEAREST,  # the raster has the frame's resolution: 3x cheaper than bilinear, no visible loss
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=OFF_ROAD,
        )
        canvases = [frame]
        speeds = np.zeros(len(vehicles)) if vehicle_speed_ms is None else np.asarray(vehicle_speed_ms)
        trails = trail_corners(vehicles, speeds)
        fill_boxes(canvases, apply_affine(world_view, trails), np.zeros(len(trails), np.int64), VEHICLE_TRAIL)
        ego_trail = trail_corners(ego_corners[None], np.array([ego_speed_ms]))
        fill_boxes(
            canvases, apply_affine(world_view, ego_trail), np.zeros(len(ego_trail), np.int64), EGO_TRAIL
        )
        fill_boxes(canvases, apply_affine(world_view, vehicles), np.zeros(len(vehicles), np.int64), VEHICLE)
        fill_boxes(canvases, apply_affine(world_view, ego_corners[None]), np.zeros(1, np.int64), EGO)
        if walkers is not None and len(walkers.xy):
            corners = walkers.corners(MIN_WALKER_HALF_M)
            fill_boxes(
                canvases, apply_affine(world_view, corners), np.zeros(len(corners), np.int64), PEDESTRIAN
            )
        return frame


def trail_corners(corners: np.ndarray, speed_ms: np.ndarray) -> np.ndarray:
    """World corners (M, 4, 2) of the trails of the boxes (N, 4, 2) moving at `speed_ms` (N,) along their
    heading, one per box whose trail is at least TRAIL_MIN_M long."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    length = np.minimum(np.abs(np.asarray(speed_ms, dtype=np.float64)) * TRAIL_SECONDS, TRAIL_MAX_M)
    keep = length >= TRAIL_MIN_M
    corners, length = corners[keep], length[keep, None]
    rear_right, rear_left = corners[:, 2], corners[:, 3]
    rear = 0.5 * (rear_right + rear_left)
    forward = corners[:, 0] - rear_left
    forward /= np.maximum(np.linalg.norm(forward, axis=1, keepdims=True), 1e-9)
    half_side = 0.5 * (rear_right - rear_left)  # half the box's width, toward its right
    end = rear - forward * length
    near, far = TRAIL_WIDTH
    return np.stack(
        [rear + near * half_side, end + far * half_side, end - far * half_side, rear - near * half_side],
        axis=1,
    )
