"""Bookkeeping of every actor a CarlaWorld spawned, so that reset and close destroy exactly those.

Ids stay registered until the server confirms their destruction (or says they are gone), so a destroy
that fails because the connection dropped is retried after a reconnect instead of leaking actors.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

from vlmrl.carla.client import carla_module

# Destruction order: sensors and walker controllers before what they are attached to or steer.
ROLES = ("sensor", "controller", "ego", "background", "walker")


@dataclass
class Spawned:
    """One actor we spawned: its id, role, and the carla.Actor handle when we hold one."""

    actor_id: int
    role: str
    actor: Any = None


class SpawnedActors:
    """The actors of one world by id, with their roles (sensor, controller, ego, background, walker)."""

    def __init__(self) -> None:
        self._by_id: dict[int, Spawned] = {}

    def add(self, actor_id: int, role: str, actor: Any = None) -> None:
        """Register a freshly spawned actor."""
        if role not in ROLES:
            raise ValueError(f"unknown actor role {role!r}: use one of {', '.join(ROLES)}")
        self._by_id[int(actor_id)] = Spawned(int(actor_id), role, actor)

    def discard(self, actor_id: int) -> None:
        """Forget an actor (destroyed, or found gone)."""
        self._by_id.pop(int(actor_id), None)

    def ids(self, role: str | None = None) -> list[int]:
        """Registered ids (of one role), in spawn order."""
        return [s.actor_id for s in self._by_id.values() if role is None or s.role == role]

    def get(self, actor_id: int) -> Spawned | None:
        """The record of one id, None when it is not ours."""
        return self._by_id.get(int(actor_id))

    def __contains__(self, actor_id: object) -> bool:
        return isinstance(actor_id, int) and actor_id in self._by_id

    def __len__(self) -> int:
        return len(self._by_id)

    def destroy_order(self, role: str | None = None) -> list[int]:
        """Ids to destroy (of one role, or all) in ROLES order: sensors and walker controllers first."""
        roles = ROLES if role is None else (role,)
        return [s.actor_id for r in roles for s in self._by_id.values() if s.role == r]

    def destroy_commands(self, role: str | None = None) -> list[Any]:
        """carla.command.DestroyActor for each id in destroy_order."""
        command = carla_module().command
        return [command.DestroyActor(actor_id) for actor_id in self.destroy_order(role)]

    def destroy(self, client: Any, role: str | None = None) -> None:
        """Stop our sensors and walker controllers, destroy the actors (of one role) in one batch and forget
        those the server destroyed or no longer has; RuntimeError (a lost server) leaves every id registered
        for a retry."""
        for actor_id in self.destroy_order(role):
            spawned = self._by_id[actor_id]
            if spawned.role in ("sensor", "controller") and spawned.actor is not None:
                with contextlib.suppress(RuntimeError):
                    spawned.actor.stop()
        ids = self.destroy_order(role)
        if not ids:
            return
        # A response's error means the actor is already gone (destroyed by the server): forgotten as well.
        client.apply_batch_sync(self.destroy_commands(role), False)
        for actor_id in ids:
            self.discard(actor_id)

    def forget(self, role: str | None = None) -> None:
        """Drop the records (of one role) without asking the server: after a server restart they are gone."""
        for actor_id in self.destroy_order(role):
            self.discard(actor_id)
