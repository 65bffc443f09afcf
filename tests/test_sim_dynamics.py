"""Ego dynamics: speed reaches and holds an equilibrium, full lock traces the expected circle, no reversing."""

import math

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.core.world import EgoParams, VehicleControl
from vlmrl.sim.dynamics import EgoState, longitudinal_accel, step_bicycle
from vlmrl.sim.world import DT, SimWorld

PARAMS = EgoParams()


def drive(state: EgoState, steer: float, throttle: float, brake: float, steps: int) -> np.ndarray:
    """Run the bicycle and return the (steps, 4) trajectory of rear x, y, yaw, speed."""
    out = np.empty((steps, 4))
    for k in range(steps):
        step_bicycle(state, steer, throttle, brake, PARAMS, DT)
        out[k] = state.rear_x, state.rear_y, state.yaw_rad, state.speed_ms
    return out


def test_straight_run_accelerates_to_and_holds_the_pedal_equilibrium():
    trace = drive(EgoState(0.0, 0.0, 0.0, 0.0), 0.0, 0.3, 0.0, steps=int(150 / DT))
    speed = trace[:, 3]
    assert np.all(np.diff(speed) >= -1e-12), "constant throttle from rest must never slow the car"
    last_10_s = speed[-int(10 / DT) :]
    assert last_10_s.max() - last_10_s.min() < 0.01 * last_10_s.mean()
    assert abs(longitudinal_accel(float(speed[-1]), 0.3, 0.0, PARAMS)) < 0.01
    assert 15.0 < speed[-1] < PARAMS.top_speed_ms
    np.testing.assert_allclose(trace[:, 1], 0.0, atol=1e-9)  # straight ahead along +x
    np.testing.assert_allclose(trace[:, 2], 0.0, atol=1e-12)


def test_speed_never_exceeds_top_speed_and_brakes_to_a_stop_without_reversing():
    state = EgoState(0.0, 0.0, 0.0, 0.0)
    full = drive(state, 0.0, 1.0, 0.0, steps=int(200 / DT))
    assert full[:, 3].max() < PARAMS.top_speed_ms
    x_at_brake = state.rear_x
    braking = drive(state, 0.0, 0.0, 1.0, steps=int(20 / DT))
    assert braking[-1, 3] == 0.0
    assert np.all(np.diff(braking[:, 0]) >= 0.0), "the car must never roll backwards"
    stopping_distance = braking[-1, 0] - x_at_brake
    v0 = full[-1, 3]
    assert stopping_distance <= v0**2 / (2 * PARAMS.max_brake_ms2) + v0 * DT


def test_full_lock_traces_a_circle_of_wheelbase_over_tan_max_angle():
    state = EgoState(0.0, 0.0, 0.0, 3.0)
    trace = drive(state, 1.0, 0.05, 0.0, steps=600)
    xy = trace[:, :2]
    # Least-squares circle fit: x^2 + y^2 + D x + E y + F = 0.
    a = np.column_stack([xy, np.ones(len(xy))])
    d, e, f = np.linalg.lstsq(a, -(xy**2).sum(axis=1), rcond=None)[0]
    centre = np.array([-d / 2, -e / 2])
    radius = math.sqrt(centre @ centre - f)
    expected = PARAMS.wheelbase_m / math.tan(math.radians(PARAMS.max_steer_deg))
    assert PARAMS.min_turn_radius_m == pytest.approx(expected)
    assert radius == pytest.approx(expected, rel=1e-3)
    assert 3.5 < expected < 4.5
    np.testing.assert_allclose(np.linalg.norm(xy - centre, axis=1), radius, rtol=1e-3)
    assert centre[1] > 0, "positive steer turns right (toward +y in CARLA's frame)"


@pytest.fixture(scope="module")
def town02_world():
    from vlmrl.maps import load_map

    return SimWorld(load_map(str(shared_map_path("Town02"))), seed=0)


def test_world_smooths_steer_clips_pedals_and_rejects_nan(town02_world):
    world = town02_world
    world.reset(0)
    x, y, yaw = world.graph.spawn_points[0]
    world.spawn_ego(float(x), float(y), float(yaw))
    snap = world.step(VehicleControl(steer=1.0, throttle=2.0, brake=-1.0))
    assert snap.ego_control.steer == pytest.approx(0.25)
    assert snap.ego_control.throttle == 1.0 and snap.ego_control.brake == 0.0
    snap = world.step(VehicleControl(steer=1.0))
    assert snap.ego_control.steer == pytest.approx(0.75 * 0.25 + 0.25 * 1.0)
    with pytest.raises(ValueError, match="finite"):
        world.step(VehicleControl(steer=float("nan")))


def test_spawned_ego_box_centre_and_heading_match_the_pose(town02_world):
    world = town02_world
    world.reset(0)
    snap = world.spawn_ego(10.0, -5.0, 90.0)
    np.testing.assert_allclose(snap.ego_xy, [10.0, -5.0], atol=1e-9)
    assert snap.ego_yaw_rad == pytest.approx(math.pi / 2)
    assert snap.ego_speed_ms == 0.0 and snap.has_ego
    snap = world.step(VehicleControl(throttle=1.0))
    assert snap.ego_xy[1] > -5.0 and abs(snap.ego_xy[0] - 10.0) < 1e-9
    np.testing.assert_allclose(snap.ego_velocity, [0.0, snap.ego_speed_ms], atol=1e-9)
