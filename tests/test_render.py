"""BEV masks and the RGB frame: static layers, heading-up geometry, known objects at known pixels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import shared_map_path, straight_road_xodr

from vlmrl.core.geometry import box_corners
from vlmrl.maps import MarkingType, load_map
from vlmrl.render.bev import BEV_CHANNELS, BEV_SPEC, BevRenderer, VehicleHistory
from vlmrl.render.frame import EGO, FRAME_SPEC, VEHICLE, FrameRenderer
from vlmrl.render.geometry import world_to_view
from vlmrl.render.panel import colourise_bev, video_panel
from vlmrl.render.static import MARKING_BROKEN, MARKING_SOLID, rasterise, static_layers

EGO_EXTENT = np.array([2.4, 1.1])


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A 100 m straight road along +x, lanes at y = +1.75 (heading +x) and -1.75; centre line broken, edges solid."""
    path = tmp_path_factory.mktemp("road") / "straight.xodr"
    path.write_text(straight_road_xodr())
    graph = load_map(path)
    n = graph.n_lanes
    return dataclasses.replace(
        graph,
        name="straight-marked",
        lane_left_marking=np.full(n, MarkingType.Broken, np.int8),
        lane_right_marking=np.full(n, MarkingType.Solid, np.int8),
    )


def centroid(mask: np.ndarray) -> tuple[float, float]:
    rows, cols = np.nonzero(mask > 127)
    assert len(rows), "mask is empty"
    return float(cols.mean()), float(rows.mean())


def forward_right(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])


def test_static_layers_road_and_markings_distinguish_solid_from_broken(straight):
    layers = rasterise(straight, 10.0)
    ppm, (ox, oy) = layers.pixels_per_m, layers.origin_xy

    def row(y):
        return int(round((y - oy) * ppm))

    cols = slice(int(round((10 - ox) * ppm)), int(round((90 - ox) * ppm)))
    assert (layers.road[row(1.75), cols] == 255).all() and (layers.road[row(-1.75), cols] == 255).all()
    assert (layers.road[row(8.0), cols] == 0).all()
    edge = layers.markings[row(3.5), cols]
    assert (edge == MARKING_SOLID).all()  # the solid road edge is continuous
    centre = layers.markings[row(0.0), cols]
    assert set(np.unique(centre)) == {0, MARKING_BROKEN}  # the centre line is dashed and never solid
    assert 0.25 < (centre == MARKING_BROKEN).mean() < 0.5  # 3 m on, 6 m off
    assert static_layers(straight, 10.0) is static_layers(straight, 10.0)  # cached per map and resolution


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, -120.0, 180.0])
def test_vehicle_lands_at_expected_pixel_for_any_heading(straight, yaw_deg):
    renderer = BevRenderer(straight)
    yaw = np.radians(yaw_deg)
    ego = np.array([50.0, 1.75])
    fwd, right = forward_right(yaw)
    other = ego + 10.0 * fwd + 4.0 * right
    vehicles = box_corners(other, yaw, [2.0, 1.0])
    route = ego + np.arange(-3, 40)[:, None] * fwd
    masks = renderer.render(ego, yaw, box_corners(ego, yaw, EGO_EXTENT)[0], route, [vehicles] * 4)
    assert masks.shape == (len(BEV_CHANNELS), BEV_SPEC.size_px, BEV_SPEC.size_px) and masks.dtype == np.uint8
    u0, v0 = BEV_SPEC.ego_pixel
    k = BEV_SPEC.pixels_per_m
    col, row = centroid(masks[BEV_CHANNELS.index("vehicles_t-0")])
    assert col == pytest.approx(u0 + 4.0 * k, abs=0.6) and row == pytest.approx(v0 - 10.0 * k, abs=0.6)
    assert centroid(masks[BEV_CHANNELS.index("ego")]) == pytest.approx((u0, v0), abs=0.6)
    route_cols, route_rows = np.nonzero(masks[BEV_CHANNELS.index("route")].T > 127)
    assert np.abs(route_cols - u0).max() <= 3.0 and route_rows.min() == 0  # straight up to the top edge


