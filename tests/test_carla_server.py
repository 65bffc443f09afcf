"""Integration tests against a real CARLA server (marker `carla`). They run only when VLMRL_CARLA_HOST
names a reachable server (VLMRL_CARLA_PORT, default 2000; VLMRL_CARLA_TOWN, default Town02); the restart
tests also need CARLA_ROOT to start a server of their own on VLMRL_CARLA_SPARE_PORT (default 2300).

    VLMRL_CARLA_HOST=127.0.0.1 pytest -m carla tests/test_carla_server.py
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import pytest

from vlmrl.carla.client import answers, make_client
from vlmrl.config import CarlaConfig
from vlmrl.core.errors import WorldConnectionLost
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import VehicleControl

carla = pytest.importorskip("carla", reason="the carla client library is not installed")

pytestmark = pytest.mark.carla

HOST = os.environ.get("VLMRL_CARLA_HOST", "")
PORT = int(os.environ.get("VLMRL_CARLA_PORT", "2000"))
TOWN = os.environ.get("VLMRL_CARLA_TOWN", "Town02")
SPARE_PORT = int(os.environ.get("VLMRL_CARLA_SPARE_PORT", "2300"))


@pytest.fixture(scope="module")
def server() -> str:
    """The version of the server at VLMRL_CARLA_HOST:VLMRL_CARLA_PORT; skips when unset or silent."""
    if not HOST:
        pytest.skip("VLMRL_CARLA_HOST is not set: no CARLA server to run the integration tests against")
    version = answers(HOST, PORT, 5.0)
    if version is None:
        pytest.skip(f"no CARLA server answers at {HOST}:{PORT}")
    return version


def settings(**changes) -> CarlaConfig:
    base = {"host": HOST, "port": PORT, "launch": "never", "town": TOWN, "timeout_s": 30.0}
    return CarlaConfig.model_validate({**base, **changes})


def open_world(**changes):
    from vlmrl.carla import CarlaWorld

    return CarlaWorld("grid_small", settings(**changes), seed=0)


def live(ids: list[int]) -> list[int]:
    """Which of these actor ids the server still has (asked through a client of our own)."""
    world = make_client(HOST, PORT, 30.0).get_world()
    return [actor.id for actor in world.get_actors(ids)]


def test_doctor_reports_the_servers_version(server, capsys):
    from vlmrl.cli import main

    assert main(["doctor", "--host", HOST, "--port", str(PORT), "--json"]) == 0
    probe = json.loads(capsys.readouterr().out)["carla_server"]
    assert probe["reachable"] and probe["server_version"] == server


def test_reset_step_close(server):
    original = make_client(HOST, PORT, 30.0).get_world().get_settings()
    world = open_world()
    try:
        applied = world.world.get_settings()
        assert applied.synchronous_mode and applied.fixed_delta_seconds == pytest.approx(1 / 15)
        graph = world.graph
        assert graph.n_lanes > 0 and len(graph.spawn_points) > 10
        world.set_traffic(5)
        world.reset(1)
        x, y, yaw_deg = graph.spawn_points[0]
        snap = world.spawn_ego(x, y, yaw_deg)
        assert snap.has_ego and np.allclose(snap.ego_xy, (x, y), atol=0.05)
        assert math.cos(snap.ego_yaw_rad - math.radians(yaw_deg)) > 0.999
        start = snap.ego_xy.copy()
        for _ in range(30):
            snap = world.step(VehicleControl(steer=0.0, throttle=0.6, brake=0.0))
        assert snap.frame == 30 and snap.time_s == pytest.approx(2.0)
        assert np.hypot(*(snap.ego_xy - start)) > 1.0 and snap.ego_speed_ms > 0.5
        assert 0 < len(snap.actor_ids) <= 5
        assert snap.actor_xy.shape == (len(snap.actor_ids), 2) and snap.actor_extent.shape == (
            len(snap.actor_ids),
            2,
        )
        assert snap.signals.shape == (len(graph.signals),) and set(snap.signals.tolist()) <= {0, 1, 2, 3, 4}
        assert snap.ego_control.throttle == pytest.approx(0.6)
        ours = world.actors.ids()
        assert len(live(ours)) == len(ours)
    finally:
        world.close()
    assert live(ours) == []
    restored = make_client(HOST, PORT, 30.0).get_world().get_settings()
    assert restored.synchronous_mode == original.synchronous_mode
    assert restored.fixed_delta_seconds == original.fixed_delta_seconds


def test_a_collision_with_a_parked_vehicle_is_reported(server):
    world = open_world()
    parked = None
    try:
        graph = world.graph
        lane, s = int(graph.spawn_lane[0]), float(graph.spawn_s[0])
        if graph.lane_length_m[lane] < s + 15:
            pytest.skip("the first spawn point's lane is too short to park a car ahead")
        x, y, yaw_deg = graph.spawn_points[0]
        world.spawn_ego(x, y, yaw_deg)
        ahead, heading = graph.lane_point(lane, s + 14.0)
        blueprint = world.world.get_blueprint_library().find("vehicle.audi.tt")
        from vlmrl.carla.frames import transform_at

        parked = world.world.try_spawn_actor(
            blueprint, transform_at(ahead[0], ahead[1], math.degrees(heading), world._road_height(*ahead))
        )
        assert parked is not None
        events = []
        for _ in range(150):
            snap = world.step(VehicleControl(throttle=1.0))
            events = snap.collisions
            if events:
                break
        assert events, "the ego drove 10 s at full throttle toward a parked car without a collision"
        assert events[0].other_kind == CollisionKind.VEHICLE and events[0].other_id == parked.id
        assert events[0].speed_kmh > 1.0
    finally:
        if parked is not None:
            parked.destroy()
        world.close()


def test_every_spawned_actor_is_destroyed_on_reset_and_on_close_after_an_error(server):
    world = open_world(frame_source="camera")
    try:
        world.set_traffic(8)
        x, y, yaw_deg = world.graph.spawn_points[3]
        world.spawn_ego(x, y, yaw_deg)
        world.step(None)
        first = world.actors.ids()
        assert len(world.actors.ids("sensor")) == 3 and len(world.actors.ids("ego")) == 1
        world.reset(5)
        assert live(first) == []
        world.spawn_ego(x, y, yaw_deg)
        world.step(None)
        frame = world.camera_frame()
        assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 0
        second = world.actors.ids()
        with pytest.raises(ValueError, match="finite"):
            world.step(VehicleControl(steer=float("nan")))
    finally:
        world.close()
    assert live(second) == []


def test_walkers_are_spawned_walk_and_are_destroyed_with_their_controllers(server):
    world = open_world()
    try:
        world.set_pedestrians(12)
        world.reset(2)
        x, y, yaw_deg = world.graph.spawn_points[0]
        world.spawn_ego(x, y, yaw_deg)
        walkers, controllers = world.actors.ids("walker"), world.actors.ids("controller")
        assert 0 < len(controllers) <= len(walkers) <= 12
        for _ in range(45):
            snap = world.step(None)
        walking = len(snap.walker_ids)
        assert set(snap.walker_ids.tolist()) <= set(walkers) and walking == len(controllers)
        assert snap.walker_xy.shape == (walking, 2) and snap.walker_extent.shape == (walking, 2)
        assert np.isfinite(snap.walker_xy).all() and (snap.walker_speed_ms > 0.1).any(), "no walker walks"
        first = walkers + controllers
        world.reset(3)
        assert live(first) == []
        world.set_pedestrians(0)
        assert world.actors.ids("walker") == [] and world.actors.ids("controller") == []
        world.set_pedestrians(4)
        later = world.actors.ids("walker") + world.actors.ids("controller")
    finally:
        world.close()
    assert live(later) == []


def test_traffic_lights_reach_the_snapshots_signals(server):
    world = open_world()
    try:
        assert world._lights, f"no traffic light of {TOWN} matched the graph's OpenDRIVE signal ids"
        states = world.step(None).signals
        matched = [i for i, _ in world._lights]
        assert set(states[matched].tolist()) <= {0, 1, 2, 3} and len(set(matched)) == len(matched)
    finally:
        world.close()


def test_an_opendrive_map_generated_on_the_server_gives_the_simulators_graph(server):
    from vlmrl.maps import load_map

    world = open_world(town=None)
    try:
        expected = load_map("grid_small").arrays()
        got = world.graph.arrays()
        for key, value in expected.items():
            np.testing.assert_array_equal(got[key], value, err_msg=key)
    finally:
        world.close()


def test_a_thousand_autopilot_steps(server):
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.worlds import make_env

    env = make_env(world="carla", traffic="regular", seed=0, world_kwargs={"carla": settings()})
    ids: list[int] = []
    try:
        driver = Autopilot()
        env.reset(seed=0)
        distance, episodes = 0.0, 0
        for _ in range(1000):
            _, _, terminated, truncated, info = env.step(driver(env))
            distance += float(info["state"].distance_step_m)
            if terminated or truncated:
                episodes += 1
                env.reset()
        ids = env.unwrapped.world.actors.ids()
        assert distance > 100.0, f"the autopilot drove {distance:.0f} m in 1000 steps"
        assert episodes < 20
    finally:
        env.close()
    assert live(ids) == []


# ----------------------------------------------------------------------------- own server restarts


@pytest.fixture
def carla_root() -> str:
    root = os.environ.get("CARLA_ROOT")
    if not root or HOST not in ("127.0.0.1", "localhost"):
        pytest.skip("restart tests start their own server: set CARLA_ROOT and a local VLMRL_CARLA_HOST")
    return root


def test_reconnect_after_the_server_restarts(server, carla_root):
    world = open_world(port=SPARE_PORT, launch="auto", carla_root=carla_root, startup_timeout_s=300)
    try:
        assert world.server is not None
        world.set_traffic(4)
        x, y, yaw_deg = world.graph.spawn_points[0]
        world.spawn_ego(x, y, yaw_deg)
        for _ in range(10):
            world.step(VehicleControl(throttle=0.5))
        before = world._ego_pose
        os.killpg(world.server.pid, signal.SIGKILL)  # the server dies under the run
        world.server.process.wait()
        snap = world.step(VehicleControl(throttle=0.5))
        assert world.reconnects == 1 and snap.has_ego
        assert np.hypot(snap.ego_xy[0] - before[0], snap.ego_xy[1] - before[1]) < 2.0
        for _ in range(10):
            snap = world.step(VehicleControl(throttle=0.5))
        assert snap.frame >= 11
    finally:
        world.close()
    assert answers(HOST, SPARE_PORT, 2.0) is None  # close stopped the server it started


def test_a_server_that_stays_away_ends_in_world_connection_lost(server, carla_root):
    world = open_world(port=SPARE_PORT, launch="auto", carla_root=carla_root, reconnect_attempts=0)
    try:
        world.spawn_ego(*world.graph.spawn_points[0])
        os.killpg(world.server.pid, signal.SIGKILL)
        world.server.process.wait()
        started = time.monotonic()
        with pytest.raises(WorldConnectionLost, match=rf"{HOST}:{SPARE_PORT}.*--resume"):
            world.step(None)
        assert time.monotonic() - started < 60.0
    finally:
        world.close()
