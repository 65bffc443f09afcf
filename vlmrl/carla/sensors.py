"""Sensor callbacks turned into what a step needs: collision events, lane crossings, camera frames.

CARLA calls these from its own threads; each keeps what arrived under a lock and the world takes it after
a tick. The camera is the one sensor that delivers every frame: waiting for it has a timeout that raises
SensorTimeout (the reference's busy loops spun forever when a frame was dropped).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlmrl.carla.errors import SensorTimeout
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import EGO_ID, CollisionEvent

IGNORED_COLLISION_TYPES = ("static.road",)  # the wheels' contact with the road surface (e.g. after a spawn)
SETTLE_FRAMES = (
    8  # after a spawn 0.5 m above the road, static contacts this many frames (0.53 s) are the drop
)


@dataclass(frozen=True)
class Contact:
    """One collision sensor event: server frame, the other actor's id and type, impulse norm (N s)."""

    frame: int
    other_id: int
    other_type: str
    impulse: float


def collision_kind(other_type: str) -> CollisionKind:
    """VEHICLE for vehicles, NONE for the road surface (not a collision), STATIC for anything else
    (kerbs, poles, buildings, walkers), as the reference counted every contact but the road's."""
    if other_type in IGNORED_COLLISION_TYPES:
        return CollisionKind.NONE
    if other_type.startswith("vehicle."):
        return CollisionKind.VEHICLE
    return CollisionKind.STATIC


def collision_events(
    contacts: list[Contact], speed_kmh: float, settled_after_frame: int
) -> list[CollisionEvent]:
    """One CollisionEvent per partner (vehicles by id, everything static as -1) from a tick's contacts:
    the road surface never counts, other static contacts only after `settled_after_frame` (a spawned car
    drops onto generated road meshes whose type CARLA may not name `static.road`); vehicles always count."""
    events: dict[int, CollisionEvent] = {}
    for contact in contacts:
        kind = collision_kind(contact.other_type)
        if kind == CollisionKind.NONE or (
            kind == CollisionKind.STATIC and contact.frame <= settled_after_frame
        ):
            continue
        other = contact.other_id if kind == CollisionKind.VEHICLE else -1
        events.setdefault(other, CollisionEvent(EGO_ID, other, int(kind), speed_kmh))
    return list(events.values())


class ContactLog:
    """Contacts (or lane crossings) as the sensor thread reports them, taken by frame after each tick."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[int, Any]] = []

    def record(self, frame: int, item: Any) -> None:
        """Called from the sensor thread."""
        with self._lock:
            self._items.append((int(frame), item))

    def take(self, up_to_frame: int) -> list[Any]:
        """Everything reported for frames <= up_to_frame, in arrival order; later ones stay."""
        with self._lock:
            taken = [item for frame, item in self._items if frame <= up_to_frame]
            self._items = [(frame, item) for frame, item in self._items if frame > up_to_frame]
        return taken

    def clear(self) -> None:
        """Drop everything (a new ego, a reconnect)."""
        with self._lock:
            self._items.clear()


def on_collision(log: ContactLog):
    """A carla collision-sensor callback recording Contacts into log."""

    def callback(event: Any) -> None:
        impulse = event.normal_impulse
        norm = float(np.sqrt(impulse.x**2 + impulse.y**2 + impulse.z**2))
        log.record(
            event.frame, Contact(event.frame, int(event.other_actor.id), str(event.other_actor.type_id), norm)
        )

    return callback


def on_lane_invasion(log: ContactLog):
    """A carla lane-invasion callback recording the names of the crossed markings' types."""

    def callback(event: Any) -> None:
        log.record(event.frame, tuple(str(marking.type) for marking in event.crossed_lane_markings))

    return callback


class FrameSlot:
    """The latest camera frame, (H, W, 3) uint8 RGB, and its server frame number; waited on with a timeout."""

    def __init__(self, name: str = "camera") -> None:
        self.name = name
        self._ready = threading.Condition()
        self._frame = -1
        self._image: np.ndarray | None = None

    def put(self, frame: int, image: np.ndarray) -> None:
        """Called from the sensor thread with a finished RGB array."""
        with self._ready:
            if frame >= self._frame:
                self._frame, self._image = int(frame), image
            self._ready.notify_all()

    def wait(self, frame: int, timeout_s: float) -> np.ndarray:
        """The image of server frame `frame` (or a later one); SensorTimeout after timeout_s without it."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._frame >= frame, timeout=timeout_s):
                raise SensorTimeout(
                    f"the {self.name} sensor delivered no image for frame {frame} within {timeout_s:g} s "
                    f"(last: {self._frame if self._frame >= 0 else 'none'}): the CARLA server stalled or dropped "
                    "frames; training checkpoints and exits, restart the server and resume (or raise "
                    "carla.sensor_timeout_s)"
                )
            assert self._image is not None
            return self._image

    def clear(self) -> None:
        """Forget the last image (a new camera)."""
        with self._ready:
            self._frame, self._image = -1, None


def on_image(slot: FrameSlot):
    """A carla camera callback: BGRA raw data -> RGB (H, W, 3) uint8 into the slot."""

    def callback(image: Any) -> None:
        bgra = np.frombuffer(image.raw_data, dtype=np.uint8).reshape(image.height, image.width, 4)
        slot.put(image.frame, np.ascontiguousarray(bgra[:, :, 2::-1]))

    return callback
