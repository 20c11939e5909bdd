"""The synthetic town's road network: lanes, lane connectors, roadblocks, boundaries and the polygons around them.

Layout (local frame, metres, x east / y north; `block` = grid spacing):
```
            N stub          N stub
              |               |
  W stub -- I3 ---(11.2)--- I4 ---\\   curved road (11.2)
              |               |    \\
           (13.4)          (11.2)   \\
              |               |      \\
  W stub -- I1 ---(13.4)--- I2 ---(15.6)--- T
              |               |              |
            S stub          S stub         S stub
```
I1-I4 are signalised four-way intersections (every approach has straight, left and right connectors), T is a
signalised T-junction. Every road has two lanes per direction (lane_index 0 = leftmost, next to the centre line),
stubs lead out of the town (entries and exits). Crosswalks cross every intersection arm and several roads mid-block,
traffic-light stop lines sit at the end of every approach, a car park lies south of the I1-I2 road.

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
LANES_PER_DIRECTION = 2
ROAD_HALF_WIDTH = LANE_WIDTH * LANES_PER_DIRECTION  # m, centre line to kerb
ARM_VECTORS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # E, N, W, S
TURN_LIMIT_MPS = 8.0  # speed limit on turning connectors

# nuPlan enum values written into the map.
STOP_TRAFFIC_LIGHT = 2  # StopLineType.TRAFFIC_LIGHT
STOP_PED_CROSSING = 0  # StopLineType.PED_CROSSING
TURN_TYPES = {"straight": 0, "right": 1, "left": 2}


@dataclass
class TownConfig:
    """Size of the town (the road topology is fixed)."""

    block: float = 220.0  # distance between neighbouring intersections (m)
    stub: float = 170.0  # length of the roads leaving the town (m)
    junction_half: float = 18.0  # half size of an intersection square; lanes end on its edge (m)
    origin: Tuple[float, float] = (664000.0, 3996000.0)  # UTM position of the local origin (m)
    rotation: float = 0.35  # rotation of the town in the UTM frame (rad)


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
    stop_lines: List[int] = field(default_factory=list)  # connector: traffic-light stop line fids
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


@dataclass
class Junction:
    """A signalised intersection."""

    index: int
    fid: int  # intersection fid
    centre: np.ndarray  # [2]
    arms: List[int]  # arm directions present
    polygon: np.ndarray
    incoming: Dict[int, int] = field(default_factory=dict)  # arm -> incoming roadblock fid
    outgoing: Dict[int, int] = field(default_factory=dict)  # arm -> outgoing roadblock fid


@dataclass
class Crosswalk:
    """A crosswalk; mid-block ones are where pedestrians cross (vehicles yield)."""

    fid: int
    polygon: np.ndarray
    midblock: bool
    centre: np.ndarray  # [2] on the road centre line
    across: np.ndarray  # [2] unit vector across the road (the walking direction)


@dataclass
class Area:
    """A plain polygon object (stop line, walkway, car park, road segment, generic drivable area)."""

    fid: int
    polygon: np.ndarray
    attrs: Dict[str, object] = field(default_factory=dict)


class Town:
    """The road network of the synthetic town (see the module docstring)."""

    def __init__(self, config: TownConfig = TownConfig()):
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
        self._build()

    # ------------------------------------------------------------------ placement
    def to_global(self, xy: np.ndarray) -> np.ndarray:
        """Local [..., 2] → UTM [..., 2]."""
        c, s = np.cos(self.config.rotation), np.sin(self.config.rotation)
        xy = np.asarray(xy, dtype=np.float64)
        x = c * xy[..., 0] - s * xy[..., 1] + self.config.origin[0]
        y = s * xy[..., 0] + c * xy[..., 1] + self.config.origin[1]
        return np.stack([x, y], axis=-1)

    def rotate(self, v: np.ndarray) -> np.ndarray:
        """Rotate local vectors [..., 2] (velocities) into the UTM frame."""
        c, s = np.cos(self.config.rotation), np.sin(self.config.rotation)
        v = np.asarray(v, dtype=np.float64)
        return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)

    def heading_to_global(self, h: np.ndarray) -> np.ndarray:
        """Local heading → UTM heading, wrapped to (−π, π]."""
        g = np.asarray(h) + self.config.rotation
        return np.arctan2(np.sin(g), np.cos(g))

    # ------------------------------------------------------------------ queries
    def drivable_area(self) -> shapely.Geometry:
        """Union of road segments, intersections, car parks and generic drivable areas (local frame)."""
        polys = [a.polygon for a in self.road_segments + self.carparks + self.generic_areas]
        polys += [j.polygon for j in self.junctions]
        return shapely.unary_union([shapely.Polygon(p) for p in polys])

    def entry_lanes(self) -> List[int]:
        """Lanes starting at the map edge (where traffic enters the town)."""
        return [rb.lanes[i] for rb in self.roadblocks.values()
                if not rb.is_connector and rb.start_junction < 0 for i in range(LANES_PER_DIRECTION)]

    def plain_lanes(self) -> List[LaneSeg]:
        return [lane for lane in self.lanes.values() if not lane.is_connector]

    def connectors(self) -> List[LaneSeg]:
        return [lane for lane in self.lanes.values() if lane.is_connector]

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
        cfg = self.config
        b, h, st = cfg.block, cfg.junction_half, cfg.stub
        centres = {"I1": (0.0, 0.0), "I2": (b, 0.0), "I3": (0.0, b), "I4": (b, b), "T": (2 * b, 0.0)}
        arms = {"I1": [0, 1, 2, 3], "I2": [0, 1, 2, 3], "I3": [0, 1, 2, 3], "I4": [0, 1, 2, 3], "T": [1, 2, 3]}
        jidx: Dict[str, int] = {}
        for name, c in centres.items():
            centre = np.array(c)
            sq = np.array([[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]]) + centre
            j = Junction(len(self.junctions), self._fid(), centre, arms[name], sq)
            jidx[name] = j.index
            self.junctions.append(j)

        def arm_point(name: str, arm: int) -> np.ndarray:
            return np.array(centres[name]) + h * ARM_VECTORS[arm]

        E, N, W, S = 0, 1, 2, 3
        # (start, end, speed limit, curved); a start/end is (junction, arm) or a plain point (map edge).
        edges = [
            (("I1", E), ("I2", W), 13.4, False),
            (("I3", E), ("I4", W), 11.2, False),
            (("I1", N), ("I3", S), 13.4, False),
            (("I2", N), ("I4", S), 11.2, False),
            (("I2", E), ("T", W), 15.6, False),
            (("I4", E), ("T", N), 11.2, True),
            ((-h - st, 0.0), ("I1", W), 17.9, False),
            ((0.0, -h - st), ("I1", S), 15.6, False),
            ((b, -h - st), ("I2", S), 13.4, False),
            ((-h - st, b), ("I3", W), 15.6, False),
            ((0.0, b + h + st), ("I3", N), 17.9, False),
            ((b, b + h + st), ("I4", N), 13.4, False),
            ((2 * b, -h - st), ("T", S), 17.9, False),
        ]
        edge_centrelines = []
        for start, end, limit, curved in edges:
            p0 = arm_point(*start) if isinstance(start[0], str) else np.array(start)
            p1 = arm_point(*end)
            if curved:
                h0 = np.arctan2(*ARM_VECTORS[start[1]][::-1])
                h1 = np.arctan2(*(-ARM_VECTORS[end[1]])[::-1])
                centre = geo.smooth_connection(p0, h0, p1, h1, step=1.0)
            else:
                centre = geo.resample(np.stack([p0, p1]), 1.0)
            edge_centrelines.append(centre)
            fwd = self._roadblock_along(centre, limit)
            bwd = self._roadblock_along(centre[::-1].copy(), limit)
            if isinstance(start[0], str):
                j = self.junctions[jidx[start[0]]]
                self.roadblocks[fwd].start_junction = j.index
                self.roadblocks[bwd].end_junction = j.index
                j.outgoing[start[1]] = fwd
                j.incoming[start[1]] = bwd
            jend = self.junctions[jidx[end[0]]]
            self.roadblocks[fwd].end_junction = jend.index
            self.roadblocks[bwd].start_junction = jend.index
            jend.incoming[end[1]] = fwd
            jend.outgoing[end[1]] = bwd
            seg = np.concatenate([geo.offset(centre, ROAD_HALF_WIDTH), geo.offset(centre, -ROAD_HALF_WIDTH)[::-1],
                                  geo.offset(centre, ROAD_HALF_WIDTH)[:1]])
            self.road_segments.append(Area(self._fid(), seg, {"lane_group_fids": f"{fwd},{bwd}"}))
            for side in (1.0, -1.0):
                inner = geo.offset(centre, side * (ROAD_HALF_WIDTH + 0.5))
                outer = geo.offset(centre, side * (ROAD_HALF_WIDTH + 3.5))
                self.walkways.append(Area(self._fid(), np.concatenate([inner, outer[::-1], inner[:1]])))

        self.edge_centrelines = edge_centrelines  # road centre lines, one per two-way road
        for j in self.junctions:
            self._build_junction(j)
            # Paved corners between neighbouring arms (generic drivable areas): room for a tracked vehicle that
            # cuts a right turn a little, like the kerb radius of a real junction.
            for a in j.arms:
                if (a + 1) % 4 in j.arms:
                    diag = ARM_VECTORS[a] + ARM_VECTORS[(a + 1) % 4]
                    p0, p1 = j.centre + ROAD_HALF_WIDTH * diag, j.centre + (h + 14.0) * diag
                    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
                    self.generic_areas.append(Area(self._fid(), np.array(
                        [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]])))

        # Mid-block crosswalks: (edge index, fraction along it).
        for e, frac in [(0, 0.5), (1, 0.4), (2, 0.45), (3, 0.6), (4, 0.4), (6, 0.55), (8, 0.5), (10, 0.5), (11, 0.45)]:
            centre = edge_centrelines[e]
            s = geo.arc_length(centre)
            k = int(np.searchsorted(s, frac * s[-1]))
            p, hd = centre[k], geo.headings(centre)[k]
            along = np.array([np.cos(hd), np.sin(hd)])
            across = np.array([-along[1], along[0]])
            w = ROAD_HALF_WIDTH + 0.5
            poly = np.stack([p - 2 * along - w * across, p + 2 * along - w * across, p + 2 * along + w * across,
                             p - 2 * along + w * across, p - 2 * along - w * across])
            self.crosswalks.append(Crosswalk(self._fid(), poly, True, p, across))
            for sign in (1.0, -1.0):  # pedestrian-crossing stop polygons in front of it, both directions
                q = p - sign * 3.5 * along
                side = -sign * across  # lanes of the direction `sign * along` lie on its right
                poly_s = np.stack([q - sign * 0.5 * along, q + sign * 0.5 * along,
                                   q + sign * 0.5 * along + ROAD_HALF_WIDTH * side,
                                   q - sign * 0.5 * along + ROAD_HALF_WIDTH * side, q - sign * 0.5 * along])
                self.stop_lines.append(Area(self._fid(), poly_s, {"stop_polygon_type_fid": STOP_PED_CROSSING,
                                                                   "lane_connector_fids": ""}))

        # Car park south of the I1-I2 road, with a generic drivable driveway to the road.
        x0, x1, y0, y1 = 0.25 * b, 0.75 * b, -ROAD_HALF_WIDTH - 52.0, -ROAD_HALF_WIDTH - 4.0
        self.carparks.append(Area(self._fid(), np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]),
                                  {"heading": 0.0}))
        xm = 0.5 * (x0 + x1) + 20.0
        self.generic_areas.append(Area(self._fid(), np.array([[xm - 4, y1], [xm + 4, y1], [xm + 4, -ROAD_HALF_WIDTH],
                                                              [xm - 4, -ROAD_HALF_WIDTH], [xm - 4, y1]])))
        self.carpark_box = (x0, x1, y0, y1)

    def _roadblock_along(self, centre: np.ndarray, limit: float) -> int:
        """A lane group of two lanes on the right of the directed centre line; returns its fid."""
        rb_fid = self._fid()
        bnd = [self._boundary(geo.offset(centre, -LANE_WIDTH * k)) for k in range(LANES_PER_DIRECTION + 1)]
        lane_fids = []
        for i in range(LANES_PER_DIRECTION):
            fid = self._fid()
            cl = geo.offset(centre, -LANE_WIDTH * (i + 0.5))
            poly = geo.polygon_from_boundaries(self.boundaries[bnd[i]], self.boundaries[bnd[i + 1]])
            self.lanes[fid] = LaneSeg(fid, False, rb_fid, cl, bnd[i], bnd[i + 1], limit, self._fid(), lane_index=i,
                                      polygon=poly)
            lane_fids.append(fid)
        poly = geo.polygon_from_boundaries(self.boundaries[bnd[0]], self.boundaries[bnd[-1]])
        self.roadblocks[rb_fid] = Roadblock(rb_fid, False, lane_fids, poly)
        return rb_fid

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
                rb_out = self.roadblocks[j.outgoing[b]]
                pairs = {"straight": [(0, 0), (1, 1)], "left": [(0, 0)], "right": [(1, 1)]}[turn]
                rbc_fid = self._fid()
                rbc_lanes = []
                for i_in, i_out in pairs:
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
                                  approach_arm=a, stop_lines=[stop_fid], polygon_fid=self._fid(), polygon=poly)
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
            # Traffic-light stop line straddling the start of the approach's connectors.
            lane0 = self.lanes[rb_in.lanes[0]]
            end, hd = lane0.centerline[-1], geo.headings(lane0.centerline)[-1]
            along = np.array([np.cos(hd), np.sin(hd)])
            right = np.array([along[1], -along[0]])
            base = end - (LANE_WIDTH / 2) * right  # on the centre line
            poly = np.stack([base - 1.5 * along, base + 0.5 * along, base + 0.5 * along + ROAD_HALF_WIDTH * right,
                             base - 1.5 * along + ROAD_HALF_WIDTH * right, base - 1.5 * along])
            self.stop_lines.append(Area(stop_fid, poly, {"stop_polygon_type_fid": STOP_TRAFFIC_LIGHT,
                                                         "lane_connector_fids": ",".join(map(str, conn_fids))}))
            # Crosswalk across the arm, inside the intersection square.
            u = ARM_VECTORS[a]
            v = np.array([-u[1], u[0]])
            c0, c1 = j.centre + (h - 4.5) * u, j.centre + (h - 0.5) * u
            w = ROAD_HALF_WIDTH + 0.5
            poly = np.stack([c0 - w * v, c1 - w * v, c1 + w * v, c0 + w * v, c0 - w * v])
            self.crosswalks.append(Crosswalk(self._fid(), poly, False, 0.5 * (c0 + c1), v))
