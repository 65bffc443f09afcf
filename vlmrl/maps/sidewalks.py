"""Walkways for pedestrians: sidewalk centre lines and road crossings, compiled into a graph of polylines.

Sidewalks are the map's OpenDRIVE `sidewalk` lanes (CARLA's Town01/Town02 have them, junction corners
included); a map without any (the generated grid towns) gets walkways along the edges of its drivable
area, WALKWAY_OFFSET_M outside it. Crossings are the map's OpenDRIVE crosswalk objects where it has any
(CARLA's larger towns), else one across every junction arm, CROSSING_INSET_M inside the junction from
the road's end (past the stop line, where CARLA's crosswalks are); each runs from the walkway on one
side to the walkway on the other. Walkways are cut where a crossing meets them; their ends meet at
nodes, so walkers go from walkway to walkway through the nodes.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

SIDEWALK_SAMPLE_M = 1.0  # OpenDRIVE s step at which CARLA is asked for sidewalk centre points
SECTION_END_EPS_M = 1e-3  # stay this far inside a lane section (CARLA has no waypoint at its very end)
WALKWAY_OFFSET_M = 1.5  # generated walkways: this far outside the edge of the drivable area
CONTOUR_CELL_M = 0.5  # grid step of the drivable-edge field the generated walkways are traced on
MIN_WALKWAY_M = 4.0  # traced walkway pieces shorter than this (specks between lanes) are dropped
CROSSING_INSET_M = 1.5  # a crossing lies this far into the junction from the end of its arm's road
CROSSING_REACH_M = 12.0  # a crossing's ends are looked for at most this far from the road's middle
SNAP_END_M = 0.75  # a crossing meeting a walkway this close to the walkway's end uses that end
NODE_MERGE_M = 0.5  # walkway ends this close together are one node
MAX_POINT_SPACING_M = 1.0  # stored polylines are resampled to at most this spacing


def walkway_arrays(
    cmap, root: ET.Element, sections: dict[tuple[int, int], tuple[float, float]], lanes: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """The walkway arrays of a LaneGraph (walk_start, walk_points, walk_crossing, walk_nodes) from the
    parsed map `cmap`, its XML `root`, its lane sections' s ranges and the compiled lane arrays."""
    lines = _sidewalk_lines(cmap, root, sections) or _edge_lines(lanes)
    spans = _crosswalk_spans(cmap, root) or [
        (middle + CROSSING_INSET_M * into, np.array([-into[1], into[0]]))
        for middle, into in _junction_arms(root, lanes)
    ]
    crossings = [c for origin, across in spans if (c := _crossing(origin, across, lines)) is not None]
    pieces, crossing_lines = _cut(lines, crossings)
    edges = [_resample(p) for p in pieces] + [_resample(c) for c in crossing_lines]
    is_crossing = np.array([False] * len(pieces) + [True] * len(crossing_lines), dtype=bool)
    counts = [len(e) for e in edges]
    ends = np.array([[e[0], e[-1]] for e in edges], dtype=np.float64).reshape(-1, 2, 2)
    return {
        "walk_start": np.cumsum([0, *counts], dtype=np.int64),
        "walk_points": np.concatenate(edges) if edges else np.zeros((0, 2)),
        "walk_crossing": is_crossing,
        "walk_nodes": _nodes(ends.reshape(-1, 2)).reshape(-1, 2),
    }


def _sidewalk_lines(cmap, root: ET.Element, sections) -> list[np.ndarray]:
    """Centre lines (K,2) of every OpenDRIVE sidewalk lane, one per lane section, ordered along s."""
    lines = []
    for road in root.iter("road"):
        for k, section in enumerate(road.iterfind("lanes/laneSection")):
            for lane in section.iter("lane"):
                if lane.get("type") != "sidewalk":
                    continue
                try:
                    road_id, lane_id = int(road.get("id", "")), int(lane.get("id", ""))
                except ValueError:
                    continue
                if (road_id, k) not in sections:
                    continue
                s0, s1 = sections[(road_id, k)]
                eps = min(SECTION_END_EPS_M, (s1 - s0) / 4)
                n = max(2, math.ceil((s1 - s0) / SIDEWALK_SAMPLE_M) + 1)
                points = []
                for s in np.linspace(s0 + eps, s1 - eps, n):
                    wp = cmap.get_waypoint_xodr(road_id, lane_id, float(s))
                    if wp is not None and wp.section_id == k:
                        points.append((wp.transform.location.x, wp.transform.location.y))
                if len(points) >= 2:
                    lines.append(np.array(points, dtype=np.float64))
    return lines


