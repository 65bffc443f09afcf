"""Integer codes stored in the lane graph: lane-marking types and road options (CARLA's own values)."""

from __future__ import annotations

from enum import IntEnum


class MarkingType(IntEnum):
    """Lane-marking type, with the integer values of `carla.LaneMarkingType`."""

    Other = 0
    Broken = 1
    Solid = 2
    SolidSolid = 3
    SolidBroken = 4
    BrokenSolid = 5
    BrokenBroken = 6
    BottsDots = 7
    Grass = 8
    Curb = 9
    NONE = 10


class RoadOption(IntEnum):
    """What the driver does at a route waypoint, with the values of CARLA agents' `RoadOption`."""

    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6
