"""Traffic in the synthetic town at 20 Hz: expert egos, vehicles, cyclists, pedestrians, parked cars, static objects.

Every vehicle (egos included) drives along a precomputed path (`paths.py`) with an IDM-style longitudinal law
(Treiber et al.: a = a_max·[1 − (v/v0)⁴ − (s*/gap)²], s* = s0 + v·T + v·Δv / (2√(a_max·b))), taking the most
restrictive of: the first obstacle found on its path ahead (any vehicle, cyclist, pedestrian or static object whose
box reaches the path), the stop line of a red (or stoppable yellow) traffic light, and — for egos — the end of the
route. v0 comes from the path's speed cap (speed limit and curvature, braked for in advance). Egos are comfort
limited (acceleration bounds and a jerk limit); near standstill every vehicle brakes proportionally to its speed so
that it stops without a jerk spike.

Traffic lights: each junction gives its approaches green in turn (green, yellow, all-red), with a random offset;
with `permissive_left` opposite approaches share their green, so left turns are unprotected: a left-turning vehicle
waits at the stop line while an oncoming vehicle (one going straight or right from the opposite approach) would
reach the junction sooner than the driver's accepted gap, or is inside it.

Lane changes (experts' routes) are blends fixed in advance, so a driver changes lanes only into a gap: before its
box would leave its lane (the hold point) and until its centre is more in the target lane than in its own, it
checks every vehicle whose box reaches into the target lane (or that has just been granted a change into it), and
waits at the hold point while one is beside it, ahead closer than its standstill gap, or behind closer than that
follower's standstill gap plus `change_gap_s` of its speed and `change_closing_s` of its closing speed. Once past,
the followers on the target lane see it on their path and let it in.

Drivers differ (`DriverStyle`, drawn per vehicle from ranges scaled by `TrafficConfig.variety`): desired speed, time
headway, standstill gap, acceleration, braking, accepted gap at unprotected turns, the braking they accept to stop
at a yellow light, the room they leave pedestrians and how readily experts make optional lane changes; pedestrians
differ in when they accept a gap to cross. Styles come from a stream of their own (spawned from the simulation's
generator), so the same world can be driven by other drivers, and `variety = 0` gives every driver the nominal
style. Ego comfort limits (`ego_accel`, `ego_jerk`) stay hard bounds whatever the style.
Pedestrians cross at mid-block crosswalks once approaching vehicles can stop comfortably (vehicles then yield to
them because they are on their path); others walk along walkways. Vehicles enter at the map edges and leave there.
Several egos drive in one simulation; each ego's log records the others as vehicles.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from rapid_planner.data.synthetic import geometry as geo
from rapid_planner.data.synthetic.paths import Path, PathBank, build_path, random_walk, route_with_lane_changes, \
    speed_cap
from rapid_planner.data.synthetic.town import LANE_WIDTH, Town
from rapid_planner.geometry.boxes import box_corners
from rapid_planner.timing import LOG_DT_S

# Ego vehicle (nuPlan Pacifica): the ego pose is the rear axle.
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 5.176, 2.297, 1.777
EGO_REAR_TO_CENTER = 1.461
EGO_REAR_TO_FRONT = 4.049

# Object categories (nuPlan global names) by code.
CATEGORIES = ["vehicle", "bicycle", "pedestrian", "traffic_cone", "barrier", "czone_sign", "generic_object"]
VEHICLE, BICYCLE, PEDESTRIAN, CONE, BARRIER, CZONE, GENERIC = range(7)

GREEN, YELLOW, RED = 0, 1, 2  # TrafficLightStatusType values

# Why an ego brakes (the binding term of its IDM law).
FREE, FOLLOW, YIELD_PED, LIGHT, ROUTE_END, YIELD_CHANGE = range(6)


@dataclass
class TrafficConfig:
    """Traffic of one simulation."""

    dt: float = LOG_DT_S  # step (s), the 20 Hz of nuPlan logs
    warmup_s: float = 8.0  # simulated before recording starts (s)
    duration_s: float = 85.0  # recorded (s)
    num_egos: int = 8  # expert egos driving at once (one log each)
    lane_gap_m: float = 60.0  # mean initial gap between vehicles on a lane (m)
    entry_interval_s: float = 10.0  # mean time between vehicles entering on each entry lane (s)
    bicycle_p: float = 0.07  # share of right-lane entries that are cyclists
    crossing_interval_s: float = 7.0  # mean time between pedestrians arriving at a mid-block crosswalk (s)
    walkers: int = 16  # pedestrians walking along walkways
    parked: int = 16  # parked vehicles in the car park
    green_s: float = 7.0  # green time per approach (s)
    yellow_s: float = 3.0  # yellow time (s)
    all_red_s: float = 1.5  # all-red clearance after each approach (s)
    lookahead_m: float = 50.0  # obstacle search distance along the path (m)
    lookahead_step_m: float = 3.5  # spacing of the path samples used for the search (m)
    ego_accel: Tuple[float, float] = (-3.6, 1.6)  # ego acceleration bounds (m/s²)
    ego_jerk: float = 3.0  # ego jerk limit (m/s³)
    agent_accel: Tuple[float, float] = (-7.0, 2.5)  # other vehicles' acceleration bounds (m/s²)
    lat_acc_max: float = 2.0  # lateral acceleration drivers allow in curves (m/s²)
    variety: float = 1.0  # scale of the driver-style spread (0: every driver has the nominal style)
    style_spread: "StyleSpread" = field(default_factory=lambda: StyleSpread())  # relative range of each style field
    style_correlation: float = 0.6  # share of each style field driven by one common assertiveness (0..1)
    permissive_left: bool = False  # opposite approaches share green: left turns yield to oncoming traffic
    change_gap_s: float = 1.0  # lane changes leave a follower on the target lane this time gap at its speed (s)
    change_closing_s: float = 2.5  # and this much more gap per m/s it closes in on the changing vehicle (s)


@dataclass
class StyleSpread:
    """Half-width of each style field's range, relative to its nominal value, at `variety = 1`."""

    speed: float = 0.06  # desired-speed factor
    headway: float = 0.3  # time headway
    min_gap: float = 0.3  # standstill gap
    accel: float = 0.25  # comfortable acceleration
    brake: float = 0.25  # comfortable braking
    gap_accept: float = 0.3  # accepted gap at unprotected turns
    yellow: float = 0.3  # braking accepted to stop at yellow
    ped_margin: float = 0.5  # extra standstill room before pedestrians
    lane_change: float = 0.8  # probability of an optional lane change (experts)
    ped_crossing: float = 0.3  # a pedestrian's assumed vehicle braking and wanted time gap before crossing


