"""A synthetic town's road network built from a declarative layout: lanes, lane connectors, roadblocks, boundaries
and the polygons around them.

A `TownLayout` (the towns themselves are in `layouts.py`) lists junctions (a position and a kind) and the two-way
roads between them (lanes per direction, speed limit, an optional bend or curve, an optional mid-block crosswalk);
a road with one free end is a stub that leads out of the town (traffic enters and leaves there). Arms point east,
north, west or south (local frame, metres, x east / y north). Junction kinds:

- `signal`: traffic lights; every approach has a traffic-light stop line and gets green in turn (4-way or T).
- `stop`: stop-controlled; every approach has a stop-sign stop line (the simulation gives approaches right of way
  in turn, like an all-way stop).
- `merge`: a three-arm junction without left turns (right in, right out); approaches have yield lines.

At a junction every approach gets straight, left and right connectors to the other arms (no left turns at a merge):
straight connectors join lane i to lane i (a lane with no straight partner becomes a turn lane; extra outgoing lanes
are fed from the rightmost lane), left turns leave the leftmost lane (lane_index 0, next to the centre line) into
the leftmost lane, right turns the rightmost lane into the rightmost lane. Crosswalks cross every junction arm and
the roads that declare one mid-block, a car park lies beside one straight east-west road.

Everything is built in the local frame; `Town.to_global` places it in a UTM frame (origin + rotation).
All object ids are distinct integers shared across layers (GPKG fids), so no id means two things.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import shapely

from rapid_planner.data.synthetic import geometry as geo

LANE_WIDTH = 3.5  # m
ARM_VECTORS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # E, N, W, S
ARM_NAMES = "ENWS"
TURN_LIMIT_MPS = 8.0  # speed limit on turning connectors
JUNCTION_KINDS = ("signal", "stop", "merge")

# nuPlan enum values written into the map.
STOP_PED_CROSSING = 0  # StopLineType.PED_CROSSING
STOP_SIGN = 1  # StopLineType.STOP_SIGN
STOP_TRAFFIC_LIGHT = 2  # StopLineType.TRAFFIC_LIGHT
STOP_YIELD = 4  # StopLineType.YIELD
STOP_TYPE_OF_KIND = {"signal": STOP_TRAFFIC_LIGHT, "stop": STOP_SIGN, "merge": STOP_YIELD}
TURN_TYPES = {"straight": 0, "right": 1, "left": 2}


@dataclass(frozen=True)
class JunctionSpec:
    """A junction of a layout."""

    name: str  # referenced by roads as "<name>.<arm>", arm one of E N W S
    xy: Tuple[float, float]  # centre, local frame (m)
    kind: str = "signal"  # signal / stop / merge (see the module docstring)


@dataclass(frozen=True)
class RoadSpec:
    """A two-way road of a layout, from `a` to `b` ("<junction>.<arm>"); `b=None` makes it a stub from `a`'s arm to
    the map edge."""

    a: str  # "<junction>.<arm>"
    b: Optional[str]  # "<junction>.<arm>", or None for a stub leading out of the town
    lanes: int = 2  # lanes per direction (1–3)
    speed_limit: float = 13.4  # m/s
    bend: float = 0.0  # sideways bulge of a road between two facing arms (m, + to the left of a → b)
    crosswalk: Optional[float] = None  # fraction along the road of a mid-block crosswalk (None: none)
    stub: Optional[float] = None  # length of a stub (m; None: TownConfig.stub)


@dataclass(frozen=True)
class TownLayout:
    """A town: junctions, roads and where its car park lies."""

    name: str  # short name (figures, tests)
    description: str  # one line: the town's character
    junctions: Tuple[JunctionSpec, ...]
    roads: Tuple[RoadSpec, ...]
    carpark_road: int  # index of a straight east-west road; the car park lies south of it
    rotation: float = 0.35  # rotation of the town in the UTM frame (rad)


@dataclass
class TownConfig:
    """Sizes shared by every town (the road topology comes from the layout)."""

    stub: float = 170.0  # default length of the roads leaving the town (m)
    junction_half: float = 18.0  # half size of an intersection square; lanes end on its edge (m)
    origin: Tuple[float, float] = (664000.0, 3996000.0)  # UTM position of the local origin (m)


@dataclass
class LaneSeg:
    """A lane or a lane connector."""

    fid: int  # lane / lane-connector fid
    is_connector: bool  # True for a lane connector
    roadblock: int  # lane group / lane group connector fid
    centerline: np.ndarray  # [P, 2] baseline path, local frame
    left_boundary: int  # boundary fid
    right_boundary: int  # boundary fid
    speed_limit: float  # m/s
    baseline_fid: int  # baseline_paths fid
    lane_index: int = -1  # 0 = leftmost (lanes only)
    successors: List[int] = field(default_factory=list)  # outgoing lane / connector fids
    predecessors: List[int] = field(default_factory=list)  # incoming lane / connector fids
    exit_lane: int = -1  # connector: the lane it leaves
    entry_lane: int = -1  # connector: the lane it enters
    turn: str = ""  # connector: straight / left / right
    intersection: int = -1  # connector: intersection fid
    junction: int = -1  # connector: junction index
    approach_arm: int = -1  # connector: arm (0 E, 1 N, 2 W, 3 S) it arrives from
    stop_lines: List[int] = field(default_factory=list)  # connector: fids of the stop lines controlling it
    signalised: bool = False  # connector: its stop line is a traffic light's
    polygon_fid: int = -1  # connector: gen_lane_connectors_scaled_width_polygons fid
    polygon: Optional[np.ndarray] = None  # [Q, 2] lane / connector polygon exterior

    @property
    def length(self) -> float:
        return float(geo.arc_length(self.centerline)[-1])


@dataclass
class Roadblock:
    """A lane group (roadblock) or lane group connector (roadblock connector)."""

    fid: int
    is_connector: bool
    lanes: List[int]  # lane fids by lane_index (lanes) / connector fids (connectors)
    polygon: np.ndarray  # [Q, 2] exterior
    from_roadblock: int = -1  # connector: incoming roadblock fid
    to_roadblock: int = -1  # connector: outgoing roadblock fid
    intersection: int = -1  # connector: intersection fid
    start_junction: int = -1  # lane group: junction it leaves (-1: map edge)
    end_junction: int = -1  # lane group: junction it enters (-1: map edge, a dead end)
    road: int = -1  # lane group: index of its road in the layout


@dataclass
class Junction:
    """A junction (intersection) of the town."""

    index: int
    fid: int  # intersection fid
    centre: np.ndarray  # [2]
    arms: List[int]  # arm directions present, ascending
    polygon: np.ndarray
    kind: str = "signal"  # signal / stop / merge
    name: str = ""
    incoming: Dict[int, int] = field(default_factory=dict)  # arm -> incoming roadblock fid
    outgoing: Dict[int, int] = field(default_factory=dict)  # arm -> outgoing roadblock fid
    half_width: Dict[int, float] = field(default_factory=dict)  # arm -> its road's half width (m)


@dataclass
class Crosswalk:
    """A crosswalk; mid-block ones are where pedestrians cross (vehicles yield)."""

    fid: int
    polygon: np.ndarray
    midblock: bool
    centre: np.ndarray  # [2] on the road centre line
    across: np.ndarray  # [2] unit vector across the road (the walking direction)
    half_width: float = 7.0  # half width of the road it crosses, centre line to kerb (m)


@dataclass
class Area:
    """A plain polygon object (stop line, walkway, car park, road segment, generic drivable area)."""

    fid: int
    polygon: np.ndarray
    attrs: Dict[str, object] = field(default_factory=dict)


def _parse_end(spec: str, names: Dict[str, int], layout: str) -> Tuple[int, int]:
    """"<junction>.<arm>" -> (junction index, arm)."""
    name, _, arm = spec.partition(".")
    if name not in names or len(arm) != 1 or arm not in ARM_NAMES:
        raise ValueError(f"town layout {layout!r}: road end {spec!r} is not '<junction>.<E|N|W|S>' of a junction "
                         f"of the layout ({sorted(names)})")
    return names[name], ARM_NAMES.index(arm)


def _box(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]])


class Town:
    """The road network of one synthetic town (see the module docstring)."""

    def __init__(self, layout: TownLayout, config: TownConfig = TownConfig()):
        self.layout = layout
        self.config = config
        self._next_fid = 1
        self.boundaries: Dict[int, np.ndarray] = {}
        self.lanes: Dict[int, LaneSeg] = {}  # lanes and connectors
        self.roadblocks: Dict[int, Roadblock] = {}  # lane groups and lane group connectors
        self.junctions: List[Junction] = []
        self.crosswalks: List[Crosswalk] = []
        self.stop_lines: List[Area] = []
        self.walkways: List[Area] = []
        self.carparks: List[Area] = []
        self.road_segments: List[Area] = []
        self.generic_areas: List[Area] = []
        self.edge_centrelines: List[np.ndarray] = []  # road centre lines, one per road of the layout
        self.edge_half_widths: List[float] = []  # centre line to kerb of each road (m)
        self._build()

    # ------------------------------------------------------------------ placement
    def to_global(self, xy: np.ndarray) -> np.ndarray:
        """Local [..., 2] → UTM [..., 2]."""
        c, s = np.cos(self.layout.rotation), np.sin(self.layout.rotation)
        xy = np.asarray(xy, dtype=np.float64)
        x = c * xy[..., 0] - s * xy[..., 1] + self.config.origin[0]
        y = s * xy[..., 0] + c * xy[..., 1] + self.config.origin[1]
        return np.stack([x, y], axis=-1)

    def rotate(self, v: np.ndarray) -> np.ndarray:
        """Rotate local vectors [..., 2] (velocities) into the UTM frame."""
        c, s = np.cos(self.layout.rotation), np.sin(self.layout.rotation)
        v = np.asarray(v, dtype=np.float64)
        return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)

    def heading_to_global(self, h: np.ndarray) -> np.ndarray:
        """Local heading → UTM heading, wrapped to (−π, π]."""
        g = np.asarray(h) + self.layout.rotation
        return np.arctan2(np.sin(g), np.cos(g))

    # ------------------------------------------------------------------ queries
    def drivable_area(self) -> shapely.Geometry:
        """Union of road segments, intersections, car parks and generic drivable areas (local frame)."""
        polys = [a.polygon for a in self.road_segments + self.carparks + self.generic_areas]
        polys += [j.polygon for j in self.junctions]
        return shapely.unary_union([shapely.Polygon(p) for p in polys])

    def entry_lanes(self) -> List[int]:
        """Lanes starting at the map edge (where traffic enters the town)."""
        return [f for rb in self.roadblocks.values() if not rb.is_connector and rb.start_junction < 0
                for f in rb.lanes]

    def plain_lanes(self) -> List[LaneSeg]:
        return [lane for lane in self.lanes.values() if not lane.is_connector]

    def connectors(self) -> List[LaneSeg]:
        return [lane for lane in self.lanes.values() if lane.is_connector]

    def lanes_of(self, fid: int) -> List[int]:
        """The lanes of the roadblock of lane `fid`, leftmost first."""
        return self.roadblocks[self.lanes[fid].roadblock].lanes

    # ------------------------------------------------------------------ building
    def _fid(self) -> int:
        fid = self._next_fid
        self._next_fid += 1
        return fid

    def _boundary(self, points: np.ndarray) -> int:
        fid = self._fid()
        self.boundaries[fid] = points
        return fid

    def _build(self) -> None:
        lay, cfg = self.layout, self.config
        h = cfg.junction_half
        names: Dict[str, int] = {}
        for spec in lay.junctions:
            if spec.kind not in JUNCTION_KINDS:
                raise ValueError(f"town layout {lay.name!r}: junction {spec.name!r} has kind {spec.kind!r} "
                                 f"(expected one of {JUNCTION_KINDS})")
            centre = np.array(spec.xy, dtype=np.float64)
            sq = _box(centre - h, centre + h)
            names[spec.name] = len(self.junctions)
            self.junctions.append(Junction(len(self.junctions), self._fid(), centre, [], sq, spec.kind, spec.name))

        def arm_point(j: int, arm: int) -> np.ndarray:
            return self.junctions[j].centre + h * ARM_VECTORS[arm]

        for r, road in enumerate(lay.roads):
            if not 1 <= road.lanes <= 3:
                raise ValueError(f"town layout {lay.name!r}: road {r} has {road.lanes} lanes per direction "
                                 "(expected 1–3)")
            ja, arm_a = _parse_end(road.a, names, lay.name)
            if road.b is None:  # stub: from the map edge into junction a
                length = cfg.stub if road.stub is None else road.stub
                p1 = arm_point(ja, arm_a)
                p0 = p1 + length * ARM_VECTORS[arm_a]
                start, end = None, (ja, arm_a)
                centre = geo.resample(np.stack([p0, p1]), 1.0)
            else:
                jb, arm_b = _parse_end(road.b, names, lay.name)
                start, end = (ja, arm_a), (jb, arm_b)
                p0, p1 = arm_point(ja, arm_a), arm_point(jb, arm_b)
                u0, u1 = ARM_VECTORS[arm_a], -ARM_VECTORS[arm_b]
                d = p1 - p0
                if np.allclose(u0, u1) and abs(u0[0] * d[1] - u0[1] * d[0]) < 1e-6:
                    line = geo.resample(np.stack([p0, p1]), 1.0)
                    t = geo.arc_length(line) / max(geo.arc_length(line)[-1], 1e-9)
                    normal = np.array([-u0[1], u0[0]])
                    # A bulge 64·t³(1−t)³ (peak 1 at t = ½) with zero slope and curvature at both ends, so the
                    # road meets the junctions square on and joins their straight-ended connectors without a kink.
                    bulge = 64.0 * t ** 3 * (1.0 - t) ** 3
                    centre = geo.resample(line + road.bend * bulge[:, None] * normal, 1.0)
                else:
                    centre = geo.smooth_connection(p0, np.arctan2(u0[1], u0[0]), p1, np.arctan2(u1[1], u1[0]),
                                                   step=1.0)
            for j, arm in (start, end) if start else (end,):
                if arm in self.junctions[j].arms:
                    raise ValueError(f"town layout {lay.name!r}: arm {ARM_NAMES[arm]} of junction "
                                     f"{self.junctions[j].name!r} is used by two roads")
                self.junctions[j].arms.append(arm)
            hw = LANE_WIDTH * road.lanes
            self.edge_centrelines.append(centre)
            self.edge_half_widths.append(hw)
            fwd = self._roadblock_along(centre, road.lanes, road.speed_limit, r)
            bwd = self._roadblock_along(centre[::-1].copy(), road.lanes, road.speed_limit, r)
            if start is not None:
                j = self.junctions[start[0]]
                self.roadblocks[fwd].start_junction = j.index
                self.roadblocks[bwd].end_junction = j.index
                j.outgoing[start[1]] = fwd
                j.incoming[start[1]] = bwd
                j.half_width[start[1]] = hw
            jend = self.junctions[end[0]]
            self.roadblocks[fwd].end_junction = jend.index
            self.roadblocks[bwd].start_junction = jend.index
            jend.incoming[end[1]] = fwd
            jend.outgoing[end[1]] = bwd
            jend.half_width[end[1]] = hw
            seg = np.concatenate([geo.offset(centre, hw), geo.offset(centre, -hw)[::-1], geo.offset(centre, hw)[:1]])
            self.road_segments.append(Area(self._fid(), seg, {"lane_group_fids": f"{fwd},{bwd}"}))
            for side in (1.0, -1.0):
                inner = geo.offset(centre, side * (hw + 0.5))
                outer = geo.offset(centre, side * (hw + 3.5))
                self.walkways.append(Area(self._fid(), np.concatenate([inner, outer[::-1], inner[:1]])))

        for j in self.junctions:
            j.arms.sort()
            if len(j.arms) < 2 or (j.kind == "merge" and len(j.arms) != 3):
                raise ValueError(f"town layout {lay.name!r}: junction {j.name!r} ({j.kind}) has arms "
                                 f"{[ARM_NAMES[a] for a in j.arms]}")
            self._build_junction(j)
            # Paved corners between neighbouring arms (generic drivable areas): room for a tracked vehicle that
            # cuts a right turn a little, like the kerb radius of a real junction.
            for a in j.arms:
                b = (a + 1) % 4
                if b in j.arms:
                    u, v = ARM_VECTORS[a], ARM_VECTORS[b]
                    p0 = j.centre + j.half_width[b] * u + j.half_width[a] * v
                    self.generic_areas.append(Area(self._fid(), _box(p0, j.centre + (h + 14.0) * (u + v))))

        for r, road in enumerate(lay.roads):
            if road.crosswalk is not None:
                self._midblock_crosswalk(self.edge_centrelines[r], self.edge_half_widths[r], road.crosswalk)
        self._carpark(lay.carpark_road)

    def _midblock_crosswalk(self, centre: np.ndarray, hw: float, frac: float) -> None:
        s = geo.arc_length(centre)
        k = int(np.searchsorted(s, frac * s[-1]))
        p, hd = centre[k], geo.headings(centre)[k]
        along = np.array([np.cos(hd), np.sin(hd)])
        across = np.array([-along[1], along[0]])
        w = hw + 0.5
        poly = np.stack([p - 2 * along - w * across, p + 2 * along - w * across, p + 2 * along + w * across,
                         p - 2 * along + w * across, p - 2 * along - w * across])
        self.crosswalks.append(Crosswalk(self._fid(), poly, True, p, across, hw))
        for sign in (1.0, -1.0):  # pedestrian-crossing stop polygons in front of it, both directions
            q = p - sign * 3.5 * along
            side = -sign * across  # lanes of the direction `sign * along` lie on its right
            poly_s = np.stack([q - sign * 0.5 * along, q + sign * 0.5 * along, q + sign * 0.5 * along + hw * side,
                               q - sign * 0.5 * along + hw * side, q - sign * 0.5 * along])
            self.stop_lines.append(Area(self._fid(), poly_s, {"stop_polygon_type_fid": STOP_PED_CROSSING,
                                                               "lane_connector_fids": ""}))

    def _carpark(self, road: int) -> None:
        """Car park south of a straight east-west road, with a generic drivable driveway to the road."""
        centre, hw = self.edge_centrelines[road], self.edge_half_widths[road]
        if np.ptp(centre[:, 1]) > 1e-6:
            raise ValueError(f"town layout {self.layout.name!r}: carpark_road {road} is not a straight east-west "
                             "road")
        xa, xb = np.sort(centre[[0, -1], 0])
        y = float(centre[0, 1])
        x0, x1 = xa + 0.25 * (xb - xa), xa + 0.75 * (xb - xa)
        y0, y1 = y - hw - 52.0, y - hw - 4.0
        self.carparks.append(Area(self._fid(), _box(np.array([x0, y0]), np.array([x1, y1])), {"heading": 0.0}))
        xm = 0.5 * (x0 + x1) + 20.0
        self.generic_areas.append(Area(self._fid(), _box(np.array([xm - 4, y1]), np.array([xm + 4, y - hw]))))
        self.carpark_box = (x0, x1, y0, y1)

    def _roadblock_along(self, centre: np.ndarray, n_lanes: int, limit: float, road: int) -> int:
        """A lane group of `n_lanes` lanes on the right of the directed centre line; returns its fid."""
        rb_fid = self._fid()
        bnd = [self._boundary(geo.offset(centre, -LANE_WIDTH * k)) for k in range(n_lanes + 1)]
        lane_fids = []
        for i in range(n_lanes):
            fid = self._fid()
            cl = geo.offset(centre, -LANE_WIDTH * (i + 0.5))
            poly = geo.polygon_from_boundaries(self.boundaries[bnd[i]], self.boundaries[bnd[i + 1]])
            self.lanes[fid] = LaneSeg(fid, False, rb_fid, cl, bnd[i], bnd[i + 1], limit, self._fid(), lane_index=i,
                                      polygon=poly)
            lane_fids.append(fid)
        poly = geo.polygon_from_boundaries(self.boundaries[bnd[0]], self.boundaries[bnd[-1]])
        self.roadblocks[rb_fid] = Roadblock(rb_fid, False, lane_fids, poly, road=road)
        return rb_fid

    @staticmethod
    def _lane_pairs(turn: str, n_in: int, n_out: int) -> List[Tuple[int, int]]:
        """(incoming lane index, outgoing lane index) of the connectors of one movement."""
        if turn == "left":
            return [(0, 0)]
        if turn == "right":
            return [(n_in - 1, n_out - 1)]
        pairs = [(i, i) for i in range(min(n_in, n_out))]
        return pairs + [(n_in - 1, i) for i in range(n_in, n_out)]  # extra outgoing lanes from the rightmost

    def _build_junction(self, j: Junction) -> None:
        h = self.config.junction_half
        for a in j.arms:
            rb_in = self.roadblocks[j.incoming[a]]
            conn_fids: List[int] = []
            stop_fid = self._fid()
            for b in j.arms:
                if b == a:
                    continue
                turn = {2: "straight", 3: "left", 1: "right"}[(b - a) % 4]
                if j.kind == "merge" and turn == "left":
                    continue
                rb_out = self.roadblocks[j.outgoing[b]]
                rbc_fid = self._fid()
                rbc_lanes = []
                for i_in, i_out in self._lane_pairs(turn, len(rb_in.lanes), len(rb_out.lanes)):
                    lin, lout = self.lanes[rb_in.lanes[i_in]], self.lanes[rb_out.lanes[i_out]]
                    h0 = geo.headings(lin.centerline)[-1]
                    h1 = geo.headings(lout.centerline)[0]
                    cl = geo.smooth_connection(lin.centerline[-1], h0, lout.centerline[0], h1, step=0.5)
                    left = self._boundary(geo.offset(cl, LANE_WIDTH / 2))
                    right = self._boundary(geo.offset(cl, -LANE_WIDTH / 2))
                    limit = min(lin.speed_limit, lout.speed_limit) if turn == "straight" else TURN_LIMIT_MPS
                    fid = self._fid()
                    poly = geo.polygon_from_boundaries(self.boundaries[left], self.boundaries[right])
                    seg = LaneSeg(fid, True, rbc_fid, cl, left, right, limit, self._fid(), exit_lane=lin.fid,
                                  entry_lane=lout.fid, turn=turn, intersection=j.fid, junction=j.index,
                                  approach_arm=a, stop_lines=[stop_fid], signalised=j.kind == "signal",
                                  polygon_fid=self._fid(), polygon=poly)
                    self.lanes[fid] = seg
                    lin.successors.append(fid)
                    lout.predecessors.append(fid)
                    seg.predecessors.append(lin.fid)
                    seg.successors.append(lout.fid)
                    rbc_lanes.append(fid)
                    conn_fids.append(fid)
                first, last = self.lanes[rbc_lanes[0]], self.lanes[rbc_lanes[-1]]
                poly = geo.polygon_from_boundaries(self.boundaries[first.left_boundary],
                                                   self.boundaries[last.right_boundary])
                self.roadblocks[rbc_fid] = Roadblock(rbc_fid, True, rbc_lanes, poly, rb_in.fid, rb_out.fid, j.fid)
            for fid in rb_in.lanes:
                if not self.lanes[fid].successors:
                    raise ValueError(f"town layout {self.layout.name!r}: lane {self.lanes[fid].lane_index} of arm "
                                     f"{ARM_NAMES[a]} of junction {j.name!r} leads nowhere (more lanes than the "
                                     "movements from it)")
            # Stop line (traffic light, stop sign or yield) straddling the start of the approach's connectors.
            hw = j.half_width[a]
            lane0 = self.lanes[rb_in.lanes[0]]
            end, hd = lane0.centerline[-1], geo.headings(lane0.centerline)[-1]
            along = np.array([np.cos(hd), np.sin(hd)])
            right = np.array([along[1], -along[0]])
            base = end - (LANE_WIDTH / 2) * right  # on the centre line
            poly = np.stack([base - 1.5 * along, base + 0.5 * along, base + 0.5 * along + hw * right,
                             base - 1.5 * along + hw * right, base - 1.5 * along])
            self.stop_lines.append(Area(stop_fid, poly, {"stop_polygon_type_fid": STOP_TYPE_OF_KIND[j.kind],
                                                         "lane_connector_fids": ",".join(map(str, conn_fids))}))
            # Crosswalk across the arm, inside the intersection square.
            u = ARM_VECTORS[a]
            v = np.array([-u[1], u[0]])
            c0, c1 = j.centre + (h - 4.5) * u, j.centre + (h - 0.5) * u
            w = hw + 0.5
            poly = np.stack([c0 - w * v, c1 - w * v, c1 + w * v, c0 + w * v, c0 - w * v])
            self.crosswalks.append(Crosswalk(self._fid(), poly, False, 0.5 * (c0 + c1), v, hw))
