"""Compile an OpenDRIVE file into a LaneGraph, using the CARLA client's own parser (no server needed)."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.core.geometry import wrap_angle
from vlmrl.core.graph import LaneGraph
from vlmrl.maps.codes import MarkingType, RoadOption
from vlmrl.maps.conflicts import junction_conflicts
from vlmrl.maps.sidewalks import walkway_arrays
from vlmrl.maps.source import MapSource
from vlmrl.maps.spawn import derive_spawn_points

SAMPLE_STEP_M = 0.5  # OpenDRIVE s step at which CARLA is asked for lane centre points
LANE_SCAN_STEP_M = 5.0  # step of the waypoint scan that finds every driving lane
MAX_POINT_SPACING_M = 1.0  # the stored polylines are resampled to at most this spacing
SECTION_END_EPS_M = 1e-3  # CARLA returns no waypoint exactly at a section's end, so stay this far inside
TURN_THRESHOLD_DEG = 35.0  # heading change through a connector above which it is a LEFT/RIGHT turn
TRAFFIC_LIGHT_TYPE = "1000001"
SIGNAL_REACH_M = 15.0  # a light on an approach lane governs its connectors only this close to the lane's end

LaneKey = tuple[int, int, int]  # (road id, section index, lane id)


def compile_lane_graph(source: MapSource) -> LaneGraph:
    """Parse `source` with carla.Map and turn its driving lanes into flat arrays."""
    import carla

    root = source.opendrive_root()
    sections = _section_bounds(root)
    try:
        cmap = carla.Map(source.name, source.text())
        topology = cmap.get_topology()
        # The topology misses dead-end lanes CARLA cannot place an end waypoint on; the waypoint scan finds them.
        scanned = cmap.generate_waypoints(LANE_SCAN_STEP_M)
    except RuntimeError as exc:
        raise UserError(f"{source.path} is not valid OpenDRIVE: CARLA's parser says {exc!s}") from None
    candidates = {_key(w) for w in scanned} | {_key(a) for a, _ in topology}
    sampled = {
        key: lane for key in sorted(candidates) if (lane := _sample_lane(cmap, key, sections)) is not None
    }
    if not sampled:
        raise UserError(f"map {source.path} has no driving lanes: give an OpenDRIVE file with driving lanes")
    keys = list(sampled)
    index = {key: i for i, key in enumerate(keys)}
    successors: list[list[int]] = [[] for _ in keys]
    for entry, exit_ in topology:
        a, b = index.get(_key(entry)), index.get(_key(exit_))
        if a is not None and b is not None and a != b and b not in successors[a]:
            successors[a].append(b)
    arrays = _lane_arrays(keys, sampled)
    arrays.update(_neighbor_arrays(keys, sampled, index))
    arrays["successor_start"] = np.cumsum([0] + [len(s) for s in successors], dtype=np.int64)
    arrays["successor_index"] = np.array([j for s in successors for j in s], dtype=np.int64)
    arrays.update(_signal_arrays(cmap, root, keys, sections, arrays["lane_junction"], successors))
    arrays["conflicts"] = junction_conflicts(
        arrays["lane_start"], arrays["points"], arrays["lane_junction"], successors
    )
    arrays.update(
        derive_spawn_points(
            arrays["lane_start"], arrays["points"], arrays["point_yaw"], arrays["point_s"],
            arrays["lane_length_m"], arrays["lane_junction"], successors,
        )
    )  # fmt: skip
    arrays.update(walkway_arrays(cmap, root, sections, arrays))
    return LaneGraph.from_arrays(source.name, arrays)


def _key(waypoint) -> LaneKey:
    return (int(waypoint.road_id), int(waypoint.section_id), int(waypoint.lane_id))


def _section_bounds(root: ET.Element) -> dict[tuple[int, int], tuple[float, float]]:
    """(road id, section index) -> (s_start, s_end) from the XML; carla's API does not expose them."""
    bounds = {}
    for road in root.iter("road"):
        try:
            road_id, length = int(road.get("id", "")), float(road.get("length", ""))
        except ValueError:
            continue
        starts = [float(section.get("s", "0")) for section in road.iterfind("lanes/laneSection")]
        for i, s0 in enumerate(starts):
            bounds[(road_id, i)] = (s0, starts[i + 1] if i + 1 < len(starts) else length)
    return bounds


def _lane_s_range(key: LaneKey, sections) -> tuple[float, float] | None:
    """OpenDRIVE s at the lane's start and end, in its driving direction (lanes with id > 0 run toward s=0)."""
    bounds = sections.get(key[:2])
    if bounds is None:
        return None
    s0, s1 = bounds
    eps = min(SECTION_END_EPS_M, (s1 - s0) / 4)
    s0, s1 = s0 + eps, s1 - eps
    return (s0, s1) if key[2] < 0 else (s1, s0)


