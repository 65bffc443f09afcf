"""`load_map`: resolve a map name or path, then read its compiled lane graph from cache or compile it."""

from __future__ import annotations

import warnings
from pathlib import Path

from vlmrl.core.graph import LaneGraph
from vlmrl.maps.cache import cache_path, read_cached, write_cached
from vlmrl.maps.source import MapSource, resolve_map


def load_map(name_or_path: str | Path, *, use_cache: bool = True, cache_dir: Path | None = None) -> LaneGraph:
    """A shipped town name or any .xodr path -> its LaneGraph (compiled once, then cached on disk).

    `cache_dir` defaults to $VLMRL_CACHE_DIR or ~/.cache/vlmrl/maps; `use_cache=False` always compiles."""
    return graph_from_source(resolve_map(name_or_path), use_cache=use_cache, cache_dir=cache_dir)


def graph_from_source(
    source: MapSource, *, use_cache: bool = True, cache_dir: Path | None = None
) -> LaneGraph:
    """An OpenDRIVE source's LaneGraph, read from the disk cache (keyed by the file's bytes) or compiled
    and cached."""
    path = cache_path(source.data, cache_dir)
    if use_cache:
        arrays = read_cached(path)
        if arrays is not None:
            try:
                return LaneGraph.from_arrays(source.name, arrays)
            except KeyError:
                pass
    from vlmrl.maps.compile import compile_lane_graph

    graph = compile_lane_graph(source)
    if use_cache:
        try:
            write_cached(path, graph.arrays())
        except OSError as exc:
            warnings.warn(f"could not cache the compiled map in {path.parent}: {exc}", stacklevel=2)
    return graph