def test_route_and_road_heading_up_on_the_straight_road(straight):
    renderer = BevRenderer(straight)
    ego, yaw = np.array([50.0, 1.75]), 0.0  # on the right lane, heading +x
    masks = renderer.render(
        ego, yaw, box_corners(ego, yaw, EGO_EXTENT)[0], np.zeros((0, 2)), [np.zeros((0, 4, 2))] * 4
    )
    u0, v0 = BEV_SPEC.ego_pixel
    k = BEV_SPEC.pixels_per_m
    road = masks[0]
    # road spans y in [-3.5, 3.5]: from 5.25 m left of the ego to 1.75 m right of it
    assert road[int(v0), int(u0 - 4.5 * k)] == 255 and road[int(v0), int(u0 + 1.0 * k)] == 255
    assert road[int(v0), int(u0 + 3.0 * k)] == 0 and road[int(v0), int(u0 - 6.5 * k)] == 0
    markings = masks[1]
    centre_col = int(round(u0 - 1.75 * k))
    assert markings[:, centre_col - 1 : centre_col + 2].max() <= MARKING_BROKEN + 5  # broken, below solid
    edge_col = int(round(u0 + 1.75 * k))
    assert markings[:, edge_col - 1 : edge_col + 2].max() > 200  # the solid edge
    assert masks[2].max() == 0 and masks[3:7].max() == 0


def test_vehicles_out_of_view_are_culled_and_history_channels_differ(straight):
    renderer = BevRenderer(straight)
    ego, yaw = np.array([50.0, 1.75]), 0.0
    history = VehicleHistory()
    for step in range(20):
        history.push(box_corners([[60.0 + 0.5 * step, 1.75], [500.0, 500.0]], [0.0, 0.0], [[2.0, 1.0]] * 2))
    vehicles = [history.back(k) for k in (15, 10, 5, 0)]
    masks = renderer.render(ego, yaw, box_corners(ego, yaw, EGO_EXTENT)[0], np.zeros((0, 2)), vehicles)
    rows = [centroid(masks[c])[1] for c in range(3, 7)]
    assert rows == sorted(rows, reverse=True)  # oldest (nearest the ego) lowest in the image
    assert rows[0] - rows[3] == pytest.approx(7.5 * BEV_SPEC.pixels_per_m, abs=0.6)  # 15 steps x 0.5 m
    assert VehicleHistory().back(3).shape == (0, 4, 2)


def test_frame_colours_ego_and_vehicle_at_their_pixels(straight):
    renderer = FrameRenderer(straight)
    yaw = np.radians(20.0)
    ego = np.array([50.0, 1.75])
    fwd, right = forward_right(yaw)
    other = ego + 8.0 * fwd - 3.0 * right
    frame = renderer.render(
        ego, yaw, box_corners(ego, yaw, EGO_EXTENT)[0], box_corners(other, yaw, [2.0, 1.0])
    )
    assert frame.shape == (FRAME_SPEC.size_px, FRAME_SPEC.size_px, 3) and frame.dtype == np.uint8
    view = world_to_view(FRAME_SPEC, ego, yaw)
    for point, colour in ((ego, EGO), (other, VEHICLE)):
        col, row = view[:, :2] @ point + view[:, 2]
        assert tuple(frame[int(round(row)), int(round(col))]) == colour


def test_colourised_bev_and_video_panel_shapes(straight):
    renderer = BevRenderer(straight)
    ego = np.array([50.0, 1.75])
    masks = renderer.render(
        ego, 0.0, box_corners(ego, 0.0, EGO_EXTENT)[0], np.zeros((0, 2)), [np.zeros((0, 4, 2))] * 4
    )
    rgb = colourise_bev(masks)
    assert rgb.shape == (56, 56, 3) and rgb.dtype == np.uint8
    u0, v0 = BEV_SPEC.ego_pixel
    assert tuple(rgb[int(v0), int(u0)]) == EGO
    panel = video_panel(masks, np.zeros((224, 224, 3), np.uint8), "caption")
    assert panel.shape[1] == 448 and panel.shape[0] > 224


