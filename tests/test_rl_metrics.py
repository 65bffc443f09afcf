"""The training metrics (AS, RC, TD, CS, CR, ICT, DCF, TCF) from per-step DrivingStates, by hand."""

from __future__ import annotations

import json
import math

import numpy as np

from vlmrl.core.state import DrivingState, Termination
from vlmrl.metrics import EpisodeAccumulator, summarize, termination_shares
from vlmrl.rl.monitor import EpisodeTracker


def step(speed: float, distance: float, routes: float, collision_speed: float | None = None) -> DrivingState:
    state = DrivingState.zeros(1)
    state = DrivingState(**{name: value[0] for name, value in vars(state).items()})
    state.speed_kmh = np.asarray(speed)
    state.distance_driven_m = np.asarray(distance)
    state.routes_completed = np.asarray(routes)
    if collision_speed is not None:
        state.collided = np.asarray(True)
        state.collision_speed_kmh = np.asarray(collision_speed)
        state.termination = np.asarray(int(Termination.COLLISION))
    return state


def test_episode_records_and_the_eight_metrics():
    env = EpisodeAccumulator()
    # episode 1: 4 steps at 10, 20, 30, 40 km/h, 500 m, 1.5 routes, no collision
    records = [
        env.step(step(10.0 * (i + 1), 125.0 * (i + 1), 0.375 * (i + 1)), done=i == 3) for i in range(4)
    ]
    assert records[:3] == [None] * 3
    # episode 2: 2 steps, hits a car at 18 km/h after 250 m; global step 6 = 6 steps since env creation
    records += [
        env.step(step(20.0, 100.0, 0.2), False),
        env.step(step(16.0, 250.0, 0.5, collision_speed=18.0), True),
    ]
    # episode 3: 10 steps, collision at 9 km/h after 2000 m, 10 steps after the previous collision
    records += [
        env.step(step(9.0, 2000.0, 4.0, collision_speed=9.0 if i == 9 else None), i == 9) for i in range(10)
    ]
    finished = [r for r in records if r is not None]
    assert [r.steps for r in finished] == [4, 2, 10]
    assert [r.inter_collision_steps for r in finished][1:] == [6.0, 10.0]
    m = summarize(finished)
    assert math.isclose(m["AS"], (25.0 + 18.0 + 9.0) / 3)
    assert math.isclose(m["RC"], (1.5 + 0.5 + 4.0) / 3)
    assert math.isclose(m["TD"], (500.0 + 250.0 + 2000.0) / 3)
    assert math.isclose(m["CS"], (0.0 + 18.0 + 9.0) / 3)
    assert math.isclose(m["CR"], 2 / 3)
    assert math.isclose(m["ICT"], 8.0)
    assert math.isclose(m["DCF"], (0.0 + 1 / 0.25 + 1 / 2.0) / 3)  # collisions per km, per episode
    assert math.isclose(m["TCF"], (0.0 + 1000 / 2 + 1000 / 10) / 3)  # collisions per 1,000 steps


def test_termination_shares_say_what_ended_the_episodes():
    env = EpisodeAccumulator()
    ends = [Termination.COLLISION, Termination.OFF_ROUTE, Termination.OFF_ROUTE, Termination.STALLED]
    records = []
    for reason in ends:
        state = step(10.0, 50.0, 0.1)
        state.termination = np.asarray(int(reason))
        records.append(env.step(state, done=True))
    shares = termination_shares(records)
    assert (shares["collision"], shares["off_route"], shares["stalled"], shares["route_end"]) == (
        0.25,
        0.5,
        0.25,
        0.0,
    )
    assert "none" not in shares and math.isclose(sum(shares.values()), 1.0)
    assert all(math.isnan(v) for v in termination_shares([]).values())


def test_no_episodes_gives_nan_and_zero_distance_does_not_divide_by_zero():
    assert all(math.isnan(v) for v in summarize([]).values())
    env = EpisodeAccumulator()
    record = env.step(step(0.0, 0.0, 0.0, collision_speed=0.0), True)
    assert summarize([record])["DCF"] == 1000.0  # floored at 1 m


def test_tracker_keeps_the_last_window_and_round_trips_its_state():
    tracker = EpisodeTracker(n_envs=2, window=3)
    for i in range(5):
        infos = [{"state": step(10.0 * i, 10.0, 0.1)}, {"state": step(5.0, 1.0, 0.0)}]
        tracker.observe(infos, np.array([True, i % 2 == 1]))
    assert tracker.episodes == 7 and len(tracker.recent) == 3
    restored = EpisodeTracker(n_envs=2, window=3)
    restored.load_state_dict(json.loads(json.dumps(tracker.state_dict())))  # as trainer.json stores it
    assert restored.episodes == 7
    np.testing.assert_equal(restored.metrics(), tracker.metrics())  # NaN-aware


def test_tracker_counts_the_training_scenarios_episodes_and_their_collisions_in_its_window():
    """Episodes whose last info holds "scenario" ran the training scenario: their share of the window and
    their collision rate, kept through a save and restore (a state saved before this: none ran one)."""
    tracker = EpisodeTracker(n_envs=1, window=4, scenario=True)
    assert math.isnan(tracker.scenario_metrics()["share"])
    for scripted, crashed in [(True, False), (True, True), (False, True), (False, False), (True, True)]:
        info = {"state": step(10.0, 1.0, 0.0, collision_speed=5.0 if crashed else None)}
        if scripted:
            info["scenario"] = {"scenario": "queue_ahead"}
        tracker.observe([info], np.array([True]))
    assert tracker.scenario_metrics() == {"share": 0.5, "CR": 1.0}  # the first episode left the window
    restored = EpisodeTracker(n_envs=1, window=4, scenario=True)
    restored.load_state_dict(json.loads(json.dumps(tracker.state_dict())))
    assert restored.scenario_metrics() == {"share": 0.5, "CR": 1.0}
    saved = tracker.state_dict()
    flags = [record.pop("scripted") for record in saved["recent"]]
    restored.load_state_dict(saved | {"recent_scripted": flags})  # the flags beside the records (2026-12-24)
    assert restored.scenario_metrics() == {"share": 0.5, "CR": 1.0}
    restored.load_state_dict(saved)  # saved before scenarios were tracked
    assert restored.scenario_metrics()["share"] == 0.0 and math.isnan(restored.scenario_metrics()["CR"])
