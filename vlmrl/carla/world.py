"""CarlaWorld: the World protocol over a CARLA server (0.9.13 to 0.9.16), through the `carla` client.

One world holds one server connection: synchronous mode at 15 fps (fixed delta, restored on close), the
town (a CARLA level by name, or our .xodr through `generate_opendrive_world`), the ego
(`vehicle.tesla.model3`, role `hero`) with collision and lane-invasion sensors and optionally the
reference's top-down RGB camera, background vehicles on the Traffic Manager's autopilot (its own
port, synchronous, seeded, hybrid physics), and walkers (set_pedestrians) steered by CARLA's AI walker
controllers on the town's pedestrian navigation. Snapshots carry the same values the embedded simulator
gives: box centres, yaws in radians, collision events with partner id and kind, the off-road flag by
the simulator's rule on the same LaneGraph, and traffic-light states in the graph's signal order.

A lost server (a request or tick that fails) is reconnected up to `carla.reconnect_attempts` times
(restarting the server when vlmrl started it, reloading the town, respawning traffic and the ego at its
last pose); then `WorldConnectionLost` tells the trainer to checkpoint and exit for `--resume`.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from vlmrl.carla.actors import SpawnedActors
from vlmrl.carla.client import carla_module, connect, port_open
from vlmrl.carla.frames import box_centres, origin_for_centre, planar, pose_of, speed_ms, transform_at
from vlmrl.carla.maps import SPAWN_LIFT_M, graph_of, level_name, on_road, spawn_heights
from vlmrl.carla.sensors import (
    SETTLE_FRAMES,
    ContactLog,
    FrameSlot,
    collision_events,
    on_collision,
    on_image,
    on_lane_invasion,
)
from vlmrl.carla.server import CarlaServer, carla_root, is_local
from vlmrl.config import CarlaConfig
from vlmrl.core.errors import UserError, WorldConnectionLost
from vlmrl.core.geometry import to_ego_frame
from vlmrl.core.graph import LaneGraph
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import EGO_ID, CollisionEvent, EgoParams, SignalState, VehicleControl, WorldSnapshot
from vlmrl.maps.source import MapSource, resolve_map

DT = 1.0 / 15.0
CLEAR_RADIUS_M = 10.0  # background vehicles this close to a (re)spawned ego are moved elsewhere (as SimWorld)
LOAD_TIMEOUT_S = 300.0  # client timeout while a level loads or an OpenDRIVE world is generated
RECONNECT_BACKOFF_S = 2.0  # first wait before a reconnect; doubled each attempt, at most 30 s
EGO_BLUEPRINT = "vehicle.tesla.model3"
BACKGROUND_BLUEPRINTS = (
    "vehicle.tesla.model3",
    "vehicle.audi.tt",
    "vehicle.chevrolet.impala",
)  # the reference's
WALKER_BLUEPRINTS = "walker.pedestrian.*"
WALKER_CONTROLLER = "controller.ai.walker"
WALKER_SPEED_RANGE_MS = (1.0, 1.6)  # each walker's pace, drawn uniformly (as the simulator's walkers)
WALKER_CROSS_FACTOR = 0.1  # share of walkers CARLA's navigation lets cross roads
WALKER_IDLE_S = 3.0  # a walker standing this long (arrived, or stuck) is sent to a new destination
CAMERA_MOUNT_M = (
    5.2,
    -1.6,
    6.4,
)  # the reference's CLIP camera: ahead, right (negative: left), up of the ego origin
CAMERA_FOV_DEG = 110.0
WEATHER = {
    "cloudiness": 100.0,
    "precipitation": 0.0,
    "sun_altitude_angle": 45.0,
}  # one weather, train and eval

T = TypeVar("T")


def with_reconnects(
    operation: Callable[[], T],
    reconnect: Callable[[BaseException, int], None],
    attempts: int,
    lost: Callable[[BaseException, int], BaseException],
) -> T:
    """operation(); after a RuntimeError, reconnect(cause, attempt) and run it again, with at most `attempts`
    reconnect attempts in all (a failed reconnect counts too); then raise lost(last cause, attempts)."""
    used = 0
    while True:
        try:
            return operation()
        except RuntimeError as exc:
            cause: BaseException = exc
        while True:
            used += 1
            if used > attempts:
                raise lost(cause, attempts) from cause
            try:
                reconnect(cause, used)
                break
            except RuntimeError as exc:
                cause = exc


class SpawnError(Exception):
    """The ego could not be placed: something vlmrl did not spawn occupies the place."""


@dataclass
class _Vehicle:
    """A background vehicle's handle, box (half extents and offset in its frame, m) and last pose."""

    actor: Any
    extent: np.ndarray  # float64 (2,) half length, half width, m
    offset: np.ndarray  # float64 (2,) box centre in the actor's frame, m
    xy: np.ndarray  # float64 (2,) box centre, m
    yaw_rad: float
    speed_ms: float = 0.0