def _sample_lane(cmap, key: LaneKey, sections) -> dict | None:
    """Lane centre x, y, yaw, width sampled every SAMPLE_STEP_M of s, resampled to <= 1 m arc spacing,
    plus the waypoint at the lane's middle (for markings, junction and lane-change facts)."""
    s_range = _lane_s_range(key, sections)
    if s_range is None:
        return None
    n_samples = max(2, math.ceil(abs(s_range[1] - s_range[0]) / SAMPLE_STEP_M) + 1)
    rows = []
    for s in np.linspace(s_range[0], s_range[1], n_samples):
        wp = cmap.get_waypoint_xodr(key[0], key[2], float(s))
        if wp is not None and wp.section_id == key[1]:
            loc, yaw_deg = wp.transform.location, wp.transform.rotation.yaw
            rows.append((loc.x, loc.y, math.radians(yaw_deg), wp.lane_width))
    mid = cmap.get_waypoint_xodr(key[0], key[2], float(sum(s_range) / 2))
    if len(rows) < 2 or mid is None:
        return None
    raw = np.array(rows)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(raw[:, :2], axis=0), axis=1))])
    if arc[-1] <= 0.0:
        return None
    n_segments = max(1, math.ceil(arc[-1] / MAX_POINT_SPACING_M))
    along = np.linspace(0.0, arc[-1], n_segments + 1)
    points = np.stack([np.interp(along, arc, raw[:, 0]), np.interp(along, arc, raw[:, 1])], axis=1)
    yaw = np.interp(along, arc, np.unwrap(raw[:, 2]))
    return {
        "points": points,
        "yaw": wrap_angle(yaw),
        "turn_deg": math.degrees(yaw[-1] - yaw[0]),
        # s measures the stored polyline itself, so lane lengths equal what a route along it covers.
        "s": np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]),
        "width": np.interp(along, arc, raw[:, 3]),
        "mid": mid,
    }


def _lane_arrays(keys: list[LaneKey], sampled: dict) -> dict[str, np.ndarray]:
    lanes = [sampled[key] for key in keys]
    counts = np.array([len(lane["s"]) for lane in lanes])
    junction, left, right, option = [], [], [], []
    for lane in lanes:
        mid = lane["mid"]
        junction.append(mid.junction_id if mid.is_junction else -1)
        left.append(_marking(mid.left_lane_marking))
        right.append(_marking(mid.right_lane_marking))
        option.append(_connector_option(lane["turn_deg"]) if mid.is_junction else RoadOption.LANEFOLLOW)
    return {
        "lane_start": np.cumsum(np.concatenate([[0], counts]), dtype=np.int64),
        "points": np.concatenate([lane["points"] for lane in lanes]),
        "point_yaw": np.concatenate([lane["yaw"] for lane in lanes]),
        "point_s": np.concatenate([lane["s"] for lane in lanes]),
        "point_width": np.concatenate([lane["width"] for lane in lanes]),
        "point_lane": np.repeat(np.arange(len(keys), dtype=np.int64), counts),
        "lane_length_m": np.array([lane["s"][-1] for lane in lanes]),
        "lane_junction": np.array(junction, dtype=np.int64),
        "lane_left_marking": np.array(left, dtype=np.int8),
        "lane_right_marking": np.array(right, dtype=np.int8),
        "lane_road_id": np.array([k[0] for k in keys], dtype=np.int64),
        "lane_section_id": np.array([k[1] for k in keys], dtype=np.int64),
        "lane_lane_id": np.array([k[2] for k in keys], dtype=np.int64),
        "lane_option": np.array(option, dtype=np.int8),
    }


def _marking(marking) -> MarkingType:
    """CARLA gives no marking object where the file defines no road mark."""
    return MarkingType.NONE if marking is None else MarkingType[marking.type.name]


def _connector_option(turn_deg: float) -> RoadOption:
    """Heading change through a junction connector -> LEFT / RIGHT / STRAIGHT (yaw grows turning right)."""
    if turn_deg > TURN_THRESHOLD_DEG:
        return RoadOption.RIGHT
    if turn_deg < -TURN_THRESHOLD_DEG:
        return RoadOption.LEFT
    return RoadOption.STRAIGHT


def _neighbor_arrays(keys: list[LaneKey], sampled: dict, index: dict[LaneKey, int]) -> dict[str, np.ndarray]:
    """Same-direction lanes beside each lane (outside junctions) where CARLA's lane-change rule allows it."""
    import carla

    left = np.full(len(keys), -1, dtype=np.int64)
    right = np.full(len(keys), -1, dtype=np.int64)
    for i, key in enumerate(keys):
        mid = sampled[key]["mid"]
        if mid.is_junction:
            continue
        for side, getter, target in (
            (carla.LaneChange.Left, mid.get_left_lane, left),
            (carla.LaneChange.Right, mid.get_right_lane, right),
        ):
            if not (mid.lane_change & side):
                continue
            other = getter()
            j = index.get(_key(other)) if other is not None else None
            if j is not None and (other.lane_id > 0) == (key[2] > 0):
                target[i] = j
    return {"left_neighbor": left, "right_neighbor": right}


