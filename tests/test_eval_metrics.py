"""The evaluation metrics (SR, RC, TD, CS, CR, ICT, DCF, TCF) and the leaderboard-style driving score
on constructed episode records, against numbers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlmrl.core.state import CollisionKind, DrivingState, Termination
from vlmrl.metrics import (
    INFRACTION_PENALTIES,
    OFF_ROUTE_LANES_M,
    RouteEpisode,
    RouteEpisodeAccumulator,
    driving_score,
    episode_infractions,
    infraction_penalty,
    infractions_per_km,
    route_completion,
    route_termination_shares,
    summarize_routes,
)


def episode(route_index: int = 0, **fields) -> RouteEpisode:
    """A record on a 200 m route: by default 300 steps, the whole route at 20 km/h, success."""
    values = {
        "map": "grid_small",
        "traffic": "regular",
        "seed": 0,
        "route_index": route_index,
        "repeat": 0,
        "start": route_index,
        "goal": route_index + 50,
        "episode_seed": 1,
        "route_length_m": 200.0,
        "steps": 300,
        "termination": "route_end",
        "success": True,
        "route_completion": 1.0,
        "distance_m": 200.0,
        "average_speed_kmh": 20.0,
        "collided": False,
        "collision_kind": None,
        "collision_speed_kmh": 0.0,
        "collision_step": None,
        "off_route_m": 0.0,
        "infractions": [],
    }
    values.update(fields)
    return RouteEpisode(**values)


def crash(
    route_index: int, steps: int, distance_m: float, speed: float, kind: str = "vehicle"
) -> RouteEpisode:
    infraction = "collisions_vehicle" if kind == "vehicle" else "collisions_layout"
    return episode(
        route_index,
        steps=steps,
        termination="collision",
        success=False,
        route_completion=route_completion(distance_m / 200.0),
        distance_m=distance_m,
        collided=True,
        collision_kind=kind,
        collision_speed_kmh=speed,
        collision_step=steps,
        infractions=[infraction],
    )


def test_no_collisions_all_successful():
    records = [episode(i, distance_m=200.0 + i, average_speed_kmh=10.0 * (i + 1)) for i in range(3)]
    m = summarize_routes(records)
    assert m["episodes"] == 3 and m["SR"] == 1.0 and m["RC"] == 1.0 and m["CR"] == 0.0 and m["CS"] == 0.0
    assert m["DCF"] == 0.0 and m["TCF"] == 0.0 and math.isnan(m["ICT"])
    assert math.isclose(m["AS"], 20.0)
    assert math.isclose(m["TD"], 603.0)  # one pass over the 3 routes: the reference sums its episodes
    assert m["DS"] == 1.0 and m["IP"] == 1.0 and m["arrival_rate"] == 1.0 and m["strict_success_rate"] == 1.0
    assert m["infractions_per_km"]["total"] == 0.0


def test_all_collisions():
    records = [crash(0, 100, 50.0, 12.0), crash(1, 200, 250.0, 6.0, kind="static"), crash(2, 50, 0.0, 0.0)]
    m = summarize_routes(records)
    # route 1 was driven to its end (and past it) before the crash: it arrived, but did not succeed
    assert m["SR"] == 0.0 and m["CR"] == 1.0 and math.isclose(m["arrival_rate"], 1 / 3)
    assert m["strict_success_rate"] == 0.0
    assert math.isclose(m["CS"], 6.0)
    assert math.isclose(m["RC"], (0.25 + 1.0 + 0.0) / 3)  # 250 m of a 200 m route: clipped at 1
    assert math.isclose(m["TCF"], (10.0 + 5.0 + 20.0) / 3)  # collisions per 1,000 steps
    # collisions per km, per episode; zero distance is floored at 1 m (the reference divided by zero)
    assert math.isclose(m["DCF"], (1 / 0.05 + 1 / 0.25 + 1 / 0.001) / 3)
    # ICT: steps since the previous collision of the same pass, routes driven in order
    assert math.isclose(m["ICT"], (100 + 200 + 50) / 3)
    assert math.isclose(m["DS"], (0.25 * 0.60 + 1.0 * 0.65 + 0.0) / 3)
    assert math.isclose(m["IP"], (0.60 + 0.65 + 0.60) / 3)
    assert route_termination_shares(records)["collision"] == 1.0


def test_ict_counts_the_steps_of_the_episodes_between_collisions():
    records = [
        crash(0, 100, 50.0, 5.0),
        episode(1, steps=400),
        episode(2, steps=300),
        crash(3, 60, 20.0, 5.0),
    ]
    assert summarize_routes(records)["ICT"] == (100 + (400 + 300 + 60)) / 2
    # a second seed is another pass: its count starts again
    other = [crash(0, 70, 10.0, 5.0, kind="static")]
    other[0].seed = 1
    assert summarize_routes(records + other)["ICT"] == (100 + 760 + 70) / 3


def test_zero_distance_and_no_records():
    stuck = episode(steps=1350, termination="stalled", success=False, route_completion=0.0, distance_m=0.0)
    stuck.infractions = episode_infractions(None, "stalled", 0.0)
    m = summarize_routes([stuck])
    assert stuck.infractions == ["vehicle_blocked"] and m["DCF"] == 0.0 and m["DS"] == 0.0 and m["IP"] == 1.0
    assert m["infractions_per_km"]["vehicle_blocked"] == 1000.0  # 1 per km of route driven, floored at 1 m
    empty = summarize_routes([])
    assert empty["episodes"] == 0 and all(math.isnan(empty[k]) for k in ("SR", "RC", "CR", "DS", "TD"))
    assert all(math.isnan(v) for v in route_termination_shares([]).values())


def test_route_completion_is_clipped_at_one():
    assert route_completion(1.37) == 1.0 and route_completion(-0.1) == 0.0 and route_completion(0.42) == 0.42
    acc = RouteEpisodeAccumulator()
    for i in range(4):
        state = DrivingState.zeros(1)
        state = DrivingState(**{name: value[0] for name, value in vars(state).items()})
        state.speed_kmh = np.asarray(10.0 * (i + 1))
        state.distance_step_m = np.asarray(5.0)
        state.distance_driven_m = np.asarray(5.0 * (i + 1))
        state.routes_completed = np.asarray(0.4 * (i + 1))  # 1.6 at the end: past the final waypoint
        state.lateral_offset_m = np.asarray(OFF_ROUTE_LANES_M + 1.0 if i == 2 else 0.5)
        state.success = np.asarray(i == 3)
        acc.step(state)
    record = acc.finish(
        Termination.ROUTE_END.name.lower(),
        **{k: v for k, v in vars(episode()).items() if k in ("map", "traffic", "seed", "route_index")},
        repeat=0,
        start=0,
        goal=1,
        episode_seed=3,
        route_length_m=20.0,
    )
    assert record.route_completion == 1.0 and record.success and record.steps == 4
    assert record.average_speed_kmh == 25.0 and record.distance_m == 20.0 and record.off_route_m == 5.0
    assert record.infractions == ["outside_route_lanes"] and not record.collided
    m = summarize_routes([record])
    assert m["RC"] == 1.0 and m["strict_success_rate"] == 0.0 and math.isclose(m["DS"], 1.0 - 5.0 / 20.0)


@pytest.mark.parametrize(
    ("infractions", "outside", "completion", "expected"),
    [
        ([], 0.0, 1.0, 1.0),
        (["collisions_vehicle"], 0.0, 1.0, 0.60),
        (["collisions_pedestrian", "collisions_vehicle", "collisions_layout"], 0.0, 1.0, 0.5 * 0.6 * 0.65),
        (["red_light", "red_light", "stop_infraction"], 0.0, 0.5, 0.5 * 0.7 * 0.7 * 0.8),
        (["collisions_layout", "outside_route_lanes"], 0.2, 0.8, 0.8 * 0.65 * 0.8),
        (["vehicle_blocked"], 0.0, 0.3, 0.3),  # ends the route: no coefficient, the lost completion counts
        (["route_dev", "route_timeout"], 0.0, 0.6, 0.6),
        (["collisions_vehicle"], 0.0, 1.5, 0.60),  # completion clipped at 1
    ],
)
def test_driving_score_by_hand(infractions, outside, completion, expected):
    assert math.isclose(driving_score(completion, infractions, outside), expected)
    assert math.isclose(infraction_penalty(infractions, outside), expected / min(completion, 1.0))


def test_leaderboard_coefficients_and_unknown_kinds():
    assert INFRACTION_PENALTIES == {
        "collisions_pedestrian": 0.50,
        "collisions_vehicle": 0.60,
        "collisions_layout": 0.65,
        "red_light": 0.70,
        "stop_infraction": 0.80,
    }
    with pytest.raises(ValueError, match="unknown infraction"):
        infraction_penalty(["speeding"])


def test_episode_infractions_map_our_events_to_leaderboard_kinds():
    assert episode_infractions(int(CollisionKind.VEHICLE), "collision", 0.0) == ["collisions_vehicle"]
    assert episode_infractions(int(CollisionKind.STATIC), "collision", 2.0) == [
        "collisions_layout",
        "outside_route_lanes",
    ]
    assert episode_infractions(None, "route_deviation", 0.0) == ["route_dev"]
    assert episode_infractions(None, "time_limit", 0.0) == ["route_timeout"]
    assert episode_infractions(None, "distance", 0.0) == ["route_timeout"]
    assert episode_infractions(None, "route_end", 0.0) == []


def test_infractions_per_km_pool_route_km_driven():
    records = [crash(0, 100, 100.0, 5.0), episode(1), episode(2, route_completion=0.5, distance_m=100.0)]
    rates = infractions_per_km(records)
    km = (0.5 * 200 + 200 + 0.5 * 200) / 1000.0
    assert math.isclose(rates["collisions_vehicle"], 1 / km) and math.isclose(rates["total"], 1 / km)
    assert rates["red_light"] == 0.0
