"""Poses between real carla objects and ours, sensor bookkeeping, and actor bookkeeping (no server needed)."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from vlmrl.carla.actors import SpawnedActors
from vlmrl.carla.client import make_client
from vlmrl.carla.errors import SensorTimeout
from vlmrl.carla.frames import box_centres, origin_for_centre, planar, pose_of, speed_ms, transform_at
from vlmrl.carla.sensors import ContactLog, FrameSlot, collision_kind, on_image
from vlmrl.core.errors import WorldConnectionLost
from vlmrl.core.state import CollisionKind

carla = pytest.importorskip("carla", reason="the carla client library is not installed")


def test_pose_round_trips_through_carla_transforms():
    for yaw_deg in (-179.0, -90.0, 0.0, 33.5, 90.0, 180.0, 270.0, 450.0):
        t = transform_at(12.5, -3.25, yaw_deg, z=0.7)
        assert isinstance(t, carla.Transform) and t.location.z == pytest.approx(0.7)
        x, y, yaw = pose_of(t)
        assert (x, y) == pytest.approx((12.5, -3.25))
        assert -math.pi < yaw <= math.pi
        assert math.cos(yaw - math.radians(yaw_deg)) == pytest.approx(1.0)


def test_our_heading_and_right_normal_are_carlas_forward_and_right_vectors():
    """Left-handed frame, as ours: yaw turns +x toward +y, so 90 degrees faces +y and its right is -x."""
    for yaw_deg in (0.0, 90.0, -135.0, 17.0):
        t = transform_at(0.0, 0.0, yaw_deg)
        _, _, yaw = pose_of(t)
        forward, right = t.get_forward_vector(), t.get_right_vector()
        assert (forward.x, forward.y) == pytest.approx((math.cos(yaw), math.sin(yaw)), abs=1e-6)
        # DrivingState's lateral offset is + to the right: the right normal (-sin, cos) of the heading.
        assert (right.x, right.y) == pytest.approx((-math.sin(yaw), math.cos(yaw)), abs=1e-6)


def test_box_centres_match_carlas_own_transform_of_the_bounding_box():
    rng = np.random.default_rng(3)
    n = 50
    origin = rng.uniform(-300, 300, size=(n, 2))
    yaw_deg = rng.uniform(-180, 180, size=n)
    offset = rng.uniform(-1.5, 1.5, size=(n, 2))
    ours = box_centres(origin, np.radians(yaw_deg), offset)
    for i in range(n):
        box = carla.BoundingBox(
            carla.Location(x=float(offset[i, 0]), y=float(offset[i, 1]), z=0.8), carla.Vector3D(2.4, 1.1, 0.8)
        )
        world = transform_at(origin[i, 0], origin[i, 1], yaw_deg[i]).transform(box.location)
        assert (world.x, world.y) == pytest.approx(tuple(ours[i]), abs=1e-4)


def test_origin_for_centre_inverts_the_box_offset():
    for yaw_deg, offset in ((0.0, (0.0, 0.0)), (90.0, (0.3, 0.0)), (-37.0, (-0.2, 0.15))):
        ox, oy = origin_for_centre(10.0, 20.0, yaw_deg, offset)
        centre = transform_at(ox, oy, yaw_deg).transform(carla.Location(x=offset[0], y=offset[1]))
        assert (centre.x, centre.y) == pytest.approx((10.0, 20.0), abs=1e-4)


def test_speed_is_the_3d_norm_and_velocity_the_planar_part():
    v = carla.Vector3D(3.0, -4.0, 12.0)
    assert speed_ms(v) == pytest.approx(13.0)
    assert planar(v) == (3.0, -4.0)


def test_collision_kinds_leave_out_the_road_surface():
    assert collision_kind("vehicle.audi.tt") == CollisionKind.VEHICLE
    assert collision_kind("static.road") == CollisionKind.NONE
    for other in (
        "static.sidewalk",
        "static.pole",
        "static.building",
        "walker.pedestrian.0001",
        "traffic.unknown",
    ):
        assert collision_kind(other) == CollisionKind.STATIC


def test_contact_log_hands_out_events_by_frame():
    log = ContactLog()
    for frame, item in ((5, "a"), (6, "b"), (5, "c"), (8, "d")):
        log.record(frame, item)
    assert log.take(5) == ["a", "c"]
    assert log.take(5) == []
    assert log.take(7) == ["b"]
    log.clear()
    assert log.take(100) == []


def test_frame_slot_waits_for_the_frame_delivered_by_another_thread():
    slot = FrameSlot()
    image = np.zeros((4, 4, 3), dtype=np.uint8)
    later = threading.Timer(0.1, slot.put, args=(12, image))
    later.start()
    assert slot.wait(12, timeout_s=5.0) is image
    slot.put(11, np.ones((4, 4, 3), dtype=np.uint8))  # an older frame never replaces a newer one
    assert slot.wait(12, timeout_s=0.1) is image
    later.join()


def test_a_silent_camera_raises_after_its_timeout_as_a_lost_server():
    slot = FrameSlot("camera")
    slot.put(3, np.zeros((2, 2, 3), dtype=np.uint8))
    started = time.monotonic()
    with pytest.raises(SensorTimeout, match="no image for frame 4 within 0.3 s") as caught:
        slot.wait(4, timeout_s=0.3)
    assert 0.25 < time.monotonic() - started < 2.0
    assert isinstance(caught.value, WorldConnectionLost)  # the trainer checkpoints and exits for --resume
    assert len(str(caught.value).splitlines()) == 1


def test_camera_callback_turns_bgra_into_rgb():
    slot = FrameSlot()
    bgra = np.zeros((2, 3, 4), dtype=np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 255  # B, G, R, A
    # carla.Image cannot be built without a server; the callback reads only these four attributes of it.
    on_image(slot)(SimpleNamespace(raw_data=bgra.tobytes(), height=2, width=3, frame=7))
    rgb = slot.wait(7, 0.1)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [30, 20, 10]


def test_actor_bookkeeping_destroys_sensors_first_with_real_commands():
    actors = SpawnedActors()
    actors.add(11, "background")
    actors.add(7, "ego")
    actors.add(12, "background")
    actors.add(8, "sensor")
    actors.add(9, "sensor")
    assert actors.destroy_order() == [8, 9, 7, 11, 12]
    commands = actors.destroy_commands()
    assert all(isinstance(c, carla.command.DestroyActor) for c in commands)
    assert [c.actor_id for c in commands] == [8, 9, 7, 11, 12]
    assert [c.actor_id for c in actors.destroy_commands("background")] == [11, 12]
    assert actors.ids("sensor") == [8, 9] and len(actors) == 5 and 7 in actors
    actors.discard(7)
    assert 7 not in actors and actors.get(7) is None
    with pytest.raises(ValueError, match="unknown actor role"):
        actors.add(1, "pedestrian")


def test_a_destroy_that_cannot_reach_the_server_keeps_the_ids_for_a_retry(closed_port):
    actors = SpawnedActors()
    actors.add(21, "ego")
    actors.add(22, "background")
    client = make_client("127.0.0.1", closed_port, 0.5)
    with pytest.raises(RuntimeError, match="time-out"):
        actors.destroy(client)
    assert actors.ids() == [21, 22]
    actors.forget("background")
    assert actors.ids() == [21]
    actors.forget()
    assert len(actors) == 0
    actors.destroy(client)  # nothing left: no request is sent


@pytest.fixture
def closed_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_camera_frame_env_takes_the_vlm_frame_from_the_worlds_camera_once_per_step():
    """carla.frame_source: camera routes the env's vlm_frame() to the world's camera_frame(); here the
    world is the simulator with a camera_frame() of its own (a CarlaWorld needs a server)."""
    from vlmrl.maps import load_map
    from vlmrl.sim.world import SimWorld
    from vlmrl.worlds import CameraFrameEnv

    class CameraSim(SimWorld):
        frame_source = "camera"
        calls = 0

        def camera_frame(self) -> np.ndarray:
            self.calls += 1
            return np.full((224, 224, 3), self.frame % 256, dtype=np.uint8)

    world = CameraSim(load_map("grid_small"), seed=0)
    env = CameraFrameEnv(world, traffic="empty", seed=0)
    env.reset(seed=0)
    assert env.vlm_frame()[0, 0, 0] == world.frame and env.vlm_frame() is env.vlm_frame()
    assert world.calls == 1
    env.step(np.array([0.0, 0.5]))
    assert env.vlm_frame()[0, 0, 0] == world.frame % 256 and world.calls == 2
    env.close()


def test_collision_events_one_per_partner_road_left_out_static_only_after_settling():
    from vlmrl.carla.sensors import Contact, collision_events

    contacts = [
        Contact(100, 0, "static.road", 5.0),  # the road surface: never
        Contact(101, 0, "static.terrain", 80.0),  # the spawn's drop: frame <= 104
        Contact(103, 57, "vehicle.audi.tt", 900.0),  # a vehicle counts at once
        Contact(103, 57, "vehicle.audi.tt", 300.0),  # same partner: one event
        Contact(105, 0, "static.pole", 400.0),
        Contact(106, 0, "static.building", 100.0),  # all static partners are one (-1)
        Contact(106, 58, "vehicle.tesla.model3", 50.0),
    ]
    events = collision_events(contacts, 21.6, settled_after_frame=104)
    assert [(e.actor_id, e.other_id, e.other_kind) for e in events] == [
        (0, 57, CollisionKind.VEHICLE),
        (0, -1, CollisionKind.STATIC),
        (0, 58, CollisionKind.VEHICLE),
    ]
    assert all(e.speed_kmh == 21.6 for e in events)
    assert collision_events(contacts[:2], 1.0, settled_after_frame=104) == []
