"""Scenario presets: reproducible, the event happens, the autopilot's outcome, the CLI's checks and eval."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_map_path, straight_road_xodr

from vlmrl.core.errors import UserError
from vlmrl.core.state import CollisionKind
from vlmrl.envs.autopilot import Autopilot
from vlmrl.maps.codes import RoadOption
from vlmrl.scenarios import SCENARIO_NAMES, scenario_names
from vlmrl.scenarios.registry import SCENARIOS, make_scenario_env

CRUISE_MS = 6.5


def drive(env, seed: int, spot: int | None, policy: str = "autopilot", max_steps: int = 1500):
    """One episode: (trace of ego and actor poses per step, final info). `blind` follows the route at a
    constant speed, yielding to nobody (the driver a cut-in is timed against)."""
    options = None if spot is None else {"spot": spot}
    env.reset(seed=seed, options=options)
    pilot = Autopilot()
    trace = []
    for _ in range(max_steps):
        action = pilot(env)
        if policy == "blind":
            action[1] = np.clip(0.5 * (CRUISE_MS - env.snapshot.ego_speed_ms), -1.0, 1.0)
        _, _, terminated, truncated, info = env.step(action)
        snap = env.snapshot
        trace.append(np.concatenate([snap.ego_xy, [snap.ego_yaw_rad], snap.actor_xy.ravel()]))
        if terminated or truncated:
            return trace, info
    raise AssertionError(f"the episode did not end within {max_steps} steps")


@pytest.fixture(scope="module")
def cut_in_env():
    env = make_scenario_env("cut_in", "grid_small", seed=0)
    yield env
    env.close()


def test_names_match_the_registry():
    assert tuple(SCENARIOS) == SCENARIO_NAMES
    assert scenario_names(["all"]) == SCENARIO_NAMES
    with pytest.raises(UserError, match="unknown scenario 'nope'"):
        scenario_names(["nope"])
    with pytest.raises(UserError, match="named twice"):
        scenario_names(["cut_in", "cut_in"])


def test_a_map_without_a_spot_is_refused(tmp_path):
    road = tmp_path / "straight.xodr"
    road.write_text(straight_road_xodr(length_m=300.0))
    with pytest.raises(UserError, match="cannot host scenario 'cut_in'"):
        make_scenario_env("cut_in", str(road))


def test_cut_in_is_reproducible(cut_in_env):
    first, info_a = drive(cut_in_env, seed=7, spot=None)
    second, info_b = drive(cut_in_env, seed=7, spot=None)
    assert info_a["scenario"] == info_b["scenario"]
    assert len(first) == len(second)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    other, info_c = drive(cut_in_env, seed=8, spot=None)
    assert info_c["scenario"]["spot"] != info_a["scenario"]["spot"] or len(other) != len(first)


def test_cut_in_car_ends_a_few_metres_ahead_of_a_driver_that_does_not_yield(cut_in_env):
    for spot in (0, 5):
        _, info = drive(cut_in_env, seed=0, spot=spot, policy="blind")
        outcome = info["scenario"]
        assert outcome["released"] and outcome["event"], outcome
        assert 0.0 < outcome["min_gap_m"] < 10.0, outcome  # merged in a few metres ahead of the bumper


def test_autopilot_survives_cut_in_on_town02():
    env = make_scenario_env("cut_in", str(shared_map_path("Town02")), seed=0)
    try:
        for spot in range(0, len(env.spots), 3):
            _, info = drive(env, seed=spot, spot=spot)
            assert info["termination"] == "route_end" and not bool(info["state"].collided), info
            assert info["scenario"]["event"], info["scenario"]  # it yields, and the car merges ahead
    finally:
        env.close()


def test_drive_cli_refuses_bad_scenario_input():
    for argv, message in (
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--scenario", "cut_in", "--start", "1", "--goal", "2"], "drop --start, --goal"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "vlmrl", "drive", *argv], capture_output=True, text=True, timeout=60
        )
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1


def test_drive_cli_runs_a_scenario():
    done = subprocess.run(
        [sys.executable, "-m", "vlmrl", "drive", "--scenario", "cut_in", "--seed", "3", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["summary"]["scenario"] == "cut_in" and result["summary"]["traffic"] == "empty"
    (episode,) = result["episodes"]
    assert episode["scenario"]["scenario"] == "cut_in" and episode["scenario"]["released"]


def test_eval_scenarios_end_to_end(tmp_path):
    out = tmp_path / "eval"
    argv = ["eval", "--policy", "autopilot", "--scenarios", "cut_in", "--seeds", "0", "1", "--out", str(out)]
    done = subprocess.run(
        [sys.executable, "-m", "vlmrl", *argv, "--no-progress"], capture_output=True, text=True, timeout=180
    )
    assert done.returncode == 0, done.stderr
    assert "cut_in grid_small" in done.stdout and "event" in done.stdout
    document = json.loads((out / "eval.json").read_text())
    (row,) = document["scenarios"]["summary"]
    assert (row["scenario"], row["map"], row["traffic"], row["episodes"]) == (
        "cut_in",
        "grid_small",
        "empty",
        2,
    )
    assert row["CR"] == 0.0 and row["event_rate"] == 1.0
    records = document["records"]
    assert [r["scenario"] for r in records] == ["cut_in", "cut_in"]
    assert all(r["outcome"]["released"] for r in records)
    spots = {s["index"] for s in document["scenarios"]["spots"]["cut_in"]["grid_small"]}
    assert {r["route_index"] for r in records} == spots


def test_eval_refuses_bad_scenario_input(tmp_path):
    for extra, message in (
        (["--scenarios", "nope"], "unknown scenario 'nope'"),
        (["--scenarios", "all", "cut_in"], "not both"),
        (["--scenarios", "cut_in", "--only-routes", "1"], "drop --routes / --only-routes"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "vlmrl", "eval", "--policy", "autopilot", "--out", str(tmp_path), *extra],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 2 and message in done.stderr, done.stderr


def test_red_light_runner_enters_on_red_while_the_ego_has_green_and_is_reproducible():
    env = make_scenario_env("red_light_runner", "grid_large", seed=0)
    try:
        first, info = drive(env, seed=4, spot=2)
        outcome = info["scenario"]
        assert outcome["released"] and outcome["event"], outcome
        assert (outcome["runner_light"], outcome["ego_light"]) == ("red", "green")
        assert info["termination"] == "route_end" and not bool(info["state"].collided)  # the autopilot yields
        second, again = drive(env, seed=4, spot=2)
        assert again["scenario"] == outcome
        assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    finally:
        env.close()


def test_red_light_runner_on_town02_turns_across_the_ego_at_its_t_junctions():
    env = make_scenario_env("red_light_runner", str(shared_map_path("Town02")), seed=0)
    try:
        assert len(env.spots) == 8  # every straight lit connector of its 8 T-junctions' through roads
        straight = {int(lane) for lane in np.flatnonzero(env.graph.lane_option == RoadOption.STRAIGHT)}
        assert all(spot.actor_lanes[0] not in straight for spot in env.spots)  # side-road runners turn
        for spot in (0, 5):
            _, info = drive(env, seed=spot, spot=spot)
            assert info["scenario"]["event"], info["scenario"]  # lights on the way timed: no long wait
            assert info["termination"] == "route_end" and not bool(info["state"].collided), info
            _, info = drive(env, seed=spot, spot=spot, policy="blind")
            assert info["scenario"]["event"] and info["termination"] == "collision", info
    finally:
        env.close()


@pytest.fixture(scope="module")
def parked_car_env():
    env = make_scenario_env("pedestrian_behind_parked_car", str(shared_map_path("Town02")), seed=0)
    yield env
    env.close()


def test_pedestrian_behind_parked_car_has_spots_on_the_towns():
    for town in ("Town01", "grid_small", "grid_large"):
        env = make_scenario_env(
            "pedestrian_behind_parked_car", str(shared_map_path(town)) if town[0] == "T" else town
        )
        try:
            assert len(env.spots) >= 10, (town, len(env.spots))
        finally:
            env.close()


def test_pedestrian_behind_parked_car_is_reproducible(parked_car_env):
    first, info_a = drive(parked_car_env, seed=3, spot=None)
    second, info_b = drive(parked_car_env, seed=3, spot=None)
    assert info_a["scenario"] == info_b["scenario"] and info_a["scenario"]["event"]
    assert len(first) == len(second)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))


def test_walker_steps_into_the_lane_within_stopping_range_and_a_driver_that_never_brakes_hits_it(
    parked_car_env,
):
    for spot in (0, 9):
        _, info = drive(parked_car_env, seed=spot, spot=spot, policy="blind")
        outcome = info["scenario"]
        assert outcome["released"] and outcome["event"], outcome
        speed, gap = outcome["ego_speed_ms"], outcome["gap_m"]
        comfortable_stop_m = speed * 0.5 + speed**2 / (2.0 * 3.5)  # 0.5 s to react, then 3.5 m/s2
        assert comfortable_stop_m < gap < 2.5 * speed, outcome  # it can just stop, and must act at once
        assert info["termination"] == "collision", info
        assert int(info["state"].collision_kind) == CollisionKind.PEDESTRIAN
        snap = parked_car_env.snapshot
        assert outcome["walker_id"] in snap.walker_ids.tolist()
        assert len(snap.actor_ids) == 1 and snap.actor_speed_ms[0] < 0.2  # the parked car, still there


def test_autopilot_stops_for_the_walker_from_behind_the_parked_car(parked_car_env):
    for spot in range(0, len(parked_car_env.spots), 5):
        _, info = drive(parked_car_env, seed=spot, spot=spot)
        assert info["scenario"]["event"], info["scenario"]
        assert info["termination"] == "route_end" and not bool(info["state"].collided), info


def test_eval_table_counts_red_lights_and_pedestrian_hits_where_measured(tmp_path, capsys):
    from vlmrl.cli.eval import print_table

    row = {
        "map": "Town02",
        "traffic": "empty",
        "infraction_counts": {"red_light": 3, "collisions_pedestrian": 2},
    }
    print_table([row], row, counted=("red_light", "collisions_pedestrian"))
    header, line = capsys.readouterr().out.splitlines()
    assert header.split()[-2:] == ["red", "ped"] and line.split()[-2:] == ["3", "2"]

    out = tmp_path / "eval"
    argv = ["eval", "--policy", "autopilot", "--scenarios", "pedestrian_behind_parked_car", "--seeds", "0"]
    done = subprocess.run(
        [sys.executable, "-m", "vlmrl", *argv, "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr
    header, line = done.stdout.splitlines()[:2]
    assert header.split()[-2:] == ["event", "ped"] and line.split()[-2:] == ["1.00", "0"], done.stdout
    measured = json.loads((out / "eval.json").read_text())["driving_score"]["not_measured"]
    assert "collisions_pedestrian" not in measured and "red_light" in measured  # the preset's own walkers


def test_queue_ahead_has_spots_on_the_towns():
    for town in ("grid_small", str(shared_map_path("Town01")), str(shared_map_path("Town02"))):
        env = make_scenario_env("queue_ahead", town, seed=0)
        try:
            assert len(env.spots) >= 10, town
            assert all(spot.actor_s == 25.0 and len(spot.actor_lanes) >= 2 for spot in env.spots)
        finally:
            env.close()


def test_autopilot_waits_behind_the_queued_car_and_follows_it_on_town02():
    from vlmrl.scenarios.queue_ahead import WAIT_S

    env = make_scenario_env("queue_ahead", str(shared_map_path("Town02")), seed=0)
    try:
        for spot in range(0, len(env.spots), 6):
            _, info = drive(env, seed=spot, spot=spot)
            outcome = info["scenario"]
            assert info["termination"] == "route_end" and not bool(info["state"].collided), info
            assert outcome["event"] and outcome["approach_speed_kmh"] > 5.0, outcome  # it came up at speed
            assert 1.0 < outcome["min_gap_m"] < 5.0, outcome  # and stopped a few metres behind
            assert outcome["drove_on_at_s"] - outcome["reached_at_s"] == pytest.approx(WAIT_S, abs=0.1)
    finally:
        env.close()


def test_a_driver_that_never_brakes_runs_into_the_back_of_the_standing_car():
    env = make_scenario_env("queue_ahead", "grid_small", seed=0)
    try:
        for spot in (0, 9):
            _, info = drive(env, seed=spot, spot=spot, policy="blind")
            assert info["termination"] == "collision" and info["collision_manner"] == ("rear_end", True), info
            assert info["scenario"]["drove_on_at_s"] is None  # the car was still standing
    finally:
        env.close()


def test_blocked_junction_has_spots_on_the_towns_each_crossing_the_egos_path_steeply():
    from vlmrl.scenarios.blocked_junction import CROSSING_ANGLE_DEG, crossing_point

    for town in ("grid_small", str(shared_map_path("Town01")), str(shared_map_path("Town02"))):
        env = make_scenario_env("blocked_junction", town, seed=0)
        try:
            assert len(env.spots) >= 10, town
            steep = np.radians(CROSSING_ANGLE_DEG)
            junction = env.graph.lane_junction
            for spot in env.spots:
                car_lane, ego_lane = spot.actor_lanes[0], spot.detail[0]
                assert steep <= crossing_point(env.graph, car_lane, ego_lane).angle_rad <= np.pi - steep
                assert junction[car_lane] == junction[ego_lane] >= 0  # two connectors of one junction
        finally:
            env.close()


def test_autopilot_waits_for_the_car_stopped_across_the_junction_on_town02():
    from vlmrl.scenarios.blocked_junction import WAIT_S

    env = make_scenario_env("blocked_junction", str(shared_map_path("Town02")), seed=0)
    try:
        for spot in range(0, len(env.spots), 6):
            _, info = drive(env, seed=spot, spot=spot)
            outcome = info["scenario"]
            assert info["termination"] == "route_end" and not bool(info["state"].collided), info
            assert outcome["event"] and outcome["released_at_s"] < outcome["stopped_at_s"], outcome
            assert outcome["min_gap_m"] > 3.0, outcome  # it stopped well short of the car's side
            if outcome["reached_at_s"] is not None:
                assert outcome["drove_on_at_s"] - outcome["reached_at_s"] == pytest.approx(WAIT_S, abs=0.1)
    finally:
        env.close()


def test_a_driver_that_never_brakes_runs_into_the_side_of_the_car_stopped_across_its_path():
    env = make_scenario_env("blocked_junction", "grid_small", seed=0)
    try:
        for spot in (0, 10):
            _, info = drive(env, seed=spot, spot=spot, policy="blind")
            assert info["termination"] == "collision" and info["collision_manner"] == ("angle", True), info
            outcome = info["scenario"]
            assert outcome["event"] and 0.0 < outcome["stop_gap_m"] < 10.0, outcome  # it stood just ahead
            assert outcome["drove_on_at_s"] is None  # and was still standing when hit
    finally:
        env.close()
