"""Paths through the town: lane sequences (routes) turned into arc-length parametrised polylines.

A path is a sequence of lanes and lane connectors; two consecutive lanes of the same roadblock mean a lane change,
drawn as a quintic lateral blend (smoothstep) between the two lane centre lines. Each path carries, per point, the
map segment it is on, whether it is inside a lane change, and the speed a driver would allow there
(speed limit, lateral acceleration and yaw-rate limits of the curvature).

`PathBank` concatenates many paths into one global arc-length axis, so that poses of all vehicles are one
`np.interp` call per quantity (vectorised over vehicles).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.data.synthetic import geometry as geo
from rapid_planner.data.synthetic.town import Town

TURN_WEIGHTS = {"straight": 0.4, "left": 0.3, "right": 0.3}


@dataclass
class Path:
    """One vehicle's path (local frame)."""

    points: np.ndarray  # [P, 2]
    s: np.ndarray  # [P] cumulative arc length (m)
    heading: np.ndarray  # [P] unwrapped heading (rad)
    curvature: np.ndarray  # [P] signed curvature (1/m)
    segment: np.ndarray  # [P] int, fid of the lane / connector the point belongs to
    changing: np.ndarray  # [P] bool, inside a lane-change blend
    v_allow: np.ndarray  # [P] allowed speed (m/s)
    lights: List[Tuple[float, int]]  # (path s of a signalised connector's start, connector fid)
    sequence: List[int]  # lane / connector fids in driving order (a lane change lists both lanes)

    @property
    def length(self) -> float:
        return float(self.s[-1])


def lane_point(town: Town, fid: int, s: float) -> np.ndarray:
    cl = town.lanes[fid].centerline
    cs = geo.arc_length(cl)
    return np.stack([np.interp(s, cs, cl[:, 0]), np.interp(s, cs, cl[:, 1])], axis=-1)


def build_path(town: Town, sequence: Sequence[int], start_s: float, changes: Sequence[Tuple[float, float]],
               lat_acc_max: float = 2.0, yaw_rate_max: float = 0.6, lat_jerk_max: float = 4.0) -> Path:
    """Path along `sequence` starting `start_s` metres into its first lane.

    The allowed speed at each point keeps the lateral acceleration v²κ ≤ `lat_acc_max`, the yaw rate vκ ≤
    `yaw_rate_max` and the lateral jerk at constant speed v³|dκ/ds| ≤ `lat_jerk_max` (where a curve starts without a
    transition the curvature steps, and only a lower speed keeps the onset comfortable).

    `changes[k] = (s1, blend_length)` gives, for the k-th lane change in the sequence (in order), where it starts on
    the departing lane and over how many metres it blends into the target lane.
    """
    pts: List[np.ndarray] = []
    seg: List[np.ndarray] = []
    chg: List[np.ndarray] = []
    change_iter = iter(changes)
    i = 0
    s_in = start_s  # where we enter the current element (its own arc length)
    while i < len(sequence):
        fid = sequence[i]
        lane = town.lanes[fid]
        cl = lane.centerline
        cs = geo.arc_length(cl)
        nxt = sequence[i + 1] if i + 1 < len(sequence) else None
        if nxt is not None and not lane.is_connector and not town.lanes[nxt].is_connector:
            # Lane change from `fid` to the neighbour `nxt` in the same roadblock.
            target = town.lanes[nxt]
            tl = geo.arc_length(target.centerline)[-1]
            s1, lb = next(change_iter)
            keep = (cs >= s_in) & (cs < s1)
            pts.append(cl[keep]); seg.append(np.full(keep.sum(), fid)); chg.append(np.zeros(keep.sum(), bool))
            u = np.linspace(0.0, 1.0, max(8, int(lb / 0.5)))
            sa = s1 + u * lb
            sb = sa * tl / cs[-1]
            w = geo.smoothstep5(u)[:, None]
            blend = (1 - w) * lane_point(town, fid, sa) + w * lane_point(town, nxt, sb)
            pts.append(blend)
            seg.append(np.where(u < 0.5, fid, nxt)); chg.append(np.ones(len(u), bool))
            s_in = float(sb[-1]) + 1e-9
            i += 1
            continue
        keep = cs >= s_in - 1e-9
        pts.append(cl[keep]); seg.append(np.full(keep.sum(), fid)); chg.append(np.zeros(keep.sum(), bool))
        s_in = 0.0
        i += 1
    p = np.concatenate(pts)
    sg = np.concatenate(seg)
    ch = np.concatenate(chg)
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], d > 0.05])  # drop duplicated join points
    p, sg, ch = p[keep], sg[keep], ch[keep]
    s = geo.arc_length(p)
    hd = geo.headings(p)
    kappa = np.gradient(hd, s)
    # Light smoothing of the curvature (joins of differently sampled polylines).
    kappa = np.convolve(np.pad(kappa, 2, mode="edge"), np.ones(5) / 5, mode="valid")
    limit = np.array([town.lanes[int(f)].speed_limit for f in sg])
    ak = np.maximum(np.abs(kappa), 1e-6)
    dk = np.maximum(np.abs(np.gradient(kappa, s)), 1e-9)
    v_allow = np.minimum.reduce([limit, np.sqrt(lat_acc_max / ak), yaw_rate_max / ak, np.cbrt(lat_jerk_max / dk)])
    lights = []
    seen = set()
    for k, f in enumerate(sg):
        f = int(f)
        lane = town.lanes[f]
        if lane.is_connector and lane.stop_lines and f not in seen:
            seen.add(f)
            lights.append((float(s[k]), f))
    return Path(p, s, hd, kappa, sg, ch, v_allow, lights, list(sequence))


