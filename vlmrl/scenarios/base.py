"""What a scenario preset is: a spot finder on a lane graph and a script that runs during the episode.

A preset (like a CARLA ScenarioRunner scenario) names the map it is shipped for, the background traffic
it runs in (none by default, as ScenarioRunner's own scenarios) and what the world must simulate. Its
spots are found from the graph alone, in a fixed order, so the same map and seed give the same episode.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

from vlmrl.core.errors import UserError
from vlmrl.core.graph import LaneGraph


@dataclass(frozen=True)
class Spot:
    """Where one episode of a scenario happens: the ego's route and the scripted actor's lanes."""

    start: int  # the ego's start spawn index
    goal: int  # its goal spawn index
    event_m: float  # m along the ego's route to the point where the actor meets its path
    actor_lanes: tuple[int, ...]  # the scripted actor's lane route (each a successor of the last)
    actor_s: float  # m along actor_lanes[0] where the actor is placed
    route_length_m: float  # length of the ego's route
    detail: tuple[int, ...] = ()  # preset-specific indices (a junction's lanes, a light), for its script


class Script(Protocol):
    """The running part of one episode: called after every env step, it releases and steers the
    scripted actors and watches for the scenario's event."""

    def update(self, env: Any) -> None:
        """React to the step just taken (env is the ScenarioEnv; its world is a SimWorld)."""

    def outcome(self) -> dict[str, Any]:
        """JSON-ready account: whether the actor was released and the event happened, and its numbers."""


class Scenario(ABC):
    """A preset: subclasses set the class attributes and implement find_spots and start."""

    name: ClassVar[str]
    summary: ClassVar[str]  # one line for --help and errors
    default_map: ClassVar[str]  # a shipped town it is placed on when no map is given
    traffic: ClassVar[str] = "empty"  # background density unless the user asks for another
    traffic_lights: ClassVar[str] = "off"  # env.traffic_lights it runs with (not off: the lights cycle)
    pedestrians: ClassVar[int] = 0  # env.pedestrians likewise
    scripted_walkers: ClassVar[bool] = False  # its script puts walkers of its own (WALKER_SCENARIOS)

    def __init__(self) -> None:
        self._spots: dict[int, tuple[LaneGraph, list[Spot]]] = {}

    @abstractmethod
    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """Every place on the graph the scenario fits, in a fixed order."""

    @abstractmethod
    def start(self, env: Any, spot: Spot) -> Script:
        """The script of an episode at `spot`, called once the env has reset (ego spawned)."""

    def spots(self, graph: LaneGraph) -> list[Spot]:
        """find_spots, computed once per graph; UserError when the map cannot host the scenario."""
        cached = self._spots.get(id(graph))
        if cached is None or cached[0] is not graph:
            found = self.find_spots(graph)
            if not found:
                raise UserError(
                    f"map {graph.name!r} cannot host scenario {self.name!r} ({self.summary}): "
                    f"use a map that has one, e.g. {self.default_map}"
                )
            cached = self._spots[id(graph)] = (graph, found)
        return cached[1]
