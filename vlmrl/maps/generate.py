"""Generate the project's own towns as ASAM OpenDRIVE, so the simulator has maps that ship with the package.

A town is a street lattice (CARLA frame: x east, y south) with some streets left out. Lattice nodes with
three or four streets become junctions (T or 4-way) whose connectors cover every right, straight and left
turn (no U-turns); nodes with two perpendicular streets become rounded corners of one continuous road.
Geometry is axis-aligned lines and 90-degree arcs placed at explicit coordinates, so no trigonometry
reaches the file and the output is the same bytes on every machine.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from scenariogeneration import xodr

from vlmrl.core.errors import UserError
from vlmrl.core.files import check_output_dir

TOWN_NAMES: tuple[str, ...] = ("grid_small", "grid_large", "multilane")

Node = tuple[int, int]
Vec = tuple[int, int]

# Unit directions in the OpenDRIVE frame (x east, y north) and their exact headings.
EAST, NORTH, WEST, SOUTH = (1, 0), (0, 1), (-1, 0), (0, -1)
DIRECTIONS: tuple[Vec, ...] = (EAST, NORTH, WEST, SOUTH)
HEADING_RAD: dict[Vec, float] = {EAST: 0.0, NORTH: math.pi / 2, WEST: math.pi, SOUTH: -math.pi / 2}

TRAFFIC_LIGHT_TYPE = "1000001"
MARK_WIDTH_M = 0.15
SOLID_CENTRE_BEFORE_JUNCTION_M = 10.0
SIGNAL_SETBACK_M = 1.0
SIGNAL_SIDE_CLEARANCE_M = 1.0
FILE_DATE = "2025-01-01T00:00:00"
GEO_REFERENCE = "+proj=tmerc +lat_0=0 +lon_0=0 +k=1 +x_0=0 +y_0=0 +datum=WGS84 +units=m +no_defs"


@dataclass(frozen=True)
class TownSpec:
    """A street lattice and the road dimensions used to build one town."""

    name: str
    xs: tuple[float, ...]  # lattice column positions, CARLA x (east), m
    ys: tuple[float, ...]  # lattice row positions, CARLA y (south), m
    missing_streets: frozenset[frozenset[Node]] = field(default_factory=frozenset)
    lanes_per_direction: int = 1
    lane_width_m: float = 4.0
    junction_radius_m: float = 12.0  # distance from a junction centre to where its arms' roads end
    corner_radius_m: float = 15.0  # centre-line radius of a rounded corner
    speed_limit_kmh: float = 40.0
    signalised_4_way: bool = True


def _streets(*pairs: tuple[Node, Node]) -> frozenset[frozenset[Node]]:
    return frozenset(frozenset(p) for p in pairs)


TOWNS: dict[str, TownSpec] = {
    # ~200 x 200 m like Town02: 6 T-junctions, 2 4-way junctions, one interior rounded corner.
    "grid_small": TownSpec(
        name="grid_small",
        xs=(0.0, 75.0, 135.0, 200.0),
        ys=(0.0, 65.0, 135.0, 200.0),
        missing_streets=_streets(((1, 0), (1, 1)), ((0, 1), (1, 1)), ((2, 2), (2, 3))),
    ),
    # ~410 x 335 m like Town01, irregular blocks: 10 T-junctions, 2 4-way junctions.
    "grid_large": TownSpec(
        name="grid_large",
        xs=(0.0, 95.0, 210.0, 310.0, 410.0),
        ys=(0.0, 120.0, 215.0, 335.0),
        missing_streets=_streets(((1, 0), (1, 1)), ((1, 1), (2, 1)), ((0, 2), (1, 2)), ((3, 2), (3, 3))),
    ),
    # ~320 x 240 m, two lanes per direction (lane changes on roads), 6 T-junctions, 2 4-way junctions.
    "multilane": TownSpec(
        name="multilane",
        xs=(0.0, 110.0, 220.0, 320.0),
        ys=(0.0, 120.0, 240.0),
        lanes_per_direction=2,
        lane_width_m=3.5,
        junction_radius_m=15.0,
        corner_radius_m=20.0,
        speed_limit_kmh=50.0,
    ),
}


@dataclass(frozen=True)
class Arm:
    """One road end at a junction: the road, which of its ends touches the junction, and its direction."""

    road_id: int
    contact: xodr.ContactPoint
    direction: Vec  # from the junction centre out along the arm

    def incoming_lane(self, k: int) -> int:
        """OpenDRIVE id of the k-th lane (1 = next to the centre line) driving into the junction."""
        return -k if self.contact == xodr.ContactPoint.end else k

    def outgoing_lane(self, k: int) -> int:
        """OpenDRIVE id of the k-th lane driving away from the junction."""
        return k if self.contact == xodr.ContactPoint.end else -k


@dataclass(frozen=True)
class RoadPath:
    """A road between two junctions: the lattice nodes it passes and the direction of each step."""

    nodes: tuple[Node, ...]
    steps: tuple[Vec, ...]


def _add(p: tuple[float, float], d: Vec, length: float) -> tuple[float, float]:
    return (p[0] + d[0] * length, p[1] + d[1] * length)


def _right_of(d: Vec) -> Vec:
    return (d[1], -d[0])


def _left_of(d: Vec) -> Vec:
    return (-d[1], d[0])


def _neg(d: Vec) -> Vec:
    return (-d[0], -d[1])


class Lattice:
    """The street graph of a TownSpec: node positions in the OpenDRIVE frame and each node's street directions."""

    def __init__(self, spec: TownSpec) -> None:
        self.spec = spec
        self.position: dict[Node, tuple[float, float]] = {
            (i, j): (x, 0.0 - y)
            for i, x in enumerate(spec.xs)
            for j, y in enumerate(spec.ys)  # 0.0 - 0.0 is not -0.0
        }
        self.streets: dict[Node, list[Vec]] = {n: [] for n in self.position}
        for i, j in self.position:
            for d, other in ((EAST, (i + 1, j)), (SOUTH, (i, j + 1))):
                if other in self.position and frozenset(((i, j), other)) not in spec.missing_streets:
                    self.streets[(i, j)].append(d)
                    self.streets[other].append(_neg(d))
        for node, dirs in self.streets.items():
            if len(dirs) == 1:
                raise ValueError(f"{spec.name}: lattice node {node} is a dead end")
            dirs.sort(key=DIRECTIONS.index)

    def step(self, node: Node, d: Vec) -> Node:
        """The lattice neighbour of node in direction d (OpenDRIVE frame, so north is row - 1)."""
        return (node[0] + d[0], node[1] - d[1])

    def is_junction(self, node: Node) -> bool:
        """A node where three or more streets meet (two make a corner or a straight, not a junction)."""
        return len(self.streets[node]) >= 3

    def junctions(self) -> list[Node]:
        """The junction nodes in sorted order, so road and junction ids are reproducible."""
        return sorted(n for n in self.position if self.is_junction(n))

    def road_paths(self) -> list[RoadPath]:
        """Every road, traced from each junction arm through corners and straight nodes to the next junction."""
        paths: list[RoadPath] = []
        used: set[tuple[Node, Vec]] = set()
        for start in self.junctions():
            for d0 in self.streets[start]:
                if (start, d0) in used:
                    continue
                nodes, steps = [start], [d0]
                node, d = self.step(start, d0), d0
                while not self.is_junction(node):
                    if node == start:
                        raise ValueError(f"{self.spec.name}: loop without a junction at {start}")
                    nodes.append(node)
                    d = next(o for o in self.streets[node] if o != _neg(d))
                    steps.append(d)
                    node = self.step(node, d)
                if node == start:
                    raise ValueError(f"{self.spec.name}: road from junction {start} returns to it")
                nodes.append(node)
                used.add((start, d0))
                used.add((node, _neg(d)))
                paths.append(RoadPath(tuple(nodes), tuple(steps)))
        return paths


