"""Lane graphs compiled from OpenDRIVE: geometry, topology, spawn points, queries, cache, and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import CARLA_TOWNS, shared_map_path, straight_road_xodr

from vlmrl.cli import main
from vlmrl.core.errors import UserError
from vlmrl.maps import LaneGraph, MarkingType, load_map
from vlmrl.maps import cache as map_cache
from vlmrl.maps.spawn import JUNCTION_MARGIN_M

# Well-formed XML that CARLA's parser rejects (a lane section beyond the road's length).
BROKEN_ROAD_XODR = (
    '<OpenDRIVE><road id="1" length="abc"><lanes><laneSection s="0"><right><lane id="-1" type="driving"/>'
    "</right></laneSection></lanes></road></OpenDRIVE>"
)


def lane_ends(graph: LaneGraph) -> tuple[np.ndarray, np.ndarray]:
    return graph.points[graph.lane_start[:-1]], graph.points[graph.lane_start[1:] - 1]


def test_successor_continuity(lane_graph: LaneGraph) -> None:
    starts, ends = lane_ends(lane_graph)
    gaps = [
        np.linalg.norm(ends[i] - starts[j])
        for i in range(lane_graph.n_lanes)
        for j in lane_graph.successors[i]
    ]
    assert gaps and max(gaps) < 0.1
    for i in range(lane_graph.n_lanes):
        assert lane_graph.successors[i], f"lane {i} is a dead end"
        assert lane_graph.predecessors[i], f"lane {i} cannot be entered"
        assert all(i in lane_graph.predecessors[j] for j in lane_graph.successors[i])


def test_polylines_are_dense_and_consistent(lane_graph: LaneGraph) -> None:
    g = lane_graph
    assert g.lane_start[0] == 0 and g.lane_start[-1] == len(g.points)
    assert np.all(np.diff(g.lane_start) >= 2)
    assert np.array_equal(g.point_lane, np.repeat(np.arange(g.n_lanes), np.diff(g.lane_start)))
    for lane in range(g.n_lanes):
        lo, hi = g.lane_start[lane], g.lane_start[lane + 1]
        step = np.diff(g.points[lo:hi], axis=0)
        spacing = np.linalg.norm(step, axis=1)
        assert spacing.max() <= 1.0 + 1e-9
        assert g.point_s[lo] == 0.0 and np.all(np.diff(g.point_s[lo:hi]) > 0)
        assert g.lane_length_m[lane] == pytest.approx(g.point_s[hi - 1])
        assert g.point_s[hi - 1] == pytest.approx(spacing.sum(), rel=1e-9)
        direction = np.arctan2(step[:, 1], step[:, 0])
        assert np.all(np.cos(direction - g.point_yaw[lo : hi - 1]) > 0.95), (
            f"lane {lane} heading off its polyline"
        )
    assert np.all(g.point_width > 2.0)
    assert set(np.unique(np.r_[g.lane_left_marking, g.lane_right_marking])) <= {int(m) for m in MarkingType}


def test_spawn_points_on_driving_lanes_outside_junctions(lane_graph: LaneGraph) -> None:
    g = lane_graph
    assert len(g.spawn_points) >= 20
    assert np.all(g.lane_junction[g.spawn_lane] == -1)
    found = g.nearest(g.spawn_points[:, :2], np.radians(g.spawn_points[:, 2]))
    assert np.array_equal(found.lane, g.spawn_lane)
    assert np.all(found.distance_m < 0.05)
    assert np.allclose(found.s, g.spawn_s, atol=0.05)
    for (x, y, yaw_deg), lane, s in zip(g.spawn_points, g.spawn_lane, g.spawn_s, strict=True):
        xy, yaw = g.lane_point(int(lane), float(s))
        assert np.allclose(xy, (x, y)) and np.cos(yaw - np.radians(yaw_deg)) > 0.9999
    connector_points = g.points[g.lane_junction[g.point_lane] >= 0]
    if len(connector_points):
        gaps = np.linalg.norm(g.spawn_points[:, None, :2] - connector_points[None], axis=2).min(axis=1)
        assert gaps.min() >= JUNCTION_MARGIN_M - 1.0


def test_town02_spawn_points_like_carla() -> None:
    graph = load_map(shared_map_path("Town02"))
    assert 80 <= len(graph.spawn_points) <= 130  # CARLA's Town02 has 101
    assert graph.n_junctions == 8 and len(graph.signals) > 0


def test_compiling_twice_gives_identical_graphs(lane_graph: LaneGraph) -> None:
    again = load_map(lane_graph_source(lane_graph), use_cache=False)
    for name, array in lane_graph.arrays().items():
        assert np.array_equal(array, getattr(again, name)), name


def lane_graph_source(graph: LaneGraph) -> str | Path:
    return shared_map_path(graph.name) if graph.name in CARLA_TOWNS else graph.name


def test_cache_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    xodr = tmp_path / "road.xodr"
    xodr.write_text(straight_road_xodr())
    cache = tmp_path / "cache"
    compiled = load_map(xodr, cache_dir=cache)
    files = list(cache.glob("*.npz"))
    assert [f.name for f in files] == [f"{map_cache.cache_key(xodr.read_bytes())}.npz"]
    assert not list(cache.glob("*.tmp"))

    def no_compiling(*_args, **_kwargs):
        raise AssertionError("compiled although a cached graph exists")

    with monkeypatch.context() as patch:
        patch.setattr("vlmrl.maps.compile.compile_lane_graph", no_compiling)
        cached = load_map(xodr, cache_dir=cache)
    for name, array in compiled.arrays().items():
        assert np.array_equal(array, getattr(cached, name)), name
    assert cached.successors == compiled.successors and cached.name == "road"

    files[0].write_bytes(b"damaged")
    assert load_map(xodr, cache_dir=cache).n_lanes == compiled.n_lanes
    assert map_cache.read_cached(files[0]) is not None

    key = map_cache.cache_key(xodr.read_bytes())
    assert map_cache.cache_key(xodr.read_bytes() + b" ") != key
    monkeypatch.setattr(map_cache, "FORMAT_VERSION", map_cache.FORMAT_VERSION + 1)
    assert map_cache.cache_key(xodr.read_bytes()) != key
    monkeypatch.setenv("VLMRL_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert map_cache.cache_dir() == tmp_path / "elsewhere"


def test_nearest_offsets_and_heading_preference(lane_graph: LaneGraph) -> None:
    g = lane_graph
    rng = np.random.default_rng(0)
    outside = np.flatnonzero(g.lane_junction[g.point_lane] < 0)
    # Interior points of lanes outside junctions, pushed 0.8 m to the right of the centre line.
    picked = rng.choice(outside, 300, replace=False)
    picked = picked[
        (picked > g.lane_start[g.point_lane[picked]]) & (picked < g.lane_start[g.point_lane[picked] + 1] - 1)
    ]
    yaw = g.point_yaw[picked]
    right = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    found = g.nearest(g.points[picked] + 0.8 * right, yaw)
    assert np.array_equal(found.lane, g.point_lane[picked])
    assert np.allclose(found.lateral_offset_m, 0.8, atol=0.02)
    assert np.allclose(found.distance_m, 0.8, atol=0.02)
    assert np.allclose(found.s, g.point_s[picked], atol=0.1)
    left = g.nearest(g.points[picked] - 0.8 * right, yaw)
    assert np.allclose(left.lateral_offset_m, -0.8, atol=0.02)
    # Facing the other way, the lane found must agree with the heading (the opposite lane on two-way roads).
    flipped = g.nearest(g.points[picked], yaw + np.pi)
    assert np.mean(np.cos(g.point_yaw[flipped.point] - (yaw + np.pi)) > 0) > 0.95
    plain = g.nearest(g.points[picked])
    assert np.allclose(plain.distance_m, 0.0, atol=1e-6)
    assert plain.lane.shape == plain.point.shape == plain.s.shape == (len(picked),)


def test_lane_point_interpolates_the_polyline(lane_graph: LaneGraph) -> None:
    g = lane_graph
    lane = int(np.argmax(g.lane_length_m))
    lo = g.lane_start[lane]
    xy, yaw = g.lane_point(lane, float(g.point_s[lo + 3]))
    assert np.allclose(xy, g.points[lo + 3]) and np.cos(yaw - g.point_yaw[lo + 3]) > 0.9999
    middle, _ = g.lane_point(lane, float(g.point_s[lo + 3] + g.point_s[lo + 4]) / 2)
    assert np.allclose(middle, g.points[lo + 3 : lo + 5].mean(axis=0))
    beyond, _ = g.lane_point(lane, 1e6)
    assert np.allclose(beyond, g.points[g.lane_start[lane + 1] - 1])


def test_conflicts_pair_crossing_or_merging_connectors(lane_graph: LaneGraph) -> None:
    g = lane_graph
    conflicts = {tuple(pair) for pair in g.conflicts.tolist()}
    assert conflicts and all(i < j for i, j in conflicts)
    starts, ends = lane_ends(g)
    for i, j in conflicts:
        assert g.lane_junction[i] >= 0 and g.lane_junction[i] == g.lane_junction[j]
        assert np.linalg.norm(starts[i] - starts[j]) > 0.5, "connectors from one lane only diverge"
    connectors = np.flatnonzero(g.lane_junction >= 0)
    for a in connectors:
        for b in connectors[connectors > a]:
            same_junction = g.lane_junction[a] == g.lane_junction[b]
            merge = np.linalg.norm(ends[a] - ends[b]) < 0.5 and np.linalg.norm(starts[a] - starts[b]) > 0.5
            if same_junction and merge:
                assert (a, b) in conflicts, f"merging connectors {a}, {b} are not a conflict pair"
    for junction in np.unique(g.lane_junction[connectors]):
        members = set(np.flatnonzero(g.lane_junction == junction).tolist())
        assert any(i in members for i, _ in conflicts), f"junction {junction} has no conflicts"


def test_neighbours_are_same_direction_lanes_of_the_same_road(lane_graph: LaneGraph) -> None:
    g = lane_graph
    for side in (g.left_neighbor, g.right_neighbor):
        for lane in np.flatnonzero(side >= 0):
            other = side[lane]
            assert g.lane_road_id[other] == g.lane_road_id[lane]
            assert g.lane_section_id[other] == g.lane_section_id[lane]
            assert np.sign(g.lane_lane_id[other]) == np.sign(g.lane_lane_id[lane])
            assert g.lane_junction[lane] == -1
    for lane in np.flatnonzero(g.left_neighbor >= 0):
        # The left neighbour lies to the left: negative lateral offset as seen from this lane.
        mid = (g.lane_start[lane] + g.lane_start[lane + 1]) // 2
        other = g.left_neighbor[lane]
        seen = g.nearest(g.points[mid][None], g.point_yaw[mid : mid + 1])
        offset = g.points[g.lane_start[other] + (mid - g.lane_start[lane])] - g.points[mid]
        assert seen.lane[0] == lane
        assert np.dot(offset, [-np.sin(g.point_yaw[mid]), np.cos(g.point_yaw[mid])]) < 0


def test_signals_and_the_lanes_they_control(lane_graph: LaneGraph) -> None:
    g = lane_graph
    assert g.signals.shape[1] == 3 and len(g.signal_ids) == len(g.signals) == len(set(g.signal_ids))
    xmin, ymin, xmax, ymax = g.bounds
    assert np.all((g.signals[:, 0] > xmin - 30) & (g.signals[:, 0] < xmax + 30))
    assert np.all((g.signals[:, 1] > ymin - 30) & (g.signals[:, 1] < ymax + 30))
    # Every light controls at least one lane, and every pair names a real light and lane.
    assert set(g.signal_lanes[:, 0].tolist()) == set(range(len(g.signals)))
    assert np.all((g.signal_lanes[:, 1] >= 0) & (g.signal_lanes[:, 1] < g.n_lanes))
    assert len(np.unique(g.signal_lanes, axis=0)) == len(g.signal_lanes)


# ---- command line -------------------------------------------------------------------------------------


def run_cli(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    code = main(["maps", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_list_info_route(capsys: pytest.CaptureFixture) -> None:
    town02 = str(shared_map_path("Town02"))
    code, out, _ = run_cli(capsys, "list")
    assert code == 0 and ".xodr" in out
    code, out, _ = run_cli(capsys, "info", town02, "--json")
    info = json.loads(out)
    assert code == 0 and info["name"] == "Town02" and info["junctions"] == 8
    assert {"name", "lanes", "junctions", "spawn_points", "lane_length_m", "signals"} <= set(info)
    code, out, _ = run_cli(capsys, "route", town02, "--from", "3", "--to", "70", "--json")
    route = json.loads(out)
    assert code == 0 and route["length_m"] > 100
    assert len(route["waypoints"]) == len(route["options"]) and len(route["waypoints"][0]) == 2
    assert {"LANEFOLLOW", "LEFT", "RIGHT"} <= set(route["options"])


def test_cli_render_writes_png(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "town.png"
    code, _, _ = run_cli(
        capsys, "render", str(shared_map_path("Town02")), "-o", str(out), "--route", "3", "70"
    )
    assert code == 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_generate_writes_a_loadable_town(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, out, _ = run_cli(capsys, "generate", "--out", str(tmp_path), "--names", "grid_small")
    assert code == 0 and (tmp_path / "grid_small.xodr").is_file() and "grid_small.xodr" in out
    code, out, _ = run_cli(capsys, "info", str(tmp_path / "grid_small.xodr"), "--json")
    assert code == 0 and json.loads(out)["spawn_points"] > 0


@pytest.mark.parametrize(
    ("content", "argv", "message"),
    [
        (None, ["info", "{dir}/missing.xodr"], "map file not found"),
        ("hello, not xml", ["info", "{file}"], "is not OpenDRIVE: invalid XML"),
        ("<osm><road/></osm>", ["info", "{file}"], "root element is <osm>"),
        ("<OpenDRIVE><header/></OpenDRIVE>", ["info", "{file}"], "has no <road> elements"),
        (straight_road_xodr("sidewalk"), ["info", "{file}"], "has no driving lanes"),
        (BROKEN_ROAD_XODR, ["info", "{file}"], "not valid OpenDRIVE"),
        (
            straight_road_xodr(),
            ["route", "{file}", "--from", "0", "--to", "99"],
            "goal spawn point 99 is out of range",
        ),
        (
            straight_road_xodr(),
            ["route", "{file}", "--from", "-1", "--to", "0"],
            "start spawn point -1 is out of range",
        ),
        (
            straight_road_xodr(),
            ["route", "{file}", "--from", "0", "--to", "9"],
            "no route from spawn point 0",
        ),
        (straight_road_xodr(), ["route", "{file}", "--from", "0", "--to", "north"], "neither a spawn index"),
        (None, ["info", "no_such_town"], "unknown map 'no_such_town'"),
        (None, ["generate", "--out", "{dir}", "--names", "nowhere"], "unknown town 'nowhere'"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, content: str | None, argv: list[str], message: str
) -> None:
    file = tmp_path / "map.xodr"
    if content is not None:
        file.write_text(content)
    code, out, err = run_cli(capsys, *[a.format(dir=tmp_path, file=file) for a in argv])
    assert code == 2
    lines = err.strip().splitlines()
    assert lines[-1].startswith("vlmrl: error: ") and message in lines[-1], err
    assert "Traceback" not in err and out == ""


def test_load_map_errors_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        load_map(tmp_path / "nothing.xodr")