def _edge_lines(lanes: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Walkways WALKWAY_OFFSET_M outside the drivable area (lane centres +- half their width), traced as
    the level line of the distance to it on a CONTOUR_CELL_M grid."""
    import contourpy
    from scipy.spatial import cKDTree

    points, half_width = lanes["points"], 0.5 * lanes["point_width"]
    reach = float(half_width.max()) + WALKWAY_OFFSET_M + 4 * CONTOUR_CELL_M
    lo, hi = points.min(axis=0) - reach, points.max(axis=0) + reach
    xs = np.arange(lo[0], hi[0] + CONTOUR_CELL_M, CONTOUR_CELL_M)
    ys = np.arange(lo[1], hi[1] + CONTOUR_CELL_M, CONTOUR_CELL_M)
    gx, gy = np.meshgrid(xs, ys)
    dist, idx = cKDTree(points).query(np.stack([gx.ravel(), gy.ravel()], axis=1), distance_upper_bound=reach)
    found = np.isfinite(dist)
    beyond = np.full(dist.shape, reach)
    beyond[found] = dist[found] - half_width[idx[found]]
    field = beyond.reshape(gx.shape)
    traced = contourpy.contour_generator(xs, ys, field).lines(WALKWAY_OFFSET_M)
    return [np.asarray(line, dtype=np.float64) for line in traced if _length(line) >= MIN_WALKWAY_M]


def _junction_arms(root: ET.Element, lanes: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(middle (2,), direction into the junction (2,)) of each end of a road outside junctions that meets a
    junction, from the ends of the road's lanes there."""
    arms = []
    start, points, yaw = lanes["lane_start"], lanes["points"], lanes["point_yaw"]
    for road in root.iter("road"):
        link = road.find("link")
        if road.get("junction", "-1") != "-1" or link is None:
            continue
        try:
            road_id = int(road.get("id", ""))
        except ValueError:
            continue
        mine = np.flatnonzero((lanes["lane_road_id"] == road_id) & (lanes["lane_junction"] < 0))
        if mine.size == 0:
            continue
        for tag, at_end in (("predecessor", False), ("successor", True)):
            element = link.find(tag)
            if element is None or element.get("elementType") != "junction":
                continue
            sections = lanes["lane_section_id"][mine]
            ends, directions = [], []
            for lane in mine[sections == (sections.max() if at_end else sections.min())]:
                # Lanes with id < 0 drive along s: their last point is at the road's end, heading out of it.
                along = lanes["lane_lane_id"][lane] < 0
                point = start[lane + 1] - 1 if along == at_end else start[lane]
                heading = yaw[point] if along == at_end else yaw[point] + math.pi
                ends.append(points[point])
                directions.append((math.cos(heading), math.sin(heading)))
            direction = np.mean(directions, axis=0)
            norm = float(np.hypot(*direction))
            if norm > 1e-6:
                arms.append((np.mean(ends, axis=0), direction / norm))
    return arms


def _crosswalk_spans(cmap, root: ET.Element) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (2,), unit direction across the road (2,)) of each OpenDRIVE crosswalk object: its outline
    as CARLA places it in the world (carla.Map.get_crosswalks, one point per outline corner in the file's
    order), across along the outline's long axis. None found when the outlines and the file disagree."""
    counts = [
        len(item.findall("outline/cornerLocal"))
        for road in root.iter("road")
        for item in road.iterfind("objects/object")
        if item.get("type") == "crosswalk"
    ]
    points = np.array([(p.x, p.y) for p in cmap.get_crosswalks()], dtype=np.float64).reshape(-1, 2)
    if not counts or min(counts) < 3 or sum(counts) != len(points):
        return []
    spans = []
    for outline in np.split(points, np.cumsum(counts)[:-1]):
        corners = np.unique(outline, axis=0)
        centre = corners.mean(axis=0)
        axis = np.linalg.svd(corners - centre)[2][0]  # the direction of the outline's largest extent
        spans.append((centre, axis))
    return spans


def _crossing(origin: np.ndarray, across: np.ndarray, lines: list[np.ndarray]) -> tuple | None:
    """The crossing through `origin`: ((line, arc m), (line, arc m)) where rays from it along +-across
    (unit) first meet a walkway on either side, or None without both."""
    hits = [_first_hit(origin, side * across, lines) for side in (-1.0, 1.0)]
    if hits[0] is None or hits[1] is None:
        return None
    return hits[0], hits[1]


