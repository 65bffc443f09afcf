"""BEV semantic masks around the ego, heading up: the policy's image observation, uint8 (C, H, W).

Default: 8 channels x 56 x 56 pixels at 1.6 px/m (0.625 m per pixel), the ego 14 px above the
bottom edge, so the view covers 26.25 m ahead, 8.75 m behind and 17.5 m to either side (the
reference covers 30.4 m ahead, 8 m behind, 19.2 m to the sides at 192 px and 5 px/m).

Size, from the two budgets of the issue:
- Memory: SB3's dict replay buffer stores obs and next_obs, so 100k transitions hold
  2 x 100,000 x 8 x 56 x 56 B = 2 x 100,000 x 25,088 B = 5.02 GB (4.67 GiB) of masks, plus
  2 x 100,000 x (3 + 30) x 4 B = 26 MB of state and waypoints: under the 6 GB budget without packing
  (8 x 64 x 64 would need 6.55 GB).
- CPU training: a 56 x 56 input has 3,136 pixels per channel (64 x 64 has 4,096), so a 4-conv,
  stride-2 CNN (56 -> 28 -> 14 -> 7 -> 4) costs about what the suggested 6 x 64 x 64 one does, far
  less than a 6-conv CNN on 3 x 80 x 120.

Channels (ordered like the reference: static layers first, vehicle history oldest first):
  0 drivable area (255), 1 lane markings (255 solid, 120 broken), 2 the route ahead (255),
  3..6 other vehicles 15, 10, 5 and 0 steps ago (1.0, 0.67, 0.33 s and now at 15 Hz; the reference
  meant 0/5/10/15 but pushed its history twice per step), 7 the ego (255).
Static layers come from the per-map cache (`static.py`) with one `cv2.warpAffine` per step.
"""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from vlmrl.render.geometry import ViewSpec, apply_affine, world_to_view
from vlmrl.render.static import SUBPIXEL_BITS, StaticLayers, static_layers

BEV_SPEC = ViewSpec(size_px=56, pixels_per_m=1.6, behind_px=14)
BEV_CHANNELS = (
    "road",
    "lane_markings",
    "route",
    "vehicles_t-15",
    "vehicles_t-10",
    "vehicles_t-5",
    "vehicles_t-0",
    "ego",
)
EGO_CHANNEL = 7
HISTORY_STEPS = (15, 10, 5, 0)  # steps back of each vehicle channel, oldest first
ROUTE_WIDTH_M = 2.0
ROUTE_BEHIND_POINTS = 3  # route waypoints kept behind the current one (so the band reaches the ego)


class VehicleHistory:
    """The last few steps' vehicle box corners (world frame); looking further back than recorded clamps."""

    def __init__(self, depth: int = max(HISTORY_STEPS) + 1) -> None:
        self._boxes: deque[np.ndarray] = deque(maxlen=depth)

    def clear(self) -> None:
        """Forget every recorded step (a new episode starts with an empty history)."""
        self._boxes.clear()

    def push(self, corners: np.ndarray) -> None:
        """Record this step's vehicles: (A, 4, 2) world corners."""
        self._boxes.append(corners)

    def back(self, steps: int) -> np.ndarray:
        """Corners recorded `steps` steps ago (the oldest recorded if the history is shorter)."""
        if not self._boxes:
            return np.zeros((0, 4, 2))
        return self._boxes[max(len(self._boxes) - 1 - steps, 0)]


def compose(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The 2x3 affine `outer o inner`."""
    return np.hstack([outer[:, :2] @ inner[:, :2], (outer[:, :2] @ inner[:, 2] + outer[:, 2])[:, None]])


def fill_boxes(canvases: list[np.ndarray], corners_px: np.ndarray, canvas_of_box: np.ndarray, value) -> None:
    """Fill each box (N,4,2 view pixels) that touches its canvas (canvases[canvas_of_box[i]])."""
    if len(corners_px) == 0:
        return
    size_h, size_w = canvases[0].shape[:2]
    lo, hi = corners_px.min(axis=1), corners_px.max(axis=1)
    visible = (
        (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= size_w - 0.5) & (lo[:, 1] <= size_h - 0.5)
    )
    index = np.flatnonzero(visible)
    fixed = np.round(corners_px[index] * (1 << SUBPIXEL_BITS)).astype(np.int32)
    for poly, canvas in zip(fixed, canvas_of_box[index].tolist(), strict=True):
        cv2.fillConvexPoly(canvases[canvas], poly, value, cv2.LINE_8, SUBPIXEL_BITS)


class BevRenderer:
    """Renders the (C, H, W) masks of one map; the static layers are shared by all renderers of the map."""

    def __init__(self, graph, spec: ViewSpec = BEV_SPEC) -> None:
        self.spec = spec
        self.layers: StaticLayers = static_layers(graph, spec.pixels_per_m)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of the masks `render` returns, for the observation space."""
        return len(BEV_CHANNELS), self.spec.size_px, self.spec.size_px

    def render(
        self,
        ego_xy: np.ndarray,
        ego_yaw_rad: float,
        ego_corners: np.ndarray,
        route_xy: np.ndarray,
        vehicles: list[np.ndarray],
    ) -> np.ndarray:
        """Masks for one step.

        ego_corners: (4,2) world corners of the ego box; route_xy: (K,2) route waypoints from about the
        ego onward; vehicles: one (A,4,2) array of world corners per history channel, oldest first.
        """
        size = self.spec.size_px
        world_view = world_to_view(self.spec, ego_xy, ego_yaw_rad)
        masks = np.zeros(self.shape, np.uint8)
        static = cv2.warpAffine(
            self.layers.stack,
            compose(world_view, self.layers.map_to_world()),
            (size, size),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        masks[0] = static[..., 0]
        masks[1] = static[..., 1]
        if len(route_xy) >= 1:
            route = route_xy[self._route_window(route_xy, ego_xy)]
            px = np.round(apply_affine(world_view, route) * (1 << SUBPIXEL_BITS)).astype(np.int32)
            thickness = max(1, round(ROUTE_WIDTH_M * self.spec.pixels_per_m))
            cv2.polylines(masks[2], [px.reshape(-1, 1, 2)], False, 255, thickness, cv2.LINE_8, SUBPIXEL_BITS)
        boxes = np.concatenate([*vehicles, ego_corners[None]])
        channel = np.repeat(np.arange(3, 3 + len(vehicles) + 1), [*(len(v) for v in vehicles), 1])
        channel[-1] = EGO_CHANNEL
        fill_boxes(list(masks), apply_affine(world_view, boxes), channel, 255)
        return masks

    def _route_window(self, route_xy: np.ndarray, ego_xy: np.ndarray) -> slice:
        """The leading part of the route within the view's reach (the route is given from the ego onward)."""
        far = np.hypot(*(route_xy - ego_xy).T) > self.spec.reach_m + 2.0
        end = int(np.argmax(far)) if far.any() else len(route_xy)
        return slice(0, max(end + 1, 1))