def _signal_arrays(
    cmap, root: ET.Element, keys: list[LaneKey], sections, junction: np.ndarray, successors: list[list[int]]
) -> dict[str, np.ndarray]:
    """Traffic lights (one per OpenDRIVE signal id), the junction connectors whose entry each one governs,
    and the groups of lights (OpenDRIVE controllers) that turn green together."""
    lanes_of_road: dict[int, list[int]] = {}
    for lane, key in enumerate(keys):
        lanes_of_road.setdefault(key[0], []).append(lane)
    predecessors: list[list[int]] = [[] for _ in keys]
    for lane, after in enumerate(successors):
        for successor in after:
            predecessors[successor].append(lane)
    lights: dict[str, int] = {}
    poses: list[tuple[float, float, float]] = []
    controlled: set[tuple[int, int]] = set()
    for landmark in cmap.get_all_landmarks():
        if landmark.type != TRAFFIC_LIGHT_TYPE:
            continue
        if landmark.id not in lights:
            t = landmark.transform
            lights[landmark.id] = len(poses)
            poses.append((t.location.x, t.location.y, t.rotation.yaw))
        validities = landmark.get_lane_validities()
        for lane in lanes_of_road.get(landmark.road_id, []):
            road, section, lane_id = keys[lane]
            s0, s1 = sections[(road, section)]
            if s0 - 1e-6 <= landmark.s <= s1 + 1e-6 and any(lo <= lane_id <= hi for lo, hi in validities):
                if junction[lane] >= 0:
                    controlled.add(
                        (lights[landmark.id], _connector_start(lane, keys, junction, predecessors))
                    )
                elif abs(landmark.s - (s1 if lane_id < 0 else s0)) <= SIGNAL_REACH_M:
                    # A light on the approach governs the connectors its lane leads into.
                    controlled.update((lights[landmark.id], c) for c in successors[lane] if junction[c] >= 0)
    signal_lanes = np.array(sorted(controlled), dtype=np.int64).reshape(-1, 2)
    group, signal_junction = _signal_groups(root, list(lights), signal_lanes, junction)
    return {
        "signals": np.array(poses, dtype=np.float64).reshape(-1, 3),
        "signal_ids": np.array(list(lights), dtype=str),
        "signal_lanes": signal_lanes,
        "signal_group": group,
        "signal_junction": signal_junction,
    }


def _connector_start(lane: int, keys: list[LaneKey], junction: np.ndarray, predecessors) -> int:
    """The first lane of a connector road (its first lane section), where the stop line of its light lies."""
    while True:
        before = [
            p for p in predecessors[lane] if keys[p][0] == keys[lane][0] and junction[p] == junction[lane]
        ]
        if len(before) != 1:
            return lane
        lane = before[0]


def _signal_groups(
    root: ET.Element, signal_ids: list[str], signal_lanes: np.ndarray, junction: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Group (S,) and junction id (S,) of each light. A group is one OpenDRIVE <controller> (a light no
    controller names is a group of its own); its junction is the <junction> listing the controller, else
    the one most of its governed connectors belong to (-1: none). Group numbers ascend in each junction's
    turn order: the controllers' sequence (the junction's entry first), then the order of their lights."""
    controller_of: dict[str, str] = {}
    sequence: dict[str, int] = {}
    for controller in root.findall("controller"):
        cid = controller.get("id", "")
        sequence[cid] = _int_attr(controller, "sequence")
        for control in controller.iter("control"):
            controller_of.setdefault(control.get("signalId", ""), cid)
    junction_of: dict[str, int] = {}
    for element in root.findall("junction"):
        for entry in element.findall("controller"):
            junction_of[entry.get("id", "")] = _int_attr(element, "id")
            sequence[entry.get("id", "")] = _int_attr(entry, "sequence")
    members: dict[str, list[int]] = {}
    for i, signal_id in enumerate(signal_ids):
        members.setdefault(controller_of.get(signal_id, f"light {signal_id}"), []).append(i)
    order = []
    for cid, lights in members.items():
        if cid in junction_of:
            junction_id = junction_of[cid]
        else:
            ids, counts = np.unique(
                junction[signal_lanes[np.isin(signal_lanes[:, 0], lights), 1]], return_counts=True
            )
            junction_id = int(ids[np.argmax(counts)]) if ids.size else -1
        order.append((junction_id, sequence.get(cid, 0), lights))
    group = np.full(len(signal_ids), -1, dtype=np.int64)
    signal_junction = np.full(len(signal_ids), -1, dtype=np.int64)
    for number, (junction_id, _, lights) in enumerate(sorted(order, key=lambda o: (o[0], o[1], o[2][0]))):
        group[lights] = number
        signal_junction[lights] = junction_id
    return group, signal_junction


def _int_attr(element: ET.Element, name: str) -> int:
    """An integer attribute, 0 when absent or not an integer."""
    try:
        return int(element.get(name, "0"))
    except ValueError:
        return 0