def test_a_long_caption_wraps_onto_two_lines_instead_of_running_off_the_panel(straight):
    masks = BevRenderer(straight).render(
        np.array([50.0, 1.75]),
        0.0,
        box_corners(np.array([50.0, 1.75]), 0.0, EGO_EXTENT)[0],
        np.zeros((0, 2)),
        [np.zeros((0, 4, 2))] * 4,
    )
    frame = np.zeros((224, 224, 3), np.uint8)
    short = video_panel(masks, frame, "ep 0  t  3.0s")[224:]
    long = video_panel(
        masks, frame, "ep 0  t  79.2s  7.4 km/h  route  99%   494 m  COLLISION  end: collision"
    )[224:]
    short_rows = np.flatnonzero((short.max(axis=2) > 128).any(axis=1))
    long_rows = np.flatnonzero((long.max(axis=2) > 128).any(axis=1))
    assert short_rows.min() > 10  # one line, baseline 24
    assert long_rows.min() < 10 and long_rows.max() > 24  # two lines, baselines 15 and 31
    assert not (long[:, -4:].max(axis=2) > 128).any()  # nothing runs off the right edge


def test_town02_static_layers_have_roads_and_broken_centre_lines():
    graph = load_map(shared_map_path("Town02"))
    layers = static_layers(graph, BEV_SPEC.pixels_per_m)
    xy = graph.spawn_points[:, :2]
    px = np.round((xy - layers.origin_xy) * layers.pixels_per_m).astype(int)
    assert (layers.road[px[:, 1], px[:, 0]] == 255).all()  # every spawn point is on the drivable area
    assert (layers.markings == MARKING_BROKEN).any()


def car_ahead_mask(renderer: BevRenderer, gap_m: float) -> np.ndarray:
    """The vehicles-now mask (0-1) of a 4.5 m car straight ahead, `gap_m` from the ego's front bumper."""
    ego, car_extent = np.array([50.0, 1.75]), np.array([2.25, 1.0])
    car = box_corners(ego + [EGO_EXTENT[0] + gap_m + car_extent[0], 0.0], 0.0, car_extent)
    masks = renderer.render(ego, 0.0, box_corners(ego, 0.0, EGO_EXTENT)[0], np.zeros((0, 2)), [car] * 4)
    return masks[BEV_CHANNELS.index("vehicles_t-0")] / 255.0


def test_coverage_shows_the_gap_to_a_car_ahead_that_whole_pixels_hide(straight):
    gaps = np.round(np.arange(0.0, 1.41, 0.05), 2)
    area_px = 4.5 * 2.0 * BEV_SPEC.pixels_per_m**2
    for coverage in (False, True):
        masks = [car_ahead_mask(BevRenderer(straight, coverage=coverage), gap) for gap in gaps]
        alike = [
            abs(a - b) for i, a in enumerate(gaps) for j, b in enumerate(gaps) if (masks[i] == masks[j]).all()
        ]
        rows = [(mask.sum(axis=1) * np.arange(mask.shape[0])).sum() / mask.sum() for mask in masks]
        fit = np.polyfit(gaps, rows, 1)
        off_line_px = np.abs(rows - np.polyval(fit, gaps)).max()
        mass_px = [mask.sum() for mask in masks]
        if coverage:  # the mask moves with every 0.15 m of gap, its centre on a line, its mass the box's
            assert max(alike) < 0.15 and off_line_px < 0.15
            assert fit[0] == pytest.approx(-BEV_SPEC.pixels_per_m, rel=0.05)
            assert all(area_px <= m <= 1.15 * area_px for m in mass_px)
        else:  # whole pixels: 0.45 m of gap can leave the mask as it was, and the box is drawn fat
            assert max(alike) >= 0.4 and off_line_px > 0.3
            assert min(mass_px) > 1.3 * area_px
    whole = car_ahead_mask(BevRenderer(straight), 1.0)
    assert set(np.unique(whole)) == {0.0, 1.0}  # the default keeps its 0 / 255 masks