def _line_length(a: tuple[float, float], b: tuple[float, float]) -> float:
    length = abs(b[0] - a[0]) + abs(b[1] - a[1])
    if length <= 1.0:
        raise ValueError(f"street piece from {a} to {b} is too short for the junction and corner radii")
    return length


def _plan_view(spec: TownSpec, lattice: Lattice, path: RoadPath) -> xodr.PlanView:
    """Lines along the streets and a 90-degree arc at each corner, from one junction edge to the other."""
    plan = xodr.PlanView()
    r_junction, r_corner = spec.junction_radius_m, spec.corner_radius_m
    point = _add(lattice.position[path.nodes[0]], path.steps[0], r_junction)
    heading_dir = path.steps[0]
    for node, d_out in zip(path.nodes[1:-1], path.steps[1:], strict=True):
        if d_out == heading_dir:
            continue
        corner = lattice.position[node]
        arc_start = _add(corner, heading_dir, -r_corner)
        heading = HEADING_RAD[heading_dir]
        plan.add_fixed_geometry(xodr.Line(_line_length(point, arc_start)), *point, heading)
        curvature = 1.0 / r_corner if d_out == _left_of(heading_dir) else -1.0 / r_corner
        plan.add_fixed_geometry(xodr.Arc(curvature, length=math.pi / 2 * r_corner), *arc_start, heading)
        point, heading_dir = _add(corner, d_out, r_corner), d_out
    end = _add(lattice.position[path.nodes[-1]], heading_dir, -r_junction)
    plan.add_fixed_geometry(xodr.Line(_line_length(point, end)), *point, HEADING_RAD[heading_dir])
    return plan