def speed_cap(path: Path, decel: float) -> np.ndarray:
    """Highest speed at each point from which every later `v_allow` is reachable braking at `decel` (m/s²).

    cap(s)² = min_{s' ≥ s} (v_allow(s')² + 2·decel·(s' − s)), a reverse cumulative minimum.
    """
    q = path.v_allow ** 2 + 2 * decel * path.s
    m = np.minimum.accumulate(q[::-1])[::-1]
    return np.sqrt(np.maximum(m - 2 * decel * path.s, 0.0))


def random_walk(town: Town, rng: np.random.Generator, start_lane: int, min_length: float, max_length: float,
                avoid_exits_until: float = 0.0) -> List[int]:
    """Lanes and connectors from `start_lane` choosing turns at random (no lane changes), ending at a map exit or
    once longer than `max_length`. Exits are avoided while the path is shorter than `avoid_exits_until`."""
    seq = [start_lane]
    length = town.lanes[start_lane].length
    while length < max_length:
        lane = town.lanes[seq[-1]]
        options = [c for c in lane.successors]
        if not options:
            break
        if length < avoid_exits_until:
            inner = [c for c in options if town.lanes[town.lanes[c].entry_lane].successors]
            options = inner or options
        w = np.array([TURN_WEIGHTS[town.lanes[c].turn] for c in options])
        c = options[int(rng.choice(len(options), p=w / w.sum()))]
        seq += [c, town.lanes[c].entry_lane]
        length += town.lanes[c].length + town.lanes[town.lanes[c].entry_lane].length
        if length >= min_length and not town.lanes[seq[-1]].successors:
            break
    return seq