def _first_hit(origin: np.ndarray, ray: np.ndarray, lines: list[np.ndarray]) -> tuple[int, float] | None:
    """(line index, arc position m) of the nearest crossing of the ray (unit) with a walkway within
    CROSSING_REACH_M, or None."""
    best: tuple[float, int, float] | None = None
    for index, line in enumerate(lines):
        a, b = line[:-1], line[1:]
        seg = b - a
        rel = a - origin
        denom = ray[0] * seg[:, 1] - ray[1] * seg[:, 0]
        ok = np.abs(denom) > 1e-9
        safe = np.where(ok, denom, 1.0)
        t = (rel[:, 0] * seg[:, 1] - rel[:, 1] * seg[:, 0]) / safe  # along the ray
        u = (rel[:, 0] * ray[1] - rel[:, 1] * ray[0]) / safe  # along the segment
        hit = ok & (t > 0.0) & (t <= CROSSING_REACH_M) & (u >= 0.0) & (u <= 1.0)
        if not hit.any():
            continue
        k = int(np.flatnonzero(hit)[np.argmin(t[hit])])
        if best is None or t[k] < best[0]:
            arc = _arcs(line)
            best = (float(t[k]), index, float(arc[k] + u[k] * (arc[k + 1] - arc[k])))
    return None if best is None else (best[1], best[2])


def _cut(lines: list[np.ndarray], crossings: list[tuple]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Walkways cut where crossings meet them, and each crossing as a polyline between its cut points."""
    cuts: dict[int, list[float]] = {}
    for ends in crossings:
        for line, arc in ends:
            cuts.setdefault(line, []).append(arc)
    snapped: dict[tuple[int, float], float] = {}
    pieces = []
    for index, line in enumerate(lines):
        arc = _arcs(line)
        at = [0.0]
        for position in sorted(cuts.get(index, [])):
            if position < SNAP_END_M:
                chosen = 0.0
            elif position > arc[-1] - SNAP_END_M:
                chosen = float(arc[-1])
            elif position - at[-1] < SNAP_END_M:
                chosen = at[-1]
            else:
                chosen = position
                at.append(position)
            snapped[(index, position)] = chosen
        at.append(float(arc[-1]))
        for a0, a1 in zip(at[:-1], at[1:], strict=True):
            pieces.append(_between(line, arc, a0, a1))
    crossing_lines = []
    for ends in crossings:
        (la, aa), (lb, ab) = ends
        crossing_lines.append(
            np.stack([_at(lines[la], snapped[(la, aa)]), _at(lines[lb], snapped[(lb, ab)])])
        )
    return pieces, crossing_lines


def _nodes(ends: np.ndarray) -> np.ndarray:
    """Node number (K,) of each walkway end (K,2): ends within NODE_MERGE_M of each other (transitively)
    share one, numbered in order of first appearance."""
    from scipy.spatial import cKDTree

    parent = list(range(len(ends)))

    def root_of(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in sorted(cKDTree(ends).query_pairs(NODE_MERGE_M)) if len(ends) else ():
        parent[root_of(j)] = root_of(i)
    roots = [root_of(i) for i in range(len(ends))]
    number: dict[int, int] = {}
    return np.array([number.setdefault(r, len(number)) for r in roots], dtype=np.int64)


def _arcs(line: np.ndarray) -> np.ndarray:
    """Arc length (K,) m at each point of a polyline."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


def _length(line) -> float:
    return float(_arcs(np.asarray(line, dtype=np.float64))[-1]) if len(line) > 1 else 0.0


def _at(line: np.ndarray, position: float) -> np.ndarray:
    """The point (2,) at an arc position along a polyline."""
    arc = _arcs(line)
    return np.array([np.interp(position, arc, line[:, 0]), np.interp(position, arc, line[:, 1])])


def _between(line: np.ndarray, arc: np.ndarray, a0: float, a1: float) -> np.ndarray:
    """The stretch of a polyline between two arc positions, ends interpolated."""
    inside = line[(arc > a0) & (arc < a1)]
    return np.concatenate([_at(line, a0)[None], inside, _at(line, a1)[None]])


def _resample(line: np.ndarray) -> np.ndarray:
    """The polyline resampled evenly at <= MAX_POINT_SPACING_M (at least its two ends)."""
    arc = _arcs(line)
    n = max(1, math.ceil(arc[-1] / MAX_POINT_SPACING_M))
    along = np.linspace(0.0, arc[-1], n + 1)
    return np.stack([np.interp(along, arc, line[:, 0]), np.interp(along, arc, line[:, 1])], axis=1)