def _mark(kind: xodr.RoadMarkType, color: xodr.RoadMarkColor, soffset: float = 0.0) -> xodr.RoadMark:
    """A line; only broken white lines (between lanes of one direction) allow lane changes, as in CARLA towns."""
    crossable = kind == xodr.RoadMarkType.broken and color == xodr.RoadMarkColor.white
    lane_change = xodr.LaneChange.both if crossable else xodr.LaneChange.none
    return xodr.RoadMark(kind, width=MARK_WIDTH_M, soffset=soffset, color=color, laneChange=lane_change)


def _centre_marks(spec: TownSpec, length: float) -> list[xodr.RoadMark]:
    """Double solid yellow on multi-lane roads; broken yellow on single-lane roads, solid near junctions."""
    yellow = xodr.RoadMarkColor.yellow
    if spec.lanes_per_direction > 1:
        return [_mark(xodr.RoadMarkType.solid_solid, yellow)]
    solid = SOLID_CENTRE_BEFORE_JUNCTION_M
    if length <= 3 * solid:
        return [_mark(xodr.RoadMarkType.solid, yellow)]
    return [
        _mark(xodr.RoadMarkType.solid, yellow),
        _mark(xodr.RoadMarkType.broken, yellow, solid),
        _mark(xodr.RoadMarkType.solid, yellow, length - solid),
    ]


def _street_lanes(spec: TownSpec, length: float) -> xodr.Lanes:
    """Lanes of a road between junctions: n driving lanes each way, white lines between them and at the edges."""
    centre = xodr.Lane(xodr.LaneType.none)
    for mark in _centre_marks(spec, length):
        centre.add_roadmark(mark)
    section = xodr.LaneSection(0, centre)
    n = spec.lanes_per_direction
    white = xodr.RoadMarkColor.white
    for k in range(1, n + 1):
        kind = xodr.RoadMarkType.solid if k == n else xodr.RoadMarkType.broken
        for add in (section.add_left_lane, section.add_right_lane):
            lane = xodr.Lane(xodr.LaneType.driving, a=spec.lane_width_m)
            lane.add_roadmark(_mark(kind, white))
            add(lane)
    lanes = xodr.Lanes()
    lanes.add_lanesection(section)
    return lanes


def _traffic_lights(spec: TownSpec, road: xodr.Road, arm: Arm, length: float) -> None:
    """One traffic light per arm of a junction, at the right edge of the lanes that enter it."""
    n = spec.lanes_per_direction
    edge = n * spec.lane_width_m + SIGNAL_SIDE_CLEARANCE_M
    if arm.contact == xodr.ContactPoint.end:
        s, t, orientation = length - SIGNAL_SETBACK_M, -edge, xodr.Orientation.positive
    else:
        s, t, orientation = SIGNAL_SETBACK_M, edge, xodr.Orientation.negative
    light = xodr.Signal(
        s,
        t,
        country="OpenDRIVE",
        Type=TRAFFIC_LIGHT_TYPE,
        subtype="-1",
        name="traffic light",
        dynamic=xodr.Dynamic.yes,
        orientation=orientation,
        zOffset=3.0,
        height=1.0,
        width=0.5,
    )
    lanes_in = sorted((arm.incoming_lane(1), arm.incoming_lane(n)))
    light.add_validity(lanes_in[0], lanes_in[1])
    road.add_signal(light)


