"""Road networks: OpenDRIVE -> compiled LaneGraph (numpy), spawn points and A* routing."""

from vlmrl.core.graph import LaneGraph, Nearest
from vlmrl.maps.codes import MarkingType, RoadOption
from vlmrl.maps.load import load_map
from vlmrl.maps.routing import RoutePlan, plan_route
from vlmrl.maps.source import shipped_towns

__all__ = [
    "LaneGraph",
    "MarkingType",
    "Nearest",
    "RoadOption",
    "RoutePlan",
    "load_map",
    "plan_route",
    "shipped_towns",
]