def roadblock_walk(town: Town, rng: np.random.Generator, start_rb: int, min_length: float
                   ) -> Tuple[List[int], List[str]]:
    """Roadblocks from `start_rb` choosing among the turns any of its lanes allows (so routes need lane changes),
    avoiding map exits until `min_length` metres; returns (roadblocks, turn taken at the end of each, '' last)."""
    rbs, turns = [start_rb], []
    length = town.lanes[town.roadblocks[start_rb].lanes[0]].length
    while True:
        rb = town.roadblocks[rbs[-1]]
        options = {}
        for lane_fid in rb.lanes:
            for c in town.lanes[lane_fid].successors:
                conn = town.lanes[c]
                options.setdefault((conn.turn, town.lanes[conn.entry_lane].roadblock), conn)
        if not options:
            break
        keys = sorted(options)
        if length < min_length:
            inner = [k for k in keys if town.roadblocks[k[1]].end_junction >= 0]
            keys = inner or keys
        elif length > min_length + 400.0:
            break
        w = np.array([TURN_WEIGHTS[k[0]] for k in keys])
        turn, nxt = keys[int(rng.choice(len(keys), p=w / w.sum()))]
        turns.append(turn)
        rbs.append(nxt)
        length += options[(turn, nxt)].length + town.lanes[town.roadblocks[nxt].lanes[0]].length
        if length >= min_length and town.roadblocks[nxt].end_junction < 0:
            break
    return rbs, turns + [""]


def _lanes_for(town: Town, rb_fid: int, turn: str, next_rb: int) -> List[int]:
    """Lane indices of roadblock `rb_fid` from which connectors of `turn` lead into `next_rb` (all lanes at the
    route's end)."""
    rb = town.roadblocks[rb_fid]
    if not turn:
        return list(range(len(rb.lanes)))
    return [i for i, f in enumerate(rb.lanes) if any(
        town.lanes[c].turn == turn and town.lanes[town.lanes[c].entry_lane].roadblock == next_rb
        for c in town.lanes[f].successors)]


def _change_start(town: Town, rng: np.random.Generator, fid: int, lo: float, hi: float, span: float,
                  max_curvature: float) -> Optional[float]:
    """A random start in [lo, hi] on lane `fid` for lane changes covering `span` metres where the lane bends less
    than `max_curvature` (1/m): a lane change blended over a tight curve would jerk. None when there is none."""
    if hi <= lo:
        return None
    cl = town.lanes[fid].centerline
    s, kappa = geo.arc_length(cl), np.abs(geo.curvature(cl))
    if kappa.max() < max_curvature:  # a straight lane: anywhere
        return float(rng.uniform(lo, hi))
    bends = s[kappa >= max_curvature]
    cand = np.arange(lo, hi, 1.0)
    ok = cand[[not np.any((bends >= c - 5.0) & (bends <= c + span + 5.0)) for c in cand]]
    return float(ok[int(rng.integers(len(ok)))]) if len(ok) else None