@dataclass
class DriverStyle:
    """How one driver drives (the IDM parameters of the module docstring and the decisions around them)."""

    speed_factor: float = 1.0  # multiplies the driver's desired fraction of the speed cap (experts stay ≤ 0.99)
    headway_s: float = 1.5  # IDM time headway T (s)
    min_gap_m: float = 2.5  # IDM standstill gap s0 (m)
    accel: float = 1.2  # IDM comfortable acceleration a (m/s²), clipped by the vehicle's bounds
    brake: float = 1.8  # IDM comfortable braking b (m/s²)
    gap_accept_s: float = 6.0  # oncoming time-to-arrival below which it yields at an unprotected left turn (s)
    yellow_decel: float = 2.5  # braking it accepts to stop at a yellow light; it goes when stopping needs more (m/s²)
    ped_margin_m: float = 2.0  # extra standstill distance before a pedestrian (m)
    lane_change_p: float = 0.5  # probability of an optional lane change per straight roadblock (experts)


# A pedestrian crosses when every approaching vehicle could stop with this braking (m/s²) and this time gap (s).
PED_GAP_DECEL, PED_GAP_TIME = 2.0, 1.5

# Nominal styles (today's drivers) of egos, other cars and cyclists.
NOMINAL_STYLE = {"ego": DriverStyle(),
                 "car": DriverStyle(headway_s=1.3, min_gap_m=2.0, accel=1.5, brake=2.0),
                 "bike": DriverStyle(headway_s=1.3, min_gap_m=2.0, accel=0.9, brake=2.0)}
# Sign of each field for an assertive driver (faster, closer, quicker, accepting shorter gaps, going at yellow).
_ASSERTIVE = {"speed_factor": 1, "headway_s": -1, "min_gap_m": -1, "accel": 1, "brake": 1, "gap_accept_s": -1,
              "yellow_decel": -1, "ped_margin_m": -1, "lane_change_p": 1}
_SPREAD_FIELD = {"speed_factor": "speed", "headway_s": "headway", "min_gap_m": "min_gap", "accel": "accel",
                 "brake": "brake", "gap_accept_s": "gap_accept", "yellow_decel": "yellow", "ped_margin_m": "ped_margin",
                 "lane_change_p": "lane_change"}


def style_bounds(kind: str, cfg: "TrafficConfig") -> Dict[str, Tuple[float, float]]:
    """(low, high) of every style field for a driver of `kind` ("ego", "car", "bike") under `cfg`."""
    nominal = NOMINAL_STYLE[kind]
    out = {}
    for name, rel in _SPREAD_FIELD.items():
        v0, w = getattr(nominal, name), cfg.variety * getattr(cfg.style_spread, rel)
        out[name] = (v0 * (1 - w), v0 * (1 + w))
    out["lane_change_p"] = tuple(float(np.clip(b, 0.0, 1.0)) for b in out["lane_change_p"])
    return out


def draw_style(kind: str, cfg: "TrafficConfig", rng: np.random.Generator) -> DriverStyle:
    """A driver of `kind`: each field uniform in `style_bounds`, mixed with one common assertiveness so that fast
    drivers also tend to follow closer and accept shorter gaps (`style_correlation`). `variety = 0`: the nominal."""
    if cfg.variety == 0:
        return NOMINAL_STYLE[kind]
    rho = float(np.clip(cfg.style_correlation, 0.0, 1.0))
    z = rng.uniform(-1.0, 1.0)
    noise = rng.uniform(-1.0, 1.0, size=len(_ASSERTIVE))
    nominal = NOMINAL_STYLE[kind]
    values = {}
    for (name, sign), e in zip(_ASSERTIVE.items(), noise):
        u = rho * sign * z + (1 - rho) * e  # in [-1, 1]
        w = cfg.variety * getattr(cfg.style_spread, _SPREAD_FIELD[name])
        values[name] = getattr(nominal, name) * (1 + w * u)
    values["lane_change_p"] = float(np.clip(values["lane_change_p"], 0.0, 1.0))
    return DriverStyle(**values)


@dataclass
class SimRecord:
    """What a simulation recorded, per frame (local frame)."""

    times_s: np.ndarray  # [F] time of each frame since recording start
    ego: Dict[str, np.ndarray]  # name -> [E, F] arrays (see `TownSimulation._record_egos`)
    ego_paths: List[Path]  # the expert routes
    ego_vehicle: np.ndarray  # [E] vehicle index of each ego (its object id)
    objects: List[Dict[str, np.ndarray]]  # per frame: id, category, x, y, h, vx, vy, length, width, height
    lights: np.ndarray  # [F, C] int status of every signalised connector
    light_connectors: np.ndarray  # [C] connector fids


