"""The server's map as our LaneGraph (the same compiler and disk cache as any .xodr), spawn heights, off-road.

`world.get_map()` is a carla.Map whose `to_opendrive()` is the level's OpenDRIVE; compiling that text
with `vlmrl.maps` gives the same LaneGraph the simulator builds from the same file, so routes,
evaluation routes, BEV and waypoints are the same code on both worlds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.carla.client import carla_module
from vlmrl.core.graph import LaneGraph
from vlmrl.maps.load import graph_from_source
from vlmrl.maps.source import MapSource

SPAWN_LIFT_M = 0.5  # vehicles are spawned this far above the road surface (as CARLA's own spawn points)


def level_name(map_name: str) -> str:
    """'Carla/Maps/Town02' -> 'Town02' (carla.Map.name and get_available_maps() give paths)."""
    return map_name.rstrip("/").rsplit("/", 1)[-1]


def graph_of(
    cmap: Any, name: str | None = None, *, use_cache: bool = True, cache_dir: Path | None = None
) -> LaneGraph:
    """A carla.Map (from a server or built offline) compiled into our LaneGraph, cached by its OpenDRIVE's hash."""
    text = cmap.to_opendrive()
    shown = name or level_name(cmap.name)
    source = MapSource(name=shown, path=Path(f"<CARLA map {cmap.name}>"), data=text.encode("utf-8"))
    return graph_from_source(source, use_cache=use_cache, cache_dir=cache_dir)


def spawn_heights(cmap: Any, graph: LaneGraph) -> np.ndarray:
    """float64 (M,) m: the road height under each spawn point plus SPAWN_LIFT_M (0 lift where no lane is found)."""
    carla = carla_module()
    heights = np.zeros(len(graph.spawn_points))
    for i, (x, y, _) in enumerate(graph.spawn_points):
        wp = cmap.get_waypoint(
            carla.Location(x=float(x), y=float(y), z=0.0), lane_type=carla.LaneType.Driving
        )
        heights[i] = (wp.transform.location.z if wp is not None else 0.0) + SPAWN_LIFT_M
    return heights


def on_road(graph: LaneGraph, xy: np.ndarray, margin_m: float) -> np.ndarray:
    """bool (N,): each position (N,2) m within half a lane width + margin_m of its nearest lane centre,
    the simulator's drivable-area rule evaluated exactly instead of on its 0.5 m raster."""
    nearest = graph.nearest(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    return nearest.distance_m <= 0.5 * graph.point_width[nearest.point] + margin_m