def route_with_lane_changes(town: Town, rng: np.random.Generator, start_lane: int, start_s: float,
                            min_length: float, optional_change_p: float = 0.5,
                            blend_time_s: float = 3.6, change_max_curvature: float = 0.004
                            ) -> Tuple[List[int], float, List[Tuple[float, float]]]:
    """An expert route: a random roadblock walk, then the lanes each turn needs (left turns from the leftmost lane,
    right turns from the rightmost: whichever lanes have the connector), reached by lane changes to the neighbour
    lane one at a time where the lane bends little, and some discretionary changes to a legal neighbour on
    straight-on stretches.

    Returns (sequence, start_s, changes) for `build_path`.
    """
    rbs, turns = roadblock_walk(town, rng, town.lanes[start_lane].roadblock, min_length)
    seq: List[int] = []
    changes: List[Tuple[float, float]] = []
    cur = town.lanes[start_lane].lane_index
    s_entry = start_s
    gap = 15.0  # straight driving between two consecutive lane changes (m)
    for k, (rb_fid, turn) in enumerate(zip(rbs, turns)):
        rb = town.roadblocks[rb_fid]
        legal = _lanes_for(town, rb_fid, turn, rbs[k + 1] if turn else -1)
        if not legal:  # cannot happen in a consistent town: the walk only takes movements some lane allows
            break
        need = min(legal, key=lambda i: (abs(i - cur), i))
        if need == cur and turn == "straight" and rng.random() < optional_change_p:
            near = [i for i in (cur - 1, cur + 1) if i in legal]
            if near:
                need = near[int(rng.integers(len(near)))]
        length = town.lanes[rb.lanes[cur]].length
        limit = town.lanes[rb.lanes[cur]].speed_limit
        lb = max(35.0, blend_time_s * limit)
        steps = abs(need - cur)
        lo, hi = s_entry + 10.0, length - steps * lb - (steps - 1) * gap - 35.0
        if need != cur:
            s1 = _change_start(town, rng, rb.lanes[cur], lo, hi, steps * (lb + gap), change_max_curvature)
            if s1 is not None:
                direction = 1 if need > cur else -1
                seq.append(rb.lanes[cur])
                for i in range(cur, need, direction):
                    changes.append((s1, lb))
                    seq.append(rb.lanes[i + direction])
                    ratio = town.lanes[rb.lanes[i + direction]].length / town.lanes[rb.lanes[i]].length
                    s1 = (s1 + lb) * ratio + gap  # on the lane just reached
            elif k == 0:  # no room on the first roadblock: start on the lane the turn needs
                seq += [rb.lanes[need]]
            else:  # no room for the change: keep the lane (the turn below is then not possible: route ends)
                need = cur
                seq += [rb.lanes[cur]]
            cur = need
        else:
            seq += [rb.lanes[cur]]
        if turn:
            lane = town.lanes[rb.lanes[cur]]
            conns = [c for c in lane.successors if town.lanes[c].turn == turn
                     and town.lanes[town.lanes[c].entry_lane].roadblock == rbs[k + 1]]
            if not conns:  # cannot make this turn from the current lane: stop the route here
                break
            c = conns[int(rng.integers(len(conns)))] if len(conns) > 1 else conns[0]
            seq.append(c)
            cur = town.lanes[town.lanes[c].entry_lane].lane_index
        s_entry = 0.0
    return seq, start_s, changes


class PathBank:
    """All paths of a simulation on one global arc-length axis (vectorised pose lookup)."""

    GAP = 20.0  # metres between consecutive paths on the global axis

    def __init__(self, paths: List[Path], caps: List[np.ndarray]):
        self.paths = paths
        offsets = []
        gs, xs, ys, hs, ks, vs, cs, sg, ch = [], [], [], [], [], [], [], [], []
        g = 0.0
        for p, cap in zip(paths, caps):
            offsets.append(g)
            gs.append(p.s + g); xs.append(p.points[:, 0]); ys.append(p.points[:, 1]); hs.append(p.heading)
            ks.append(p.curvature); vs.append(p.v_allow); cs.append(cap); sg.append(p.segment); ch.append(p.changing)
            g += p.length + self.GAP
        self.offset = np.array(offsets)
        self.length = np.array([p.length for p in paths])
        self.gs = np.concatenate(gs)
        self.x, self.y, self.h = np.concatenate(xs), np.concatenate(ys), np.concatenate(hs)
        self.k, self.v_allow, self.cap = np.concatenate(ks), np.concatenate(vs), np.concatenate(cs)
        self.segment, self.changing = np.concatenate(sg), np.concatenate(ch)

    def _g(self, path_idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length[path_idx][..., None] if np.ndim(s) > np.ndim(path_idx) else
                    self.length[path_idx])
        return (self.offset[path_idx][..., None] if np.ndim(s) > np.ndim(path_idx) else self.offset[path_idx]) + s

    def pose(self, path_idx: np.ndarray, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, heading at arc length s (shapes of s; path_idx broadcasts on the leading axes)."""
        g = self._g(path_idx, s)
        return np.interp(g, self.gs, self.x), np.interp(g, self.gs, self.y), np.interp(g, self.gs, self.h)

    def field(self, name: str, path_idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Linear interpolation of a per-point float field ('k', 'cap', 'v_allow')."""
        return np.interp(self._g(path_idx, s), self.gs, getattr(self, name))

    def label(self, name: str, path_idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Per-point label ('segment', 'changing') of the point at or before arc length s."""
        idx = np.searchsorted(self.gs, self._g(path_idx, s), side="right") - 1
        return getattr(self, name)[np.clip(idx, 0, len(self.gs) - 1)]