class TownSimulation:
    """One traffic simulation with `config.num_egos` experts (see the module docstring)."""

    def __init__(self, town: Town, config: TrafficConfig, rng: np.random.Generator,
                 style_rng: Optional[np.random.Generator] = None):
        """`rng` draws the world (routes, vehicles, pedestrians, lights); `style_rng` (default: spawned from `rng`,
        which leaves `rng`'s stream untouched) draws how every driver and pedestrian behaves in it."""
        self.town, self.cfg, self.rng = town, config, rng
        self.style_rng = rng.spawn(1)[0] if style_rng is None else style_rng
        self.styles: List[DriverStyle] = []  # per vehicle
        self.dt = config.dt
        self.n_warm = int(round(config.warmup_s / config.dt))
        self.n_rec = int(round(config.duration_s / config.dt))
        self._plan_lights()
        self._plan_vehicles()
        self._plan_pedestrians()
        self._plan_static()

    # ------------------------------------------------------------------ planning
    def _plan_lights(self) -> None:
        cfg = self.cfg
        conns = [c for c in self.town.connectors() if c.stop_lines]
        self.light_fids = np.array([c.fid for c in conns])
        self.light_col = {f: k for k, f in enumerate(self.light_fids)}
        slot = cfg.green_s + cfg.yellow_s + cfg.all_red_s
        self._slot = slot
        self._light_junction = np.array([c.junction for c in conns])
        j_arms = {j.index: j.arms for j in self.town.junctions}
        if cfg.permissive_left:  # one green slot per road axis: opposite approaches (arms a and a + 2) share it
            groups = {j: sorted({a % 2 for a in arms}) for j, arms in j_arms.items()}
            self._light_order = np.array([groups[c.junction].index(c.approach_arm % 2) for c in conns])
            self._light_cycle = np.array([len(groups[c.junction]) * slot for c in conns])
        else:
            self._light_order = np.array([j_arms[c.junction].index(c.approach_arm) for c in conns])
            self._light_cycle = np.array([len(j_arms[c.junction]) * slot for c in conns])
        offsets = self.rng.uniform(0, 4 * slot, size=len(self.town.junctions))
        self._light_offset = offsets[self._light_junction]

    def light_status(self, t: float) -> np.ndarray:
        """Status of every signalised connector at time t (s)."""
        phase = np.mod(t + self._light_offset, self._light_cycle)
        active = np.floor(phase / self._slot).astype(int)
        within = phase - active * self._slot
        st = np.full(len(self.light_fids), RED)
        mine = active == self._light_order
        st[mine & (within < self.cfg.green_s)] = GREEN
        st[mine & (within >= self.cfg.green_s) & (within < self.cfg.green_s + self.cfg.yellow_s)] = YELLOW
        return st

    def _plan_vehicles(self) -> None:
        town, rng, cfg = self.town, self.rng, self.cfg
        paths: List[Path] = []
        caps: List[np.ndarray] = []
        veh: List[dict] = []
        total_s = cfg.warmup_s + cfg.duration_s
        lanes = town.plain_lanes()
        occupied: Dict[int, List[float]] = {}
        # Egos first, on distinct roadblocks, away from junctions.
        order = rng.permutation(len(lanes))
        used_rb = set()
        self.ego_vehicle = []
        for k in order:
            if len(self.ego_vehicle) == cfg.num_egos:
                break
            lane = lanes[k]
            if lane.roadblock in used_rb or lane.length < 120 or not lane.successors:
                continue
            start_s = float(rng.uniform(10.0, lane.length - 90.0))
            need = total_s * 12.0
            style = draw_style("ego", cfg, self.style_rng)
            seq, s0, changes = route_with_lane_changes(town, rng, lane.fid, start_s, min_length=need,
                                                       optional_change_p=style.lane_change_p)
            path = build_path(town, seq, s0, changes, lat_acc_max=cfg.lat_acc_max)
            if path.length < need:
                continue
            used_rb.add(lane.roadblock)
            first_lane = seq[0]
            for f in town.lanes_of(first_lane):  # the ego's lane and the lanes it may change to
                occupied.setdefault(f, []).append(start_s)
            self.ego_vehicle.append(len(veh))
            paths.append(path); caps.append(speed_cap(path, 1.0))
            veh.append(dict(t=0.0, length=EGO_LENGTH, width=EGO_WIDTH, height=EGO_HEIGHT, cat=VEHICLE, ego=True,
                            desire=min(float(rng.uniform(0.93, 0.99)) * style.speed_factor, 0.99), v=0.5))
            self.styles.append(style)
        # Vehicles along every lane at the start.
        for lane in lanes:
            s = float(rng.uniform(0, cfg.lane_gap_m))
            while s < lane.length - 8.0:
                if all(abs(s - e) > 25.0 for e in occupied.get(lane.fid, [])):
                    self._add_agent(lane.fid, s, 0.0, paths, caps, veh, initial=True)
                s += 14.0 + float(rng.exponential(cfg.lane_gap_m - 14.0))
        # Entries at the map edge over time.
        for fid in town.entry_lanes():
            t = float(rng.exponential(cfg.entry_interval_s))
            while t < total_s:
                self._add_agent(fid, 0.5, t, paths, caps, veh, initial=False)
                t += 3.0 + float(rng.exponential(cfg.entry_interval_s))
        self.bank = PathBank(paths, caps)
        n = len(veh)
        self.nv = n
        self.v_path = np.arange(n)
        self.v_spawn_t = np.array([d["t"] for d in veh])
        self.v_len = np.array([d["length"] for d in veh])
        self.v_wid = np.array([d["width"] for d in veh])
        self.v_hgt = np.array([d["height"] for d in veh])
        self.v_cat = np.array([d["cat"] for d in veh])
        self.v_ego = np.array([d["ego"] for d in veh])
        self.v_desire = np.array([d["desire"] for d in veh])
        st = {name: np.array([getattr(x, name) for x in self.styles]) for name in _ASSERTIVE}
        self.v_center_off = np.where(self.v_ego, EGO_REAR_TO_CENTER, 0.0)
        self.v_front_off = np.where(self.v_ego, EGO_REAR_TO_FRONT, self.v_len / 2)
        start_s = np.array([float(p.s[0]) for p in paths])
        self.s = start_s.copy()
        self.v = np.array([d["v"] for d in veh]) * self.bank.field("cap", self.v_path, self.s)
        self.a = np.zeros(n)
        self.state = np.where(self.v_spawn_t <= 0.0, 1, 0)  # 0 pending, 1 active, 2 gone
        ml = max(1, max(len(p.lights) for p in paths))
        self.light_s = np.full((n, ml + 1), np.inf)
        self.light_c = np.zeros((n, ml + 1), dtype=int)
        for i, p in enumerate(paths):
            for k, (ls, f) in enumerate(p.lights):
                self.light_s[i, k] = ls
                self.light_c[i, k] = self.light_col[f]
        self.light_ptr = np.zeros(n, dtype=int)
        self.committed = np.full(n, -1)
        amin, amax = cfg.agent_accel
        emin, emax = cfg.ego_accel
        self.a_lo = np.where(self.v_ego, emin, amin)
        self.a_hi = np.where(self.v_ego, emax, amax)
        self.idm_a, self.idm_b, self.idm_T, self.idm_s0 = st["accel"], st["brake"], st["headway_s"], st["min_gap_m"]
        self.gap_accept, self.yellow_decel, self.ped_margin = st["gap_accept_s"], st["yellow_decel"], st["ped_margin_m"]
        self.ego_vehicle = np.array(self.ego_vehicle)
        self._plan_left_turns(paths)
        self._plan_lane_changes(paths)

    def _plan_left_turns(self, paths: List[Path]) -> None:
        """Lookup tables for unprotected left turns: per signalised connector column its junction, approach arm and
        whether it turns left; per segment fid the same for connectors (−1 junction: not a connector)."""
        conns = [self.town.lanes[int(f)] for f in self.light_fids]
        self._col_junction = np.array([c.junction for c in conns], dtype=int)
        self._col_arm = np.array([c.approach_arm for c in conns], dtype=int)
        self._col_left = np.array([c.turn == "left" for c in conns])
        top = max(self.town.lanes) + 1
        self._seg_junction = np.full(top, -1)
        self._seg_arm = np.zeros(top, dtype=int)
        self._seg_left = np.zeros(top, dtype=bool)
        for c in self.town.connectors():
            self._seg_junction[c.fid], self._seg_arm[c.fid], self._seg_left[c.fid] = c.junction, c.approach_arm, \
                c.turn == "left"
        self.left_committed = np.full(self.nv, -1)  # light pointer at which a left-turner decided to go
        self.left_wait_steps = np.zeros(self.nv, dtype=int)  # steps each vehicle waited for an oncoming gap

    def _yield_left(self, act, ptr, ls, st, lgap, v, stop, can_stop) -> np.ndarray:
        """[n] True where an active vehicle waits at the stop line of an unprotected (green) left turn because an
        oncoming vehicle (straight or right from the opposite approach) is inside the junction or would reach its
        stop line within the driver's accepted gap. A driver who can no longer stop comfortably commits to go."""
        has = np.isfinite(ls)
        col = np.where(has, self.light_c[act, ptr], 0)
        junction = np.where(has, self._col_junction[col], -1)
        # every vehicle's approach: the junction ahead of it (or the one it is inside: from when its front passes the
        # stop line, where its light pointer moves on, until its pose leaves the connector) and time to reach it
        seg = self.bank.label("segment", self.v_path[act], self.s[act]).astype(int)
        seg_front = self.bank.label("segment", self.v_path[act], self.s[act] + self.v_front_off[act]).astype(int)
        seg = np.where(self._seg_junction[seg_front] >= 0, seg_front, seg)
        inside = self._seg_junction[seg] >= 0
        oj = np.where(inside, self._seg_junction[seg], np.where(stop, -1, junction))
        oarm = np.where(inside, self._seg_arm[seg], self._col_arm[col])
        oleft = np.where(inside, self._seg_left[seg], self._col_left[col])
        tta = np.where(inside, 0.0, np.maximum(lgap, 0.0) / np.maximum(v, 0.5))
        n_j = len(self.town.junctions)
        earliest = np.full(n_j * 4, np.inf)
        m = (oj >= 0) & ~oleft
        np.minimum.at(earliest, oj[m] * 4 + oarm[m], tta[m])
        turner = has & self._col_left[col] & (st == GREEN) & ~inside & (lgap > -0.5)
        key = np.where(turner, junction * 4 + (self._col_arm[col] + 2) % 4, 0)
        oncoming = np.where(turner, earliest[key], np.inf)
        go = self.left_committed[act] == ptr
        wait = turner & ~go & (oncoming < self.gap_accept[act])
        decided = turner & ~go & ~wait & ~can_stop
        self.left_committed[act[decided]] = ptr[decided]
        self.left_wait_steps[act[wait & can_stop]] += 1
        return wait & can_stop

    def _plan_lane_changes(self, paths: List[Path]) -> None:
        """Per vehicle and lane change (in path order): the path s where its box would first reach into the target
        lane (`change_hold`), the s where its segment label turns to the target lane (`change_seen`, the blend's
        middle) and the target lane fid; the target lanes' centre lines (resampled) for the gap check."""
        self._lane_lines: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
        changes = []
        for i, p in enumerate(paths):
            ch = p.changing
            starts = np.nonzero(ch & ~np.concatenate([[False], ch[:-1]]))[0]
            mine = []
            for a in starts:
                b = a + int(np.argmin(ch[a:])) if not ch[a:].all() else len(ch)
                target = int(p.segment[b - 1])
                line, line_s = self._lane_line(target)
                h = p.heading[a:b]
                centre = p.points[a:b] + self.v_center_off[i] * np.stack([np.cos(h), np.sin(h)], -1)
                corners = box_corners(centre, h, self.v_len[i], self.v_wid[i])
                _, lat, _ = geo.frenet(corners, line, line_s)
                inside = np.abs(lat).min(axis=1) < LANE_WIDTH / 2
                hold = float(p.s[a + int(np.argmax(inside))]) if inside.any() else float(p.s[a])
                seen = float(p.s[a + int(np.argmax(p.segment[a:b] == target))])
                mine.append((max(hold - 0.5, float(p.s[a])), max(seen, hold), target))
            changes.append(mine)
        mc = max(1, max(len(c) for c in changes))
        self.change_hold = np.full((self.nv, mc + 1), np.inf)
        self.change_seen = np.full((self.nv, mc + 1), np.inf)
        self.change_target = np.full((self.nv, mc + 1), -1)
        for i, mine in enumerate(changes):
            for k, (hold, seen, target) in enumerate(mine):
                self.change_hold[i, k], self.change_seen[i, k], self.change_target[i, k] = hold, seen, target
        self.change_ptr = np.zeros(self.nv, dtype=int)  # the lane change each vehicle checks next
        self.change_wait_steps = np.zeros(self.nv, dtype=int)  # steps each vehicle waited for a gap to change

    def _lane_line(self, fid: int):
        """Centre line of lane `fid` resampled every metre and its arc length (cached)."""
        if fid not in self._lane_lines:
            line = geo.resample(self.town.lanes[fid].centerline, 1.0)
            self._lane_lines[fid] = (line, geo.arc_length(line))
        return self._lane_lines[fid]

    def _yield_lane_change(self, act, cx, cy, ch, v) -> Tuple[np.ndarray, np.ndarray]:
        """([n] bool, [n] distance to the hold point): True where an active vehicle waits at the hold point of its next lane change because the target lane
        has no gap for it (see the module docstring). Vehicles are checked one after another: one granted a change
        counts as on the target lane for the next."""
        s = self.s[act]
        for _ in range(2):
            ptr = self.change_ptr[act]
            passed = s >= self.change_seen[act, ptr]
            self.change_ptr[act[passed]] += 1
        ptr = self.change_ptr[act]
        hold = self.change_hold[act, ptr]
        reach = v ** 2 / 2.0 + 2.0 * v + 15.0  # from where it could still stop comfortably before the hold point
        wait = np.zeros(len(act), bool)
        granted = np.full(len(act), -1)  # target lane of each vehicle granted a change this step
        for k in np.nonzero(np.isfinite(hold) & (s > hold - reach))[0]:
            target = self.change_target[act[k], ptr[k]]
            line, line_s = self._lane_line(target)
            near = np.nonzero(np.hypot(cx - cx[k], cy - cy[k]) < 100.0)[0]
            near = near[near != k]
            lon, lat, th = geo.frenet(np.stack([cx[near], cy[near]], -1), line, line_s)
            lon_e = geo.frenet(np.array([cx[k], cy[k]]), line, line_s)[0]
            dh = ch[near] - th
            j = act[near]
            reach_in = self.v_wid[j] / 2 * np.abs(np.cos(dh)) + self.v_len[j] / 2 * np.abs(np.sin(dh))
            on_target = ((np.cos(dh) > 0.5) & (np.abs(lat) < LANE_WIDTH / 2 + reach_in)) | (granted[near] == target)
            rel = lon - lon_e
            clear = np.where(rel >= 0, rel, -rel) - (self.v_len[j] + self.v_len[act[k]]) / 2
            closing = np.where(rel >= 0, v[k] - v[near], v[near] - v[k])
            need = np.where(rel >= 0, self.idm_s0[act[k]] + np.maximum(closing, 0.0),
                            self.idm_s0[j] + self.cfg.change_gap_s * v[near] +
                            self.cfg.change_closing_s * np.maximum(closing, 0.0))
            if np.any(on_target & (clear < need)):
                wait[k] = True
            else:
                granted[k] = target
        self.change_wait_steps[act[wait]] += 1
        return wait, np.where(wait, hold - s, np.inf)

    def _add_agent(self, fid: int, s: float, t: float, paths, caps, veh, initial: bool) -> None:
        town, rng = self.town, self.rng
        lane = town.lanes[fid]
        bike = lane.lane_index == len(town.lanes_of(fid)) - 1 and rng.random() < self.cfg.bicycle_p
        style = draw_style("bike" if bike else "car", self.cfg, self.style_rng)
        self.styles.append(style)
        seq = random_walk(town, rng, fid, 0.0, 3000.0)
        path = build_path(town, seq, s, [], lat_acc_max=self.cfg.lat_acc_max)
        paths.append(path)
        caps.append(speed_cap(path, 1.5))
        if bike:
            veh.append(dict(t=t, length=1.8, width=0.7, height=1.6, cat=BICYCLE, ego=False,
                            desire=float(rng.uniform(4.0, 6.0)) / max(lane.speed_limit, 1.0) * style.speed_factor,
                            v=0.6))
        else:
            length = float(rng.choice([4.4, 4.7, 5.0, 5.4, 6.5], p=[0.3, 0.3, 0.2, 0.15, 0.05]))
            veh.append(dict(t=t, length=length, width=float(rng.uniform(1.8, 2.1)),
                            height=float(rng.uniform(1.4, 2.0)), cat=VEHICLE, ego=False,
                            desire=float(rng.uniform(0.8, 1.05)) * style.speed_factor, v=0.6 if initial else 0.7))

    def _plan_pedestrians(self) -> None:
        """Crossing pedestrians (scheduled per mid-block crosswalk) and walkers (along walkways)."""
        cfg, rng, town = self.cfg, self.rng, self.town
        total_s = cfg.warmup_s + cfg.duration_s
        peds = []
        for c in town.crosswalks:
            if not c.midblock:
                continue
            along = np.array([c.across[1], -c.across[0]])
            t = float(rng.exponential(cfg.crossing_interval_s))
            while t < total_s:
                side = 1.0 if rng.random() < 0.5 else -1.0
                lat = float(rng.uniform(-1.2, 1.2))
                start = c.centre + side * (c.half_width + 1.6) * c.across + lat * along
                goal = c.centre - side * (c.half_width + 1.6) * c.across + lat * along
                peds.append(dict(t=t, start=start, goal=goal, speed=float(rng.uniform(1.1, 1.6)),
                                 wait=float(rng.uniform(1.0, 4.0)), away=along * (1 if rng.random() < 0.5 else -1),
                                 away_s=float(rng.uniform(5.0, 9.0)), cw=c))
                t += 4.0 + float(rng.exponential(cfg.crossing_interval_s))
        w = self.cfg.variety * self.cfg.style_spread.ped_crossing
        for p in peds:  # how much room each pedestrian wants before stepping onto the road
            p["gap_decel"] = PED_GAP_DECEL * (1 + w * self.style_rng.uniform(-1, 1)) if w else PED_GAP_DECEL
            p["gap_time"] = PED_GAP_TIME * (1 + w * self.style_rng.uniform(-1, 1)) if w else PED_GAP_TIME
        self.crossers = peds
        walkers = []
        for _ in range(cfg.walkers):
            e = int(rng.integers(len(town.edge_centrelines)))
            cl = town.edge_centrelines[e]
            side = 1.0 if rng.random() < 0.5 else -1.0
            line = geo.offset(cl, side * (town.edge_half_widths[e] + 2.0))
            s = geo.arc_length(line)
            walkers.append(dict(line=line, s=s, lo=0.2 * s[-1], hi=0.8 * s[-1], pos=float(rng.uniform(0.2, 0.8)) *
                                s[-1], speed=float(rng.uniform(0.9, 1.5)) * (1 if rng.random() < 0.5 else -1)))
        self.walkers = walkers
        n = len(peds) + len(walkers)
        self.np_ = n
        self.p_pos = np.zeros((n, 2))
        self.p_vel = np.zeros((n, 2))
        self.p_h = np.zeros(n)
        self.p_road_half = np.array([p["cw"].half_width for p in peds] + [0.0] * len(walkers))  # crossers' road
        self.p_state = np.zeros(n, dtype=int)  # 0 pending, 1 waiting, 2 crossing, 3 leaving, 4 gone, 5 walking
        self.p_timer = np.zeros(n)
        self.p_size = np.stack([rng.uniform(0.55, 0.8, n), rng.uniform(0.55, 0.8, n), rng.uniform(1.5, 1.9, n)], 1)
        for k in range(len(walkers)):
            self.p_state[len(peds) + k] = 5

    def _plan_static(self) -> None:
        """Parked vehicles in the car park, cones / barriers / signs / generic objects off the lanes."""
        rng, town = self.rng, self.town
        x0, x1, y0, y1 = town.carpark_box
        objs = []
        slots = [(x, y) for y in (y0 + 6.0, y1 - 7.0) for x in np.arange(x0 + 4.0, x1 - 4.0, 3.2)]
        pick = rng.choice(len(slots), size=min(self.cfg.parked, len(slots)), replace=False)
        for k in sorted(pick):
            x, y = slots[k]
            objs.append((VEHICLE, x, y, np.pi / 2 + rng.normal(0, 0.03), float(rng.uniform(4.3, 5.0)),
                         float(rng.uniform(1.8, 2.0)), 1.6))
        for k in range(6):  # cones along the car park's west edge, barriers on its east edge
            objs.append((CONE, x0 + 1.0, y0 + 12 + 3.0 * k, 0.0, 0.4, 0.4, 0.7))
            objs.append((BARRIER, x1 - 1.0, y0 + 12 + 4.0 * k, np.pi / 2, 2.0, 0.5, 1.0))
        for j in town.junctions[:4]:  # signs and generic objects on intersection corners (off the connectors)
            c = j.centre
            objs.append((CZONE, c[0] + 13.0, c[1] + 13.0, 0.0, 0.6, 0.6, 1.5))
            objs.append((GENERIC, c[0] - 13.0, c[1] - 13.0, 0.3, 1.0, 0.8, 1.0))
        self.statics = np.array(objs, dtype=np.float64).reshape(-1, 7)

    # ------------------------------------------------------------------ simulation
    def run(self) -> SimRecord:
        n_total = self.n_warm + self.n_rec
        rec_objects = []
        rec_lights = []
        ego_rows: Dict[str, List[np.ndarray]] = {}
        for step in range(n_total):
            t = step * self.dt
            lights = self.light_status(t)
            self._spawn(t)
            info = self._step_vehicles(t, lights)
            self._step_pedestrians(t)
            if step >= self.n_warm:
                rec_objects.append(self._snapshot())
                rec_lights.append(lights.copy())
                for k, v in info.items():
                    ego_rows.setdefault(k, []).append(v)
            self._integrate(info["a_all"])
        ego = {k: np.stack(v, axis=1) for k, v in ego_rows.items() if k != "a_all"}
        times = np.arange(self.n_rec) * self.dt
        return SimRecord(times, ego, [self.bank.paths[i] for i in self.ego_vehicle], self.ego_vehicle,
                         rec_objects, np.stack(rec_lights), self.light_fids)

    def _spawn(self, t: float) -> None:
        pend = np.nonzero((self.state == 0) & (self.v_spawn_t <= t))[0]
        if len(pend) == 0:
            return
        act = np.nonzero(self.state == 1)[0]
        x, y, _ = self.bank.pose(self.v_path[act], self.s[act])
        for i in pend:
            px, py, _ = self.bank.pose(np.array([i]), np.array([self.s[i]]))
            if len(act) and np.min(np.hypot(x - px[0], y - py[0])) < 16.0:
                continue  # entry blocked: try again next step
            self.state[i] = 1
            self.v[i] = min(self.v[i], self.bank.field("cap", np.array([i]), np.array([self.s[i]]))[0])

    def _centres(self, idx: np.ndarray):
        x, y, h = self.bank.pose(self.v_path[idx], self.s[idx])
        off = self.v_center_off[idx]
        return x + off * np.cos(h), y + off * np.sin(h), h

    def _step_vehicles(self, t: float, lights: np.ndarray) -> Dict[str, np.ndarray]:
        cfg = self.cfg
        act = np.nonzero(self.state == 1)[0]
        a_all = np.zeros(self.nv)
        n = len(act)
        cx, cy, ch = self._centres(act)
        v = self.v[act]
        # --- obstacles: vehicles, pedestrians, static objects
        pa = np.nonzero((self.p_state >= 1) & (self.p_state <= 3) | (self.p_state == 5))[0]
        ox = np.concatenate([cx, self.p_pos[pa, 0], self.statics[:, 1]])
        oy = np.concatenate([cy, self.p_pos[pa, 1], self.statics[:, 2]])
        oh = np.concatenate([ch, self.p_h[pa], self.statics[:, 3]])
        ovx = np.concatenate([v * np.cos(ch), self.p_vel[pa, 0], np.zeros(len(self.statics))])
        ovy = np.concatenate([v * np.sin(ch), self.p_vel[pa, 1], np.zeros(len(self.statics))])
        ohl = np.concatenate([self.v_len[act] / 2, self.p_size[pa, 1] / 2, self.statics[:, 4] / 2])
        ohw = np.concatenate([self.v_wid[act] / 2, self.p_size[pa, 0] / 2, self.statics[:, 5] / 2])
        okind = np.concatenate([self.v_cat[act], np.full(len(pa), PEDESTRIAN), self.statics[:, 0].astype(int)])
        oid = np.concatenate([act, self.nv + pa, self.nv + self.np_ + np.arange(len(self.statics))])
        # Pedestrians get room; those crossing the road are yielded to wherever they are on the crosswalk.
        margin = np.where(okind == PEDESTRIAN, 1.2, 0.35)
        margin[n:n + len(pa)] = np.where(self.p_state[pa] == 2, self.p_road_half[pa] + 1.0, 1.2)
        # --- samples of where each vehicle's front will be: its pose k steps further along its path, moved forward by
        # its front overhang along its heading there (in a curve the front swings out of the path it follows)
        K = int(cfg.lookahead_m / cfg.lookahead_step_m) + 1
        front = self.v_front_off[act][:, None]
        d = front + np.arange(K)[None, :] * cfg.lookahead_step_m
        valid = self.s[act][:, None] + d <= self.bank.length[self.v_path[act]][:, None]
        px, py, ph = self.bank.pose(self.v_path[act][:, None], self.s[act][:, None] + d - front)
        px, py = px + front * np.cos(ph), py + front * np.sin(ph)
        # candidate pairs
        # bounding box of each vehicle's path samples, grown by each obstacle's reach and lateral margin (a crossing
        # pedestrian's spans the road: one still far to the side must already be found)
        pad = 4.0 + margin[None, :]
        bx0, bx1 = np.where(valid, px, np.inf).min(1), np.where(valid, px, -np.inf).max(1)
        by0, by1 = np.where(valid, py, np.inf).min(1), np.where(valid, py, -np.inf).max(1)
        close = (ox[None, :] > bx0[:, None] - pad) & (ox[None, :] < bx1[:, None] + pad) & \
                (oy[None, :] > by0[:, None] - pad) & (oy[None, :] < by1[:, None] + pad)
        close[np.arange(n), np.arange(n)] = False
        pi, pj = np.nonzero(close)
        gap = np.full(n, np.inf)
        lead_v = np.zeros(n)
        lead_id = np.full(n, -1)
        lead_kind = np.full(n, -1)
        if len(pi):
            rx = ox[pj][:, None] - px[pi]
            ry = oy[pj][:, None] - py[pi]
            cph, sph = np.cos(ph[pi]), np.sin(ph[pi])
            lon = rx * cph + ry * sph
            lat = -rx * sph + ry * cph
            dh = oh[pj][:, None] - ph[pi]
            cd, sd = np.abs(np.cos(dh)), np.abs(np.sin(dh))
            e_n = ohl[pj][:, None] * sd + ohw[pj][:, None] * cd
            e_t = ohl[pj][:, None] * cd + ohw[pj][:, None] * sd
            half_w = (self.v_wid[act][pi])[:, None] / 2
            hit = (np.abs(lat) < half_w + e_n + margin[pj][:, None]) & \
                  (np.abs(lon) < e_t + cfg.lookahead_step_m / 2 + 0.01) & valid[pi]
            anyhit = hit.any(axis=1)
            k0 = np.argmax(hit, axis=1)
            r = np.arange(len(pi))
            g = (d[pi, k0] - self.v_front_off[act][pi]) + lon[r, k0] - e_t[r, k0]
            spd = ovx[pj] * cph[r, k0] + ovy[pj] * sph[r, k0]
            # static obstacles and pedestrians get a larger standstill distance: fold it into the gap
            g = g - np.where(okind[pj] == PEDESTRIAN, self.ped_margin[act][pi], 0.0)
            g = np.where(anyhit, g, np.inf)
            order = np.lexsort((g, pi))
            first = np.ones(len(order), bool)
            first[1:] = pi[order][1:] != pi[order][:-1]
            sel = order[first]
            gap[pi[sel]] = g[sel]
            lead_v[pi[sel]] = spd[sel]
            lead_id[pi[sel]] = np.where(np.isfinite(g[sel]), oid[pj[sel]], -1)
            lead_kind[pi[sel]] = np.where(np.isfinite(g[sel]), okind[pj[sel]], -1)
        # --- traffic lights
        s_front = self.s[act] + self.v_front_off[act]
        for _ in range(3):
            ptr = self.light_ptr[act]
            passed = s_front > self.light_s[act, ptr]
            self.light_ptr[act[passed]] += 1
        ptr = self.light_ptr[act]
        ls = self.light_s[act, ptr]
        st = np.where(np.isfinite(ls), lights[self.light_c[act, ptr]], GREEN)
        lgap = ls - 1.0 - s_front
        can_stop = lgap > v ** 2 / (2 * self.yellow_decel[act]) + 0.4 * v
        yellow_go = (st == YELLOW) & ~can_stop
        self.committed[act[yellow_go]] = ptr[yellow_go]
        committed = self.committed[act] == ptr
        stop = ((st == RED) | ((st == YELLOW) & can_stop)) & ~committed & (lgap > -0.5)
        if self.cfg.permissive_left:
            stop |= self._yield_left(act, ptr, ls, st, lgap, v, stop, can_stop)
        change_wait, change_gap = self._yield_lane_change(act, cx, cy, ch, v)
        # --- IDM
        a_max, b, T, s0 = self.idm_a[act], self.idm_b[act], self.idm_T[act], self.idm_s0[act]
        cap = self.bank.field("cap", self.v_path[act], self.s[act])
        cap = np.minimum(cap, self.bank.field("cap", self.v_path[act], self.s[act] + 3.0))
        v0 = np.maximum(cap * self.v_desire[act], 0.3)
        free = 1.0 - (v / v0) ** 4

        def term(gp, dv, s00):
            s_star = s00 + np.maximum(0.0, v * T + v * dv / (2 * np.sqrt(a_max * b)))
            return (s_star / np.maximum(gp, 0.05)) ** 2

        t_lead = np.where(np.isfinite(gap), term(gap, v - lead_v, s0), 0.0)
        t_light = np.where(stop, term(np.maximum(lgap, 0.0), v, np.full(n, 0.5)), 0.0)
        is_ego = self.v_ego[act]
        end_gap = self.bank.length[self.v_path[act]] - s_front - 1.0
        t_end = np.where(is_ego & (end_gap < 120.0), term(np.maximum(end_gap, 0.0), v, np.full(n, 0.5)), 0.0)
        t_change = np.where(change_wait, term(np.maximum(change_gap, 0.0), v, np.full(n, 0.5)), 0.0)
        terms = np.stack([np.zeros(n), t_lead, t_light, t_end, t_change], axis=1)
        worst = np.argmax(terms, axis=1)
        a_cmd = a_max * (free - terms.max(axis=1))
        a_cmd = np.maximum(a_cmd, -1.2 * v - 0.0)  # proportional braking near standstill (smooth stop)
        a_cmd = np.clip(a_cmd, self.a_lo[act], self.a_hi[act])
        # jerk limit for egos
        a_prev = self.a[act]
        jl = cfg.ego_jerk * self.dt
        a_new = np.where(is_ego, a_prev + np.clip(a_cmd - a_prev, -jl, jl), a_cmd)
        a_new = np.clip(a_new, self.a_lo[act], self.a_hi[act])
        a_new = np.maximum(a_new, -v / self.dt)
        a_all[act] = a_new
        # --- ego records
        info: Dict[str, np.ndarray] = {"a_all": a_all}
        e = self.ego_vehicle
        pos = np.searchsorted(act, e)
        ok = (pos < len(act)) & (act[np.minimum(pos, len(act) - 1)] == e)
        pos = np.minimum(pos, len(act) - 1)
        kind = np.where(worst == 1, np.where(lead_kind == PEDESTRIAN, YIELD_PED, FOLLOW),
                        np.where(worst == 2, LIGHT, np.where(worst == 3, ROUTE_END,
                                                             np.where(worst == 4, YIELD_CHANGE, FREE))))
        ex, ey, eh = self.bank.pose(self.v_path[e], self.s[e])
        kap = self.bank.field("k", self.v_path[e], self.s[e])
        ve = self.v[e]
        near = (np.hypot(cx[None, :] - ex[:, None], cy[None, :] - ey[:, None]) < 30.0) & \
               (self.v_cat[act] == VEHICLE)[None, :]
        info.update(
            x=ex, y=ey, h=eh, v=ve, a=np.where(ok, a_new[pos], 0.0), kappa=kap, s=self.s[e].copy(),
            active=ok.copy(),
            segment=self.bank.label("segment", self.v_path[e], self.s[e]),
            changing=self.bank.label("changing", self.v_path[e], self.s[e]),
            lead_id=np.where(ok, lead_id[pos], -1), lead_kind=np.where(ok, lead_kind[pos], -1),
            lead_gap=np.where(ok, gap[pos], np.inf), lead_v=np.where(ok, lead_v[pos], 0.0),
            reason=np.where(ok, kind[pos], FREE), light=np.where(ok, st[pos], GREEN),
            light_gap=np.where(ok, lgap[pos], np.inf), near_vehicles=near.sum(axis=1) - 1,
        )
        return info

    def _integrate(self, a_all: np.ndarray) -> None:
        act = np.nonzero(self.state == 1)[0]
        a = a_all[act]
        v = self.v[act]
        self.s[act] += v * self.dt + 0.5 * a * self.dt ** 2
        self.v[act] = np.maximum(v + a * self.dt, 0.0)
        self.a[act] = a
        done = (self.s[act] >= self.bank.length[self.v_path[act]] - 0.5) & ~self.v_ego[act]
        self.state[act[done]] = 2
        ego = act[self.v_ego[act]]
        self.s[ego] = np.minimum(self.s[ego], self.bank.length[self.v_path[ego]])

    def _step_pedestrians(self, t: float) -> None:
        dt = self.dt
        nc = len(self.crossers)
        for k, p in enumerate(self.crossers):
            st = self.p_state[k]
            if st == 0 and t >= p["t"]:
                self.p_state[k] = 1
                self.p_pos[k] = p["start"]
                self.p_timer[k] = p["wait"]
                d = p["goal"] - p["start"]
                self.p_h[k] = np.arctan2(d[1], d[0])
            elif st == 1:
                self.p_timer[k] -= dt
                if self.p_timer[k] <= 0 and self._crossing_safe(p["cw"], p["gap_decel"], p["gap_time"]):
                    self.p_state[k] = 2
            elif st == 2:
                d = p["goal"] - self.p_pos[k]
                dist = float(np.hypot(*d))
                if dist < 0.05:
                    self.p_state[k] = 3
                    self.p_timer[k] = p["away_s"]
                    self.p_vel[k] = p["away"] * p["speed"]
                    self.p_h[k] = np.arctan2(p["away"][1], p["away"][0])
                else:
                    step = min(dist, p["speed"] * dt)
                    self.p_vel[k] = d / dist * p["speed"] if dist > p["speed"] * dt else d / dt
                    self.p_pos[k] += d / dist * step
            elif st == 3:
                self.p_pos[k] += self.p_vel[k] * dt
                self.p_timer[k] -= dt
                if self.p_timer[k] <= 0:
                    self.p_state[k] = 4
            if self.p_state[k] in (1, 4):
                self.p_vel[k] = 0.0
        for k, w in enumerate(self.walkers):
            i = nc + k
            w["pos"] += w["speed"] * dt
            if w["pos"] > w["hi"] or w["pos"] < w["lo"]:
                w["speed"] = -w["speed"]
                w["pos"] = float(np.clip(w["pos"], w["lo"], w["hi"]))
            line, s = w["line"], w["s"]
            x, y = np.interp(w["pos"], s, line[:, 0]), np.interp(w["pos"], s, line[:, 1])
            j = min(int(np.searchsorted(s, w["pos"])), len(s) - 1)
            j0 = max(j - 1, 0)
            tang = line[max(j, 1)] - line[j0 if j0 != max(j, 1) else 0]
            tang = tang / max(np.hypot(*tang), 1e-9) * np.sign(w["speed"])
            self.p_pos[i] = (x, y)
            self.p_vel[i] = tang * abs(w["speed"])
            self.p_h[i] = np.arctan2(tang[1], tang[0])

    def _crossing_safe(self, cw, decel: float, time_gap: float) -> bool:
        """True when no vehicle is on the crosswalk or too close to it to stop with `decel` (m/s²) after
        `time_gap` (s): the pedestrian's own judgement of a safe gap."""
        act = np.nonzero(self.state == 1)[0]
        if len(act) == 0:
            return True
        cx, cy, ch = self._centres(act)
        fx = cx + self.v_len[act] / 2 * np.cos(ch)
        fy = cy + self.v_len[act] / 2 * np.sin(ch)
        rx, ry = cw.centre[0] - fx, cw.centre[1] - fy
        lon = rx * np.cos(ch) + ry * np.sin(ch)
        lat = np.abs(-rx * np.sin(ch) + ry * np.cos(ch))
        v = self.v[act]
        dist = lon - 2.5
        unsafe = (lat < cw.half_width + 2.0) & (dist > -(self.v_len[act] + 3.0)) & \
                 (dist < v ** 2 / (2 * decel) + time_gap * v + 3.0)
        return not bool(unsafe.any())

    def _snapshot(self) -> Dict[str, np.ndarray]:
        act = np.nonzero(self.state == 1)[0]
        cx, cy, ch = self._centres(act)
        v = self.v[act]
        pa = np.nonzero(((self.p_state >= 1) & (self.p_state <= 3)) | (self.p_state == 5))[0]
        st = self.statics
        ns = len(st)
        return dict(
            id=np.concatenate([act, self.nv + pa, self.nv + self.np_ + np.arange(ns)]),
            category=np.concatenate([self.v_cat[act], np.full(len(pa), PEDESTRIAN), st[:, 0].astype(int)]),
            x=np.concatenate([cx, self.p_pos[pa, 0], st[:, 1]]),
            y=np.concatenate([cy, self.p_pos[pa, 1], st[:, 2]]),
            h=np.concatenate([ch, self.p_h[pa], st[:, 3]]),
            vx=np.concatenate([v * np.cos(ch), self.p_vel[pa, 0], np.zeros(ns)]),
            vy=np.concatenate([v * np.sin(ch), self.p_vel[pa, 1], np.zeros(ns)]),
            length=np.concatenate([self.v_len[act], self.p_size[pa, 1], st[:, 4]]),
            width=np.concatenate([self.v_wid[act], self.p_size[pa, 0], st[:, 5]]),
            height=np.concatenate([self.v_hgt[act], self.p_size[pa, 2], st[:, 6]]),
        )