def _turn_lanes(spec: TownSpec, d_in: Vec, d_out: Vec) -> tuple[str, list[int]] | None:
    """Kind of turn from travel direction d_in to d_out and which lanes (1 = inner) make it; None for U-turns."""
    n = spec.lanes_per_direction
    if d_out == d_in:
        return "straight", list(range(1, n + 1))
    if d_out == _left_of(d_in):
        return "left", [1]
    if d_out == _right_of(d_in):
        return "right", [n]
    return None


def _connector_plan(
    spec: TownSpec, centre: tuple[float, float], d_in: Vec, turn: str, k: int
) -> xodr.PlanView:
    """Reference line of the connector for lane k: the lane's left edge, from arm edge to arm edge."""
    r = spec.junction_radius_m
    edge_offset = (k - 1) * spec.lane_width_m
    start = _add(_add(centre, d_in, -r), _right_of(d_in), edge_offset)
    if turn == "straight":
        geometry = xodr.Line(2 * r)
    elif turn == "left":
        geometry = xodr.Arc(1.0 / (r + edge_offset), length=math.pi / 2 * (r + edge_offset))
    else:
        geometry = xodr.Arc(-1.0 / (r - edge_offset), length=math.pi / 2 * (r - edge_offset))
    plan = xodr.PlanView()
    plan.add_fixed_geometry(geometry, *start, HEADING_RAD[d_in])
    return plan


_NO_MARK = xodr.RoadMark(xodr.RoadMarkType.none, laneChange=xodr.LaneChange.none)


def _connector_lanes(spec: TownSpec, lane_from: int, lane_to: int) -> xodr.Lanes:
    centre = xodr.Lane(xodr.LaneType.none)
    centre.add_roadmark(_NO_MARK)
    lane = xodr.Lane(xodr.LaneType.driving, a=spec.lane_width_m)
    lane.add_roadmark(_NO_MARK)
    lane.add_link("predecessor", lane_from)
    lane.add_link("successor", lane_to)
    section = xodr.LaneSection(0, centre)
    section.add_right_lane(lane)
    lanes = xodr.Lanes()
    lanes.add_lanesection(section)
    return lanes


def _speed(road: xodr.Road, spec: TownSpec) -> xodr.Road:
    road.add_type(xodr.RoadType.town, speed=spec.speed_limit_kmh, speed_unit="km/h")
    return road


