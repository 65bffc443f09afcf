"""The manner of a vehicle collision (rear-end, rear-ended, sideswipe, head-on, angle) from the snapshot of
its first contact: by hand on constructed snapshots, in the records that count it, and from the env's
info on real crashes of the embedded simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlmrl.core.collision_manner import COLLISION_MANNERS, collision_manner
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import CollisionEvent, VehicleControl, WorldSnapshot
from vlmrl.metrics import EpisodeAccumulator, RouteEpisodeAccumulator, collisions_by_manner, manner_shares

EGO_XY = np.array([10.0, 20.0])
HALF = np.array([2.2, 1.0])  # half length, half width


def contact(car_xy, car_yaw_rad: float, car_speed_ms: float, partner: int = 7, kind=CollisionKind.VEHICLE):
    """The snapshot of a contact with one car at `car_xy` metres from the ego, which faces +y at 5 m/s."""
    return WorldSnapshot(
        time_s=0.0,
        frame=0,
        ego_xy=EGO_XY,
        ego_yaw_rad=np.pi / 2,
        ego_speed_ms=5.0,
        ego_velocity=np.array([0.0, 5.0]),
        ego_control=VehicleControl(),
        ego_extent=HALF,
        actor_ids=np.array([3, 7]),
        actor_xy=np.array([[60.0, 60.0], EGO_XY + np.asarray(car_xy)]),
        actor_yaw_rad=np.array([0.0, car_yaw_rad]),
        actor_speed_ms=np.array([9.0, car_speed_ms]),
        actor_extent=np.stack([HALF, HALF]),
        collisions=[CollisionEvent(0, partner if kind == CollisionKind.VEHICLE else -1, int(kind), 18.0)],
        off_road=False,
        signals=np.zeros(0, np.int64),
    )


NORTH, EAST, SOUTH = np.pi / 2, 0.0, -np.pi / 2


@pytest.mark.parametrize(
    ("car_xy", "car_yaw_rad", "car_speed_ms", "expected"),
    [
        ((0.0, 4.5), NORTH, 0.0, ("rear_end", True)),  # into the back of a queued car
        ((0.6, 4.4), NORTH + 0.3, 4.0, ("rear_end", False)),  # a slower car ahead, a little askew
        ((0.0, -4.5), NORTH, 8.0, ("rear_ended", False)),  # a car behind runs into the ego
        ((2.0, 1.0), NORTH, 6.0, ("sideswipe", False)),  # the next lane, same way
        ((-2.0, 0.5), SOUTH, 6.0, ("sideswipe", False)),  # the next lane, the other way
        ((0.3, 4.5), SOUTH, 6.0, ("head_on", False)),
        ((0.0, 4.0), EAST, 0.1, ("angle", True)),  # a car standing across the lane
        ((3.0, 2.0), EAST + 0.8, 5.0, ("angle", False)),  # a turning car at a junction
    ],
)
def test_manner_by_hand(car_xy, car_yaw_rad, car_speed_ms, expected):
    assert collision_manner(contact(car_xy, car_yaw_rad, car_speed_ms)) == expected


def test_no_vehicle_contact_has_no_manner_and_a_missing_partner_is_unknown():
    assert collision_manner(contact((0.0, 4.5), NORTH, 0.0, kind=CollisionKind.STATIC)) is None
    assert collision_manner(contact((0.0, 4.5), NORTH, 0.0, partner=99)) == ("unknown", None)


def test_records_and_counts_keep_the_first_collisions_manner():
    from dataclasses import fields

    from vlmrl.core.state import DrivingState

    def state(collided: bool) -> DrivingState:
        """One step's (0-d) state, with a vehicle collision or without."""
        values = {f.name: getattr(DrivingState.zeros(1), f.name)[0] for f in fields(DrivingState)}
        values["collided"] = np.bool_(collided)
        values["collision_kind"] = np.int64(CollisionKind.VEHICLE if collided else CollisionKind.NONE)
        return DrivingState(**values)

    records, trained = [], []
    for car_xy, yaw, speed in (((0.0, 4.5), NORTH, 0.0), ((0.0, -4.5), NORTH, 8.0), ((0.0, 4.5), NORTH, 3.0)):
        manner = collision_manner(contact(car_xy, yaw, speed))
        later = collision_manner(contact((2.0, 1.0), NORTH, 6.0))  # a later contact: ignored
        evaluation, training = RouteEpisodeAccumulator(), EpisodeAccumulator()
        evaluation.step(state(False))
        evaluation.step(state(True), manner=manner)
        evaluation.step(state(True), manner=later)
        records.append(evaluation.finish("collision", **WHERE))
        training.step(state(False), done=False)
        training.step(state(True), done=False, manner=manner)
        trained.append(training.step(state(True), done=True, manner=later))
    expected = [("rear_end", True), ("rear_ended", False), ("rear_end", False)]
    assert [(r.collision_manner, r.collision_partner_standing) for r in records] == expected
    assert [(r.collision_manner, r.collision_partner_standing) for r in trained] == expected
    counts = collisions_by_manner(records)
    assert list(counts) == list(COLLISION_MANNERS) and collisions_by_manner(trained) == counts
    assert counts["rear_end"] == {"collisions": 2, "partner_standing": 1}
    assert counts["rear_ended"] == {"collisions": 1, "partner_standing": 0}
    assert sum(n["collisions"] for n in counts.values()) == 3
    shares = manner_shares([*trained, training.step(state(False), done=True)])  # and one without a crash
    assert shares["rear_end"] == 0.5 and shares["rear_ended"] == 0.25 and shares["partner_standing"] == 0.25
    assert shares["angle"] == 0.0 and np.isnan(manner_shares([])["rear_end"])


