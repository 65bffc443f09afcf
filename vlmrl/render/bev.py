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
  meant 0/5/10/15 but pushed its history twice per step), 7 the ego (255);
  then, only when asked for (so the default observation keeps its 8 channels):
  `stop_lines` (env.traffic_lights observe/obey) the stop lines of red (255) and yellow (120) lights, a
  1 m band across the start of each connector a light governs (CARLA-Roach's BEV draws them so), and
  `pedestrians` (env.pedestrians > 0) the walkers now (255), each drawn at least 2 x 2 px (1.25 m
  square at 1.6 px/m: a 0.5 m person would otherwise vanish between pixels). With both the mask is
  10 x 56 x 56 = 31,360 B, so a 100k-transition buffer's masks take 6.27 GB, over the 6 GB budget.
Static layers come from the per-map cache (`static.py`) with one `cv2.warpAffine` per step.

Vehicles and walkers fill whole pixels (255 or 0) by default, so their edges move in 0.625 m steps: a car
straight ahead of the ego draws the same mask at gaps up to 0.45 m apart, and a box fills 1.4-1.6 times
the pixels it covers (tests/test_render.py). With `coverage` each of their pixels holds
the share of it they cover instead (4 x 4 sub-pixels, 0.16 m steps; env.bev_coverage), at about 0.2 ms
more per step.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import cv2
import numpy as np

from vlmrl.core.geometry import box_corners
from vlmrl.core.world import SignalState
from vlmrl.render.geometry import ViewSpec, apply_affine, world_to_view
from vlmrl.render.static import SUBPIXEL_BITS, StaticLayers, static_layers, stop_line_segments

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
STOP_LINE_CHANNEL = "stop_lines"
PEDESTRIAN_CHANNEL = "pedestrians"
STOP_LINE_VALUES = ((int(SignalState.YELLOW), 120), (int(SignalState.RED), 255))  # in this order: red wins
STOP_LINE_WIDTH_M = 1.0
STOP_LINE_REACH_MARGIN_M = 10.0  # lines whose end lies this far beyond the view's reach may still cross it
MIN_WALKER_HALF_PX = 1.0  # a walker's box is drawn at least this many pixels to each side of its centre
HISTORY_STEPS = (15, 10, 5, 0)  # steps back of each vehicle channel, oldest first
COVERAGE_SUBPIXELS = 4  # sub-pixels per pixel side of the boxes `coverage` draws
ROUTE_WIDTH_M = 2.0
ROUTE_BEHIND_POINTS = 3  # route waypoints kept behind the current one (so the band reaches the ego)


def bev_channels(stop_lines: bool = False, pedestrians: bool = False) -> tuple[str, ...]:
    """The channel names of a BEV with the optional stop-line and pedestrian channels, in mask order."""
    return (
        BEV_CHANNELS
        + ((STOP_LINE_CHANNEL,) if stop_lines else ())
        + ((PEDESTRIAN_CHANNEL,) if pedestrians else ())
    )


class Walkers(NamedTuple):
    """The walkers a renderer draws: centres (W,2) m, headings (W,) rad, half length/width (W,2) m."""

    xy: np.ndarray
    yaw_rad: np.ndarray
    extent: np.ndarray

    def corners(self, min_half_m: float = 0.0) -> np.ndarray:
        """(W,4,2) world corners, each half side at least `min_half_m` (so a small view still shows them)."""
        extent = np.maximum(np.asarray(self.extent, dtype=np.float64), min_half_m)
        return box_corners(np.asarray(self.xy, dtype=np.float64), np.asarray(self.yaw_rad), extent)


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


def fill_boxes(
    canvases: list[np.ndarray], corners_px: np.ndarray, canvas_of_box: np.ndarray, value, supersample: int = 1
) -> None:
    """Fill each box (N,4,2 view pixels) that touches its canvas (canvases[canvas_of_box[i]]).

    With `supersample` k > 1 a pixel gets `value` times the share of its k x k sub-pixel centres that lie
    in a box (its area coverage), so an edge moves in steps of 1/k pixel instead of whole pixels."""
    if len(corners_px) == 0:
        return
    size_h, size_w = canvases[0].shape[:2]
    lo, hi = corners_px.min(axis=1), corners_px.max(axis=1)
    visible = (
        (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= size_w - 0.5) & (lo[:, 1] <= size_h - 0.5)
    )
    index = np.flatnonzero(visible)
    k = supersample
    # View pixel centres are at integers; sub-pixel j of pixel c is centred at c + (j - (k - 1) / 2) / k.
    fixed = np.round((corners_px[index] * k + (k - 1) / 2) * (1 << SUBPIXEL_BITS)).astype(np.int32)
    owners = canvas_of_box[index].tolist()
    fine = {c: np.zeros((size_h * k, size_w * k), np.uint8) for c in set(owners)} if k > 1 else {}
    for poly, canvas in zip(fixed, owners, strict=True):
        cv2.fillConvexPoly(fine.get(canvas, canvases[canvas]), poly, value, cv2.LINE_8, SUBPIXEL_BITS)
    for canvas, sub in fine.items():  # each pixel: the mean of its k x k sub-pixels
        coverage = cv2.resize(sub, (size_w, size_h), interpolation=cv2.INTER_AREA)
        np.maximum(canvases[canvas], coverage, out=canvases[canvas])


class BevRenderer:
    """Renders the (C, H, W) masks of one map; the static layers are shared by all renderers of the map.
    `stop_lines` / `pedestrians` add those channels, `coverage` draws boxes by pixel coverage (see the
    module docstring)."""

    def __init__(
        self,
        graph,
        spec: ViewSpec = BEV_SPEC,
        *,
        stop_lines: bool = False,
        pedestrians: bool = False,
        coverage: bool = False,
    ) -> None:
        self.spec = spec
        self.subpixels = COVERAGE_SUBPIXELS if coverage else 1
        self.layers: StaticLayers = static_layers(graph, spec.pixels_per_m)
        self.channels = bev_channels(stop_lines, pedestrians)
        self._line_signal = np.asarray(graph.signal_lanes[:, 0], dtype=np.int64)
        self._lines = stop_line_segments(graph) if stop_lines else None

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of the masks `render` returns, for the observation space."""
        return len(self.channels), self.spec.size_px, self.spec.size_px

    def render(
        self,
        ego_xy: np.ndarray,
        ego_yaw_rad: float,
        ego_corners: np.ndarray,
        route_xy: np.ndarray,
        vehicles: list[np.ndarray],
        signal_states: np.ndarray | None = None,
        walkers: Walkers | None = None,
    ) -> np.ndarray:
        """Masks for one step.

        ego_corners: (4,2) world corners of the ego box; route_xy: (K,2) route waypoints from about the
        ego onward; vehicles: one (A,4,2) array of world corners per history channel, oldest first;
        signal_states: (S,) SignalState of each light (the stop-line channel's input, needed with it);
        walkers: the walkers now (the pedestrian channel's input, none drawn when None).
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
        fill_boxes(list(masks), apply_affine(world_view, boxes), channel, 255, self.subpixels)
        if self._lines is not None:
            if signal_states is None:
                raise ValueError("a BEV with the stop-line channel needs the lights' signal_states")
            canvas = masks[self.channels.index(STOP_LINE_CHANNEL)]
            self._draw_stop_lines(canvas, world_view, ego_xy, signal_states)
        if PEDESTRIAN_CHANNEL in self.channels and walkers is not None and len(walkers.xy):
            corners = apply_affine(world_view, walkers.corners(MIN_WALKER_HALF_PX / self.spec.pixels_per_m))
            pedestrians = masks[self.channels.index(PEDESTRIAN_CHANNEL)]
            fill_boxes([pedestrians], corners, np.zeros(len(corners), np.int64), 255, self.subpixels)
        return masks

    def _draw_stop_lines(
        self, canvas: np.ndarray, world_view: np.ndarray, ego_xy: np.ndarray, signal_states: np.ndarray
    ) -> None:
        """The stop lines of red and yellow lights within the view's reach into `canvas`."""
        assert self._lines is not None
        offset = self._lines[:, 0] - ego_xy
        reach = self.spec.reach_m + STOP_LINE_REACH_MARGIN_M
        near = offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1] < reach * reach
        states = np.asarray(signal_states, dtype=np.int64)[self._line_signal]
        thickness = max(1, round(STOP_LINE_WIDTH_M * self.spec.pixels_per_m))
        for state, value in STOP_LINE_VALUES:
            chosen = near & (states == state)
            if not chosen.any():
                continue
            px = np.round(apply_affine(world_view, self._lines[chosen]) * (1 << SUBPIXEL_BITS)).astype(
                np.int32
            )
            cv2.polylines(canvas, list(px), False, value, thickness, cv2.LINE_8, SUBPIXEL_BITS)

    def _route_window(self, route_xy: np.ndarray, ego_xy: np.ndarray) -> slice:
        """The leading part of the route within the view's reach (the route is given from the ego onward)."""
        far = np.hypot(*(route_xy - ego_xy).T) > self.spec.reach_m + 2.0
        end = int(np.argmax(far)) if far.any() else len(route_xy)
        return slice(0, max(end + 1, 1))