@dataclass
class _Walker:
    """A walker's handle, its AI controller's, box half extents (m), last pose and standing time."""

    actor: Any
    controller: Any
    extent: np.ndarray  # float64 (2,) half length, half width, m
    xy: np.ndarray  # float64 (2,) box centre, m
    yaw_rad: float
    speed_ms: float = 0.0
    idle_s: float = 0.0


class CarlaWorld:
    """A World on a CARLA server. `map_source` is env.map (a shipped town or an .xodr) unless carla.town
    names a CARLA level; `rank` picks env k's server and Traffic Manager ports for parallel envs."""

    graph: LaneGraph

    def __init__(
        self,
        map_source: str,
        config: CarlaConfig | None = None,
        *,
        rank: int = 0,
        seed: int | None = 0,
        steer_smoothing: float = 0.75,
        off_road_margin_m: float = 1.0,
        ego_params: EgoParams | None = None,
    ) -> None:
        carla_module()
        if not 0.0 <= steer_smoothing < 1.0:
            raise ValueError(f"steer_smoothing must be in [0, 1), got {steer_smoothing}")
        self.config = config = config or CarlaConfig.model_validate({})
        self.host, self.port, self.tm_port = config.host, config.port_for(rank), config.tm_port_for(rank)
        self.source: MapSource | None = None if config.town else resolve_map(map_source)
        self.dt = DT
        self.steer_smoothing = steer_smoothing
        self.ego_params = ego_params or EgoParams()
        self.off_road_margin_m = off_road_margin_m
        self.frame_source = config.frame_source
        self.actors = SpawnedActors()
        self.server: CarlaServer | None = None
        self.client: Any = None
        self.world: Any = None
        self.tm: Any = None
        self.server_version: str | None = None
        self.reconnects = 0
        self.lane_invasions: list[tuple[str, ...]] = []  # marking types the ego crossed on the last step
        self.n_vehicles = 0
        self.n_walkers = 0
        self.time_s, self.frame, self.server_frame = 0.0, 0, 0
        self.applied = VehicleControl()
        self._original_settings: Any = None
        self._collisions, self._crossings, self._camera = ContactLog(), ContactLog(), FrameSlot()
        self._ego: Any = None
        self._ego_pose: tuple[float, float, float] | None = None  # box centre x, y (m), yaw (rad)
        self._ego_velocity = np.zeros(2)
        self._ego_speed = 0.0
        self._ego_offset = np.zeros(2)
        self._ego_extent = np.array([self.ego_params.half_length_m, self.ego_params.half_width_m])
        self._vehicles: dict[int, _Vehicle] = {}
        self._walkers: dict[int, _Walker] = {}
        self._settled_after_frame = 0  # static contacts up to this server frame are the spawn's drop
        self._closed = False
        try:
            self._start()
            self.reset(seed)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------------- protocol

    def reset(self, seed: int | None) -> None:
        """Re-seed, destroy every actor we spawned (the ego too), respawn the background vehicles and
        walkers."""
        main, respawn, tm, walking = np.random.SeedSequence(seed).spawn(4)
        self.rng = np.random.default_rng(main)
        self._respawn_rng = np.random.default_rng(respawn)
        self._walker_rng = np.random.default_rng(walking)
        self._tm_seed = int(tm.generate_state(1)[0] % (2**31 - 1))
        self._guard(self._reset_actors)
        self.time_s, self.frame = 0.0, 0
        self.applied = VehicleControl()

    def spawn_ego(self, x: float, y: float, yaw_deg: float) -> WorldSnapshot:
        """Place (or teleport) the ego at rest with its box centre at (x, y); nearby traffic is moved away."""
        return self._guard(self._place_ego, float(x), float(y), float(yaw_deg))

    def set_traffic(self, n_vehicles: int) -> None:
        """Replace the background traffic by n_vehicles new autopilot vehicles (fewer if spawn points run out)."""
        if n_vehicles < 0:
            raise ValueError(f"n_vehicles must be >= 0, got {n_vehicles}")
        self.n_vehicles = int(n_vehicles)
        self._guard(self._replace_background)

    def set_pedestrians(self, n_walkers: int) -> None:
        """Replace the walkers by n_walkers new ones at random places of the town's pedestrian navigation
        (fewer where it has no place or the server refuses one), each walking to random destinations."""
        if n_walkers < 0:
            raise ValueError(f"n_walkers must be >= 0, got {n_walkers}")
        self.n_walkers = int(n_walkers)
        self._guard(self._replace_walkers)

    def step(self, control: VehicleControl | None) -> WorldSnapshot:
        """Apply the (steer-smoothed) control, tick the server once (1/15 s), read the snapshot."""
        if self._ego is not None:
            self._apply_control(control or VehicleControl())
        return self._guard(self._tick)

    def close(self) -> None:
        """Destroy every actor we spawned, restore the server's settings, stop a server we started; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.client is not None:
                try:
                    self._destroy_ours()
                    if self.tm is not None:
                        self.tm.set_synchronous_mode(False)
                    if self.world is not None and self._original_settings is not None:
                        self.world.apply_settings(self._original_settings)
                except RuntimeError as exc:
                    warnings.warn(
                        f"closing the CARLA world at {self.host}:{self.port}: {exc} (the server is gone, "
                        "so are its actors)",
                        stacklevel=2,
                    )
        finally:
            if self.server is not None:
                self.server.stop()
                self.server = None

    def __enter__(self) -> CarlaWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------ extras

    def camera_frame(self) -> np.ndarray:
        """The top-down RGB camera's image of the last tick, (S, S, 3) uint8 (carla.frame_source: camera);
        SensorTimeout when it does not arrive within carla.sensor_timeout_s."""
        if self.frame_source != "camera":
            raise ValueError("this CarlaWorld has no camera: set carla.frame_source to 'camera'")
        return self._camera.wait(self.server_frame, self.config.sensor_timeout_s)

    # ----------------------------------------------------------------------- connection and town

    def _start(self) -> None:
        """Connect (starting a server first when none answers and a CARLA root is known), then open the town."""
        root = carla_root(self.config.carla_root)
        if (
            self.config.launch == "auto"
            and root is not None
            and is_local(self.host)
            and not port_open(self.host, self.port)
        ):
            self.server = CarlaServer(root, self.port, extra_args=tuple(self.config.server_args))
            self.server.start(self.host)
            self.server.wait_until_ready(self.host, self.config.startup_timeout_s)
        self.client, self.server_version = connect(self.host, self.port, self.config.timeout_s)
        self._original_settings = self.client.get_world().get_settings()
        self._open()

    def _open(self) -> None:
        """Load the town, apply synchronous settings, configure the Traffic Manager, compile the map."""
        carla = carla_module()
        self.client.set_timeout(max(self.config.timeout_s, LOAD_TIMEOUT_S))
        try:
            world = self._load_world()
            cmap = world.get_map()  # the whole OpenDRIVE in one answer: seconds for large towns
        finally:
            self.client.set_timeout(self.config.timeout_s)
        self.world = world  # from here on, close() puts the server's settings back
        self._episode = world.id  # actor ids are ours only in this episode of this server
        settings = world.get_settings()
        settings.synchronous_mode = True
        settings.fixed_delta_seconds = DT
        settings.no_rendering_mode = self.frame_source != "camera"  # BEV frames need no rendering
        world.apply_settings(settings)
        self.tm = tm = self.client.get_trafficmanager(self.tm_port)
        tm.set_synchronous_mode(True)
        tm.set_hybrid_physics_mode(True)
        tm.set_hybrid_physics_radius(self.config.hybrid_physics_radius_m)
        tm.set_global_distance_to_leading_vehicle(self.config.distance_to_leading_m)
        if self.frame_source == "camera":
            world.set_weather(carla.WeatherParameters(**WEATHER))
        name = self.config.town or (self.source.name if self.source is not None else None)
        digest = hashlib.sha256(cmap.to_opendrive().encode("utf-8")).hexdigest()
        if getattr(self, "_map_digest", digest) != digest:
            raise WorldConnectionLost(
                f"the CARLA server at {self.host}:{self.port} came back with another map: restart it "
                "with the run's town, then resume"
            )
        self._map_digest = digest
        graph = graph_of(cmap, name)
        self.graph, self._cmap = graph, cmap
        self._heights = spawn_heights(cmap, graph)
        library = world.get_blueprint_library()
        self._ego_blueprint = library.find(EGO_BLUEPRINT)
        self._ego_blueprint.set_attribute("role_name", "hero")
        self._background_blueprints = [library.find(name) for name in BACKGROUND_BLUEPRINTS]
        self._walker_blueprints = list(library.filter(WALKER_BLUEPRINTS))
        self._controller_blueprint = library.find(WALKER_CONTROLLER)
        self._sensor_blueprints = {
            kind: library.find(kind)
            for kind in ("sensor.other.collision", "sensor.other.lane_invasion", "sensor.camera.rgb")
        }
        self._lights = self._match_lights(world)
        # The first synchronous frame of a fresh town; frame numbers start over on a restarted server.
        self.server_frame = int(world.tick(max(self.config.timeout_s, LOAD_TIMEOUT_S)))

    def _load_world(self) -> Any:
        """The requested CARLA level, or our OpenDRIVE generated as a world."""
        carla = carla_module()
        town = self.config.town
        if town:
            current = self.client.get_world()
            if level_name(current.get_map().name) == town:
                return current
            available = sorted(level_name(m) for m in self.client.get_available_maps())
            if town not in available:
                raise UserError(
                    f"the CARLA server at {self.host}:{self.port} has no level {town!r}: use one of "
                    f"{', '.join(available)}, or unset carla.town to load env.map's OpenDRIVE"
                )
            return self.client.load_world(town)
        assert self.source is not None
        parameters = carla.OpendriveGenerationParameters(
            vertex_distance=2.0,
            max_road_length=50.0,
            wall_height=1.0,
            additional_width=0.6,
            smooth_junctions=True,
            enable_mesh_visibility=True,
        )
        return self.client.generate_opendrive_world(self.source.text(), parameters)

    def _match_lights(self, world: Any) -> list[tuple[int, Any]]:
        """(graph signal index, traffic-light actor) for every light whose OpenDRIVE id the graph knows."""
        index = {str(signal_id): i for i, signal_id in enumerate(self.graph.signal_ids)}
        matched = []
        for light in world.get_actors().filter("traffic.traffic_light"):
            i = index.get(str(light.get_opendrive_id()))
            if i is not None:
                matched.append((i, light))
        return matched

    # ------------------------------------------------------------------------- failure handling

    def _guard(self, operation: Callable[..., T], *args: Any) -> T:
        """Run a server operation, reconnecting after carla's RuntimeErrors (timeouts, lost connections)."""
        return with_reconnects(
            lambda: operation(*args), self._reconnect, self.config.reconnect_attempts, self._lost
        )

    def _lost(self, cause: BaseException, attempts: int) -> WorldConnectionLost:
        return WorldConnectionLost(
            f"lost the CARLA server at {self.host}:{self.port} ({cause}); {attempts} reconnect attempt(s) failed: "
            f"restart it, then `vlmrl train --resume RUN_DIR` continues from the last checkpoint"
        )

    def _reconnect(self, cause: BaseException, attempt: int) -> None:
        """Wait, restart our own server if it died (or stays silent), reconnect, reload the town, respawn
        traffic and the ego at its last pose; RuntimeError when this attempt fails."""
        time.sleep(min(RECONNECT_BACKOFF_S * 2 ** (attempt - 1), 30.0))
        try:
            if self.server is not None and (not self.server.alive() or attempt > 1):
                self.server.stop()
                self.actors.forget()  # gone with the server
                self.server.start(self.host)
                self.server.wait_until_ready(self.host, self.config.startup_timeout_s)
            self.client, self.server_version = connect(self.host, self.port, self.config.timeout_s)
        except UserError as exc:
            raise RuntimeError(str(exc)) from exc  # one more failed attempt
        self._destroy_ours()
        self._forget_handles()
        self._open()
        self._spawn_background(self.n_vehicles, self.rng, self._ego_centre())
        self._spawn_walkers(self.n_walkers, self.rng)
        if self._ego_pose is not None:
            x, y, yaw = self._ego_pose
            self._place_ego(x, y, math.degrees(yaw))
        self.reconnects += 1
        warnings.warn(
            f"reconnected to the CARLA server at {self.host}:{self.port} after: {cause}", stacklevel=3
        )

    def _same_episode(self) -> bool:
        """Whether the server still runs the episode our actor ids belong to (a restarted server or a
        reloaded world reuses ids for other actors, which must never be destroyed)."""
        return self.world is not None and self.client.get_world().id == self._episode

    def _destroy_ours(self) -> None:
        """Destroy our actors where the server still has them; forget them where it cannot."""
        if self._same_episode():
            self.actors.destroy(self.client)
        else:
            self.actors.forget()

    def _forget_handles(self) -> None:
        self._ego = None
        self._vehicles.clear()
        self._walkers.clear()
        self._collisions.clear()
        self._crossings.clear()
        self._camera.clear()

    # --------------------------------------------------------------------------------- actors

    def _reset_actors(self) -> None:
        self._destroy_ours()
        self._forget_handles()
        self._ego_pose = None
        self.tm.set_random_device_seed(self._tm_seed)
        self._spawn_background(self.n_vehicles, self._respawn_rng, None)
        self._spawn_walkers(self.n_walkers, self._walker_rng)

    def _replace_background(self) -> None:
        self.actors.destroy(self.client, "background")
        self._vehicles.clear()
        self._spawn_background(self.n_vehicles, self.rng, self._ego_centre())

    def _spawn_background(self, n: int, rng: np.random.Generator, avoid_xy: np.ndarray | None) -> None:
        """Spawn n autopilot vehicles at free spawn points (away from avoid_xy), trying further points
        where the server refuses one; fewer when the map runs out of free points."""
        if n <= 0:
            return
        carla = carla_module()
        command = carla.command
        points = self.graph.spawn_points
        free = np.ones(len(points), dtype=bool)
        for vehicle in self._vehicles.values():  # keep a car length from the vehicles already there
            free &= np.hypot(*(points[:, :2] - vehicle.xy).T) > 2 * self.ego_params.half_length_m
        if avoid_xy is not None:
            free &= np.hypot(*(points[:, :2] - avoid_xy).T) > CLEAR_RADIUS_M
        candidates = list(rng.permutation(np.flatnonzero(free)))
        spawned: list[tuple[int, int]] = []  # (actor id, spawn index)
        while candidates and len(spawned) < n:
            batch: list[Any] = []
            chosen: list[int] = []
            while candidates and len(batch) < n - len(spawned):
                i = int(candidates.pop(0))
                blueprint = self._background_blueprints[int(rng.integers(len(self._background_blueprints)))]
                if blueprint.has_attribute("color"):
                    colours = blueprint.get_attribute("color").recommended_values
                    blueprint.set_attribute("color", colours[int(rng.integers(len(colours)))])
                blueprint.set_attribute("role_name", "autopilot")
                x, y, yaw_deg = points[i]
                spawn = command.SpawnActor(blueprint, transform_at(x, y, yaw_deg, self._heights[i]))
                batch.append(spawn.then(command.SetAutopilot(command.FutureActor, True, self.tm_port)))
                chosen.append(i)
            for i, response in zip(chosen, self.client.apply_batch_sync(batch, False), strict=True):
                if not response.error:
                    spawned.append((int(response.actor_id), i))
        if not spawned:
            return
        for actor_id, _ in spawned:  # registered before the next request, which may fail
            self.actors.add(actor_id, "background")
        index_of = dict(spawned)
        for actor in self.world.get_actors([actor_id for actor_id, _ in spawned]):
            box = actor.bounding_box
            x, y, yaw_deg = points[index_of[actor.id]]
            self.actors.add(actor.id, "background", actor)
            self._vehicles[actor.id] = _Vehicle(
                actor,
                np.array([box.extent.x, box.extent.y]),
                np.array([box.location.x, box.location.y]),
                self._centre(x, y, math.radians(yaw_deg), np.array([box.location.x, box.location.y])),
                math.radians(yaw_deg),
            )

    def _replace_walkers(self) -> None:
        self.actors.destroy(self.client, "controller")
        self.actors.destroy(self.client, "walker")
        self._walkers.clear()
        self._spawn_walkers(self.n_walkers, self.rng)

    def _spawn_walkers(self, n: int, rng: np.random.Generator) -> None:
        """Spawn n walkers at random navigation points (CARLA's pedestrian seed drawn from rng), each with
        an AI controller, started after one tick and sent to a random destination at its own pace."""
        if n <= 0 or not self._walker_blueprints:
            return
        carla = carla_module()
        command, world = carla.command, self.world
        world.set_pedestrians_seed(int(rng.integers(2**31 - 1)))
        world.set_pedestrians_cross_factor(WALKER_CROSS_FACTOR)
        places = [p for p in (world.get_random_location_from_navigation() for _ in range(n)) if p is not None]
        batch = []
        for place in places:
            blueprint = self._walker_blueprints[int(rng.integers(len(self._walker_blueprints)))]
            if blueprint.has_attribute("is_invincible"):
                blueprint.set_attribute("is_invincible", "false")
            batch.append(command.SpawnActor(blueprint, carla.Transform(place)))
        walker_ids = [int(r.actor_id) for r in self.client.apply_batch_sync(batch, False) if not r.error]
        for walker_id in walker_ids:  # registered before the next request, which may fail
            self.actors.add(walker_id, "walker")
        controls = [command.SpawnActor(self._controller_blueprint, carla.Transform(), i) for i in walker_ids]
        pairs = [
            (walker_id, int(r.actor_id))
            for walker_id, r in zip(walker_ids, self.client.apply_batch_sync(controls, False), strict=True)
            if not r.error
        ]
        for _, controller_id in pairs:
            self.actors.add(controller_id, "controller")
        # The controllers need the walkers' first pose from the server before they start.
        self.server_frame = int(world.tick(self.config.timeout_s))
        handles = {a.id: a for a in world.get_actors([i for pair in pairs for i in pair])}
        for walker_id, controller_id in pairs:
            walker, controller = handles.get(walker_id), handles.get(controller_id)
            if walker is None or controller is None:
                continue
            self.actors.add(walker_id, "walker", walker)
            self.actors.add(controller_id, "controller", controller)
            controller.start()
            self._send_somewhere(controller)
            controller.set_max_speed(float(rng.uniform(*WALKER_SPEED_RANGE_MS)))
            box = walker.bounding_box
            x, y, yaw = pose_of(walker.get_transform())
            self._walkers[walker_id] = _Walker(
                walker, controller, np.array([box.extent.x, box.extent.y]), np.array([x, y]), yaw
            )

    def _place_ego(self, x: float, y: float, yaw_deg: float) -> WorldSnapshot:
        carla = carla_module()
        centre = np.array([x, y])
        nearby = [i for i, v in self._vehicles.items() if float(np.hypot(*(v.xy - centre))) < CLEAR_RADIUS_M]
        if nearby:
            self.client.apply_batch_sync([carla.command.DestroyActor(i) for i in nearby], False)
            for i in nearby:
                self.actors.discard(i)
                self._vehicles.pop(i, None)
        if self._ego is None:
            self._spawn_ego(x, y, yaw_deg)
        else:
            ox, oy = origin_for_centre(x, y, yaw_deg, (self._ego_offset[0], self._ego_offset[1]))
            self._ego.set_transform(transform_at(ox, oy, yaw_deg, self._road_height(x, y)))
            self._ego.set_target_velocity(carla.Vector3D())
            self._ego.set_target_angular_velocity(carla.Vector3D())
        self._ego.apply_control(carla.VehicleControl(throttle=0.0, steer=0.0, brake=1.0))
        self.applied = VehicleControl()
        self._ego_pose = (x, y, math.radians(yaw_deg))
        self._ego_velocity, self._ego_speed = np.zeros(2), 0.0
        self._spawn_background(len(nearby), self.rng, centre)
        self._collisions.take(self.server_frame)  # contacts from before the teleport are not this episode's
        self._settled_after_frame = self.server_frame + SETTLE_FRAMES
        return self._snapshot([], self._off_road())

    def _spawn_ego(self, x: float, y: float, yaw_deg: float) -> None:
        """Spawn the hero vehicle with its box centre at (x, y), then its sensors attached to it."""
        carla = carla_module()
        ox, oy = origin_for_centre(x, y, yaw_deg, (self._ego_offset[0], self._ego_offset[1]))
        ego = self.world.try_spawn_actor(
            self._ego_blueprint, transform_at(ox, oy, yaw_deg, self._road_height(x, y))
        )
        if ego is None:
            raise SpawnError(
                f"cannot spawn the ego at ({x:.1f}, {y:.1f}) on the CARLA server at {self.host}:{self.port}: "
                "the place is occupied by an actor vlmrl did not spawn (another client's?)"
            )
        self.actors.add(ego.id, "ego", ego)
        self._ego = ego
        box = ego.bounding_box
        self._ego_extent = np.array([box.extent.x, box.extent.y])
        offset = np.array([box.location.x, box.location.y])
        if np.any(np.abs(offset - self._ego_offset) > 1e-3):  # learnt from the first spawn: place it exactly
            self._ego_offset = offset
            ox, oy = origin_for_centre(x, y, yaw_deg, (offset[0], offset[1]))
            ego.set_transform(transform_at(ox, oy, yaw_deg, self._road_height(x, y)))
        self._attach("sensor.other.collision", carla.Transform(), on_collision(self._collisions))
        self._attach("sensor.other.lane_invasion", carla.Transform(), on_lane_invasion(self._crossings))
        if self.frame_source == "camera":
            size = str(self.config.camera_size_px)
            blueprint = self._sensor_blueprints["sensor.camera.rgb"]
            blueprint.set_attribute("image_size_x", size)
            blueprint.set_attribute("image_size_y", size)
            blueprint.set_attribute("fov", str(CAMERA_FOV_DEG))
            ahead, right, up = CAMERA_MOUNT_M
            mount = carla.Transform(carla.Location(x=ahead, y=right, z=up), carla.Rotation(pitch=-90.0))
            self._attach("sensor.camera.rgb", mount, on_image(self._camera))

    def _attach(self, kind: str, mount: Any, callback: Callable[[Any], None]) -> None:
        sensor = self.world.spawn_actor(self._sensor_blueprints[kind], mount, attach_to=self._ego)
        self.actors.add(sensor.id, "sensor", sensor)
        sensor.listen(callback)

    def _road_height(self, x: float, y: float) -> float:
        carla = carla_module()
        wp = self._cmap.get_waypoint(carla.Location(x=x, y=y, z=0.0), lane_type=carla.LaneType.Driving)
        return (wp.transform.location.z if wp is not None else 0.0) + SPAWN_LIFT_M

    # ---------------------------------------------------------------------------------- stepping

    def _apply_control(self, control: VehicleControl) -> None:
        self.applied = control.applied_after(self.applied, self.steer_smoothing)

    def _tick(self) -> WorldSnapshot:
        carla = carla_module()
        if self._ego is not None:
            a = self.applied
            self._ego.apply_control(carla.VehicleControl(throttle=a.throttle, steer=a.steer, brake=a.brake))
        self.server_frame = int(self.world.tick(self.config.timeout_s))
        self.time_s += self.dt
        self.frame += 1
        snapshot = self.world.get_snapshot()
        for actor_id in list(self._vehicles):
            state = snapshot.find(actor_id)
            if state is None:  # gone from the server (fell off the map): forget it
                self._vehicles.pop(actor_id)
                self.actors.discard(actor_id)
                continue
            vehicle = self._vehicles[actor_id]
            x, y, yaw = pose_of(state.get_transform())
            vehicle.xy = self._centre(x, y, yaw, vehicle.offset)
            vehicle.yaw_rad, vehicle.speed_ms = yaw, speed_ms(state.get_velocity())
        self._update_walkers(snapshot)
        collisions: list[CollisionEvent] = []
        if self._ego is not None:
            state = snapshot.find(self._ego.id)
            if state is None:
                raise RuntimeError("the ego vehicle vanished from the server's snapshot")
            x, y, yaw = pose_of(state.get_transform())
            centre = self._centre(x, y, yaw, self._ego_offset)
            velocity = state.get_velocity()
            self._ego_pose = (float(centre[0]), float(centre[1]), yaw)
            self._ego_velocity, self._ego_speed = np.array(planar(velocity)), speed_ms(velocity)
            collisions = self._ego_collisions()
            self.lane_invasions = self._crossings.take(self.server_frame)
        return self._snapshot(collisions, self._off_road())

    def _update_walkers(self, snapshot: Any) -> None:
        """Walkers' poses from the server's snapshot (gone ones forgotten); one standing WALKER_IDLE_S is
        sent to a new random destination."""
        for walker_id in list(self._walkers):
            state = snapshot.find(walker_id)
            if state is None:
                self._walkers.pop(walker_id)
                self.actors.discard(walker_id)
                continue
            walker = self._walkers[walker_id]
            x, y, walker.yaw_rad = pose_of(state.get_transform())
            walker.xy, walker.speed_ms = np.array([x, y]), speed_ms(state.get_velocity())
            walker.idle_s = walker.idle_s + self.dt if walker.speed_ms < 0.05 else 0.0
            if walker.idle_s >= WALKER_IDLE_S:
                self._send_somewhere(walker.controller)
                walker.idle_s = 0.0

    def _send_somewhere(self, controller: Any) -> None:
        """Give a walker's AI controller a random destination on the navigation (none found: it stays)."""
        destination = self.world.get_random_location_from_navigation()
        if destination is not None:
            controller.go_to_location(destination)

    @staticmethod
    def _centre(x: float, y: float, yaw_rad: float, offset: np.ndarray) -> np.ndarray:
        """The box centre (2,) m of an actor whose origin is (x, y) m, yaw in radians."""
        return box_centres(np.array([[x, y]]), np.array([yaw_rad]), offset.reshape(1, 2))[0]

    def _ego_collisions(self) -> list[CollisionEvent]:
        """This tick's ego collision events (static contacts while a fresh spawn settles left out). Walkers
        count as PEDESTRIAN partners by id, from the sensor or from box contact (AI-controlled walkers
        have their collisions turned off by CARLA, so the sensor may miss them)."""
        contacts = self._collisions.take(self.server_frame)
        speed_kmh = 3.6 * self._ego_speed
        hit = {c.other_id for c in contacts if c.other_type.startswith("walker.")} | self._touching_walkers()
        others = [c for c in contacts if not c.other_type.startswith("walker.")]
        kind = int(CollisionKind.PEDESTRIAN)
        walkers = [CollisionEvent(EGO_ID, walker_id, kind, speed_kmh) for walker_id in sorted(hit)]
        return collision_events(others, speed_kmh, self._settled_after_frame) + walkers

    def _touching_walkers(self) -> set[int]:
        """Ids of our walkers whose box overlaps the ego's (the walker's box taken square to the ego)."""
        if not self._walkers or self._ego_pose is None:
            return set()
        ids = list(self._walkers)
        xy = np.array([self._walkers[i].xy for i in ids])
        reach = np.array([self._walkers[i].extent.max() for i in ids])
        x, y, yaw = self._ego_pose
        local = np.abs(to_ego_frame(xy, np.array([x, y]), yaw))
        touching = (local[:, 0] < self._ego_extent[0] + reach) & (local[:, 1] < self._ego_extent[1] + reach)
        return {ids[k] for k in np.flatnonzero(touching)}

    # ---------------------------------------------------------------------------------- snapshot

    def _ego_centre(self) -> np.ndarray | None:
        return None if self._ego_pose is None else np.array(self._ego_pose[:2])

    def _off_road(self) -> bool:
        centre = self._ego_centre()
        return centre is not None and not bool(on_road(self.graph, centre, self.off_road_margin_m)[0])

    def _signals(self) -> np.ndarray:
        # UNKNOWN for the graph's signals no light actor matched.
        states = np.full(len(self.graph.signals), int(SignalState.UNKNOWN), dtype=np.int64)
        for i, light in self._lights:
            states[i] = int(light.state)
        return states

    def _snapshot(self, collisions: list[CollisionEvent], off_road: bool) -> WorldSnapshot:
        ids = sorted(self._vehicles)
        vehicles = [self._vehicles[i] for i in ids]
        walker_ids = sorted(self._walkers)
        walkers = [self._walkers[i] for i in walker_ids]
        if self._ego_pose is not None:
            x, y, yaw = self._ego_pose
            ego_xy = np.array([x, y])
        else:
            ego_xy, yaw = np.zeros(2), 0.0
        return WorldSnapshot(
            time_s=self.time_s,
            frame=self.frame,
            ego_xy=ego_xy,
            ego_yaw_rad=yaw,
            ego_speed_ms=self._ego_speed,
            ego_velocity=self._ego_velocity.copy(),
            ego_control=VehicleControl(self.applied.steer, self.applied.throttle, self.applied.brake),
            ego_extent=self._ego_extent.copy(),
            actor_ids=np.array(ids, dtype=np.int64),
            actor_xy=np.array([v.xy for v in vehicles], dtype=np.float64).reshape(-1, 2),
            actor_yaw_rad=np.array([v.yaw_rad for v in vehicles], dtype=np.float64),
            actor_speed_ms=np.array([v.speed_ms for v in vehicles], dtype=np.float64),
            actor_extent=np.array([v.extent for v in vehicles], dtype=np.float64).reshape(-1, 2),
            collisions=collisions,
            off_road=off_road,
            signals=self._signals(),
            walker_ids=np.array(walker_ids, dtype=np.int64),
            walker_xy=np.array([w.xy for w in walkers], dtype=np.float64).reshape(-1, 2),
            walker_yaw_rad=np.array([w.yaw_rad for w in walkers], dtype=np.float64),
            walker_speed_ms=np.array([w.speed_ms for w in walkers], dtype=np.float64),
            walker_extent=np.array([w.extent for w in walkers], dtype=np.float64).reshape(-1, 2),
            has_ego=self._ego_pose is not None,
        )