def build_town(spec: TownSpec) -> xodr.OpenDrive:
    """All roads, junction connectors and traffic lights of one town as a scenariogeneration OpenDrive."""
    lattice = Lattice(spec)
    junction_ids = {node: 100 + i for i, node in enumerate(lattice.junctions())}
    odr = xodr.OpenDrive(spec.name, revMajor="1", revMinor="4", geo_reference=GEO_REFERENCE)
    arms: dict[Node, list[Arm]] = {node: [] for node in junction_ids}
    roads: dict[int, tuple[xodr.Road, float]] = {}
    for road_id, path in enumerate(lattice.road_paths(), start=1):
        plan = _plan_view(spec, lattice, path)
        length = plan.get_total_length()
        road = _speed(xodr.Road(road_id, plan, _street_lanes(spec, length)), spec)
        first, last = path.nodes[0], path.nodes[-1]
        road.add_predecessor(xodr.ElementType.junction, junction_ids[first])
        road.add_successor(xodr.ElementType.junction, junction_ids[last])
        arms[first].append(Arm(road_id, xodr.ContactPoint.start, path.steps[0]))
        arms[last].append(Arm(road_id, xodr.ContactPoint.end, _neg(path.steps[-1])))
        roads[road_id] = (road, length)
        odr.add_road(road)

    connector_id = 1000
    junctions = []
    for node, junction_id in junction_ids.items():
        junction = xodr.Junction(f"junction {junction_id}", junction_id)
        node_arms = sorted(arms[node], key=lambda a: DIRECTIONS.index(a.direction))
        for arm_in in node_arms:
            d_in = _neg(arm_in.direction)
            for arm_out in node_arms:
                turn = _turn_lanes(spec, d_in, arm_out.direction)
                if turn is None:
                    continue
                kind, lanes = turn
                for k in lanes:
                    lane_in, lane_out = arm_in.incoming_lane(k), arm_out.outgoing_lane(k)
                    plan = _connector_plan(spec, lattice.position[node], d_in, kind, k)
                    connector = xodr.Road(
                        connector_id, plan, _connector_lanes(spec, lane_in, lane_out), road_type=junction_id
                    )
                    connector.add_predecessor(xodr.ElementType.road, arm_in.road_id, arm_in.contact)
                    connector.add_successor(xodr.ElementType.road, arm_out.road_id, arm_out.contact)
                    odr.add_road(_speed(connector, spec))
                    connection = xodr.Connection(arm_in.road_id, connector_id, xodr.ContactPoint.start)
                    connection.add_lanelink(lane_in, -1)
                    junction.add_connection(connection)
                    connector_id += 1
        if spec.signalised_4_way and len(node_arms) == 4:
            for arm in node_arms:
                road, length = roads[arm.road_id]
                _traffic_lights(spec, road, arm, length)
        junctions.append(junction)
    for junction in junctions:
        odr.add_junction(junction)
    return odr


def _set_header(root: ET.Element, spec: TownSpec) -> None:
    """Fixed date (scenariogeneration writes the current time) and the town's extent, north/south in xodr y."""
    margin = spec.lanes_per_direction * spec.lane_width_m
    header = root.find("header")
    if header is None:
        raise ValueError("scenariogeneration wrote no <header> element")
    header.set("date", FILE_DATE)
    header.set("north", str(-min(spec.ys) + margin))
    header.set("south", str(-max(spec.ys) - margin))
    header.set("east", str(max(spec.xs) + margin))
    header.set("west", str(min(spec.xs) - margin))


def town_xodr(name: str) -> bytes:
    """The OpenDRIVE file of a shipped town, as bytes that depend only on this code."""
    if name not in TOWNS:
        raise UserError(f"unknown town {name!r}: choose from {', '.join(TOWN_NAMES)}")
    spec = TOWNS[name]
    root = build_town(spec).get_element()
    _set_header(root, spec)
    for number, signal in enumerate(root.iter("signal"), start=1):
        signal.set("id", str(number))
    ET.indent(root, space="    ")
    text = ET.tostring(root, encoding="unicode")
    return ('<?xml version="1.0" encoding="utf-8"?>\n' + text + "\n").encode("utf-8")


def generate_towns(out_dir: Path, names: Iterable[str] | None = None, force: bool = False) -> list[Path]:
    """Write `<out_dir>/<name>.xodr` for each town (all of TOWN_NAMES by default) and return the paths.

    Everything is checked before the first file is written: a file there with other bytes (a user's own
    town of that name) is replaced only with `force`; one with the same bytes is simply rewritten."""
    chosen = list(dict.fromkeys(TOWN_NAMES if names is None else names))
    unknown = [n for n in chosen if n not in TOWNS]
    if unknown:
        raise UserError(f"unknown town {unknown[0]!r}: choose from {', '.join(TOWN_NAMES)}")
    out_dir = Path(out_dir)
    check_output_dir(out_dir, "--out")
    files = {out_dir / f"{name}.xodr": town_xodr(name) for name in chosen}
    for path, data in files.items():
        if path.is_dir():
            raise UserError(f"{path} is a folder: move it away, or choose another --out")
        if not force and path.exists() and path.read_bytes() != data:
            raise UserError(
                f"{path} exists and differs from the generated town: pass --force to overwrite it, "
                "or choose another --out"
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    for path, data in files.items():
        path.write_bytes(data)
    return list(files)