WHERE = {
    "map": "grid_small",
    "traffic": "dense",
    "seed": 0,
    "route_index": 0,
    "repeat": 0,
    "start": 0,
    "goal": 1,
    "episode_seed": 0,
    "route_length_m": 100.0,
}


def test_real_crashes_of_a_reckless_ego_get_their_manner_from_the_envs_info():
    """The autopilot's steering at full throttle in dense traffic runs into the cars ahead of it."""
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.worlds import make_env

    env = make_env("grid_small", "dense", seed=3)
    pilot, manners = Autopilot(), []
    for episode in range(12):
        env.reset(seed=episode)
        accumulator = RouteEpisodeAccumulator()
        for _ in range(600):
            action = pilot(env)
            action[1] = 1.0
            _, _, terminated, truncated, info = env.step(action)
            accumulator.step(info["state"], manner=info.get("collision_manner"))
            if terminated or truncated:
                break
        record = accumulator.finish(info["termination"], **WHERE)
        if record.collision_kind == "vehicle":
            manners.append(record.collision_manner)
        if len(manners) >= 4:
            break
    env.close()
    assert len(manners) >= 4 and "unknown" not in manners and None not in manners
    assert "rear_end" in manners


def test_eval_prints_the_manners_in_one_line(capsys):
    from vlmrl.cli.eval import print_manners

    counts = {manner: {"collisions": 0, "partner_standing": 0} for manner in COLLISION_MANNERS}
    print_manners(counts)
    assert capsys.readouterr().out == ""  # no vehicle collision, no line
    counts["rear_end"] = {"collisions": 3, "partner_standing": 2}
    counts["angle"] = {"collisions": 1, "partner_standing": 0}
    print_manners(counts)
    assert capsys.readouterr().out == (
        "vehicle collisions by manner: rear_end 3 (the other car standing: 2), angle 1\n"
    )


def test_the_failure_video_list_names_a_collisions_manner(capsys):
    from vlmrl.cli.eval import print_videos

    video = {"video": "v/route_5.mp4", "termination": "collision", "same_as_evaluated": True}
    print_videos(
        [
            video | {"collision_manner": "rear_end", "collision_partner_standing": True},
            video | {"collision_manner": None, "collision_partner_standing": None, "termination": "stalled"},
        ],
        Path("v"),
    )
    assert capsys.readouterr().out.splitlines()[1:] == [
        "  v/route_5.mp4  collision (rear_end, the other car standing)",
        "  v/route_5.mp4  stalled",
    ]
