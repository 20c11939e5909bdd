"""`rapid interplan-suite`: an interPlan scenario filter for a generated (or any nuPlan-format) dataset.

interPlan (`mh0797/interPlan`) modifies nuPlan scenarios named by tokens with a modification string: `<token>-dXgYoZ`
for its lane-change scenarios, where X is the traffic density it spawns (l / m / h: agents every 100 / 50 / 33 m),
Y the navigation goal (l / r / s: left, right, straight) and Z the behaviour of the spawned agents (c / a / m:
conservative, assertive, mixed). The goal's location comes from the filter's `modification_details_dictionary`
(`goal: {left: "x, y", ...}`); the scenario then lasts 30 s and is scored by interPlan's aggregator, whose
`lane_changes_to_goal` metric asks the ego to end in the goal's lane.

This module writes such a filter, in interPlan's own format, from the scenarios of one split:

- **Lane changes** (`low_traffic_density`, `medium_traffic_density`, `high_traffic_density`): a scenario qualifies
  when its log continues ≥ 30 s after the token and the ego's current lane has a neighbour in the same direction
  (left or right) that leads on (straightest branch) into a lane of another roadblock which the ego's own lane does
  not lead to, and that has a predecessor (interPlan's IDM+MOBIL searches the adjacent lane's path from its first
  incoming lane and fails on a lane without one). The goal lies `GOAL_AHEAD_M` into that lane (at most half its length), so that interPlan's route spans
  two roadblocks or more (its IDM+MOBIL reference needs two) and reaching the goal takes a lane change. The scenarios of a category are spread over the logs (one per log first) and the agents'
  behaviour cycles conservative → assertive → mixed, as interPlan's own filter mixes them.
- **Special scenarios** (`approaching_construction_zone`, `avoid_crashed_cars`, `jaywalking_pedestrian`,
  `nudge_around_parked_vehicle`, `overtake_parked_vehicle`): a scenario qualifies where `interplan_special.place`
  puts the type's obstacle on the lane the expert drives ~35 m ahead (a jaywalker ~60 m) and the expert's log drives
  on past it; its token is `<token>-s<N>`, N naming the entry of the token's `special_scenario` details. Each
  category takes scenarios no earlier category took where there are enough, spread over the logs.

`write_filter` returns what it wrote and why candidates were skipped; the yaml goes to
`OUT/scenario_filter/NAME.yaml`, which `nuplan interplan_simulation --config-dir OUT scenario_filter=NAME` reads.
"""
from __future__ import annotations

import sqlite3
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.data.interplan_special import SPECIAL_TYPES, SpecialScenario, special_candidates
from rapid_planner.data.scenarios import ScenarioFilter, ScenarioRef

if TYPE_CHECKING:  # the map types and the reader load shapely; `rapid --help` reads CATEGORIES without them
    from rapid_planner.data.scene import MapLane, Scene
    from rapid_planner.data.scene_builder import NuPlanDataset

SCENARIO_S = 30.0  # interPlan simulates every modified scenario for 30 s
GOAL_AHEAD_M = 60.0  # [m] the goal's distance ahead of the ego along the neighbour lane
GOAL_MIN_AHEAD_M = 20.0  # [m] a neighbour lane that ends sooner gives no goal
DENSITIES = {"low_traffic_density": "l", "medium_traffic_density": "m", "high_traffic_density": "h"}
BEHAVIOURS = ("c", "a", "m")  # conservative, assertive, mixed
SPECIAL = SPECIAL_TYPES  # interPlan's special scenario types
CATEGORIES = tuple(DENSITIES) + SPECIAL
FILTER_TARGET = "interplan.planning.scenario_builder.benchmark_scenario_filter.BenchmarkScenarioFilter"


@dataclass(frozen=True)
class LaneChangeGoal:
    """One scenario that can be asked for a lane change: the side and the goal point (global, m)."""

    ref: ScenarioRef  # the scenario (its token is interPlan's base token)
    side: str  # "left" or "right": the neighbour lane the goal lies on
    goal_xy: Tuple[float, float]  # goal location on the neighbour lane


def _ego_lane(scene: "Scene") -> Optional["MapLane"]:
    """The lane (not connector) whose polygon holds the ego's rear axle, else None."""
    holding = scene.map.lanes_at(*scene.ego.current[:2])
    return holding[0] if holding else None


def _reachable(lanes: Dict[str, "MapLane"], start: str, depth: int) -> set:
    """Lane ids reachable from `start` by following successors (no lane change) within `depth` hops."""
    seen, frontier = {start}, [start]
    for _ in range(depth):
        frontier = [n for f in frontier for n in (lanes[f].successors if f in lanes else []) if n not in seen]
        seen.update(frontier)
    return seen


def _next_roadblock_lane(lanes: Dict[str, "MapLane"], start: "MapLane") -> Optional["MapLane"]:
    """The first lane (not connector) after `start` along successors in another roadblock (straightest branch:
    the successor whose start continues `start`'s end heading best), or None when the map context ends first."""
    current = start
    for _ in range(4):
        nexts = [lanes[n] for n in current.successors if n in lanes and len(lanes[n].centerline) >= 2]
        if not nexts:
            return None
        end = current.centerline[-1] - current.centerline[-2]
        heading = np.arctan2(end[1], end[0])

        def turn(lane: "MapLane") -> float:
            d = lane.centerline[min(len(lane.centerline) - 1, 3)] - lane.centerline[0]
            return abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading))))

        current = min(nexts, key=turn)
        if not current.is_connector and current.roadblock_id != start.roadblock_id:
            return current
    return None


def lane_change_goal(scene: "Scene", ref: ScenarioRef) -> Tuple[Optional[LaneChangeGoal], str]:
    """(goal, "") for a scenario whose ego lane has a same-direction neighbour leading on into another roadblock
    that the ego's own lane does not lead to, else (None, why). The goal lies `GOAL_AHEAD_M` (at most half the lane)
    into that next lane, so that interPlan's route has two roadblocks or more and reaching the goal needs the lane
    change."""
    from rapid_planner.geometry.path import Path as LanePath

    lane = _ego_lane(scene)
    if lane is None:
        return None, "ego not on a lane"
    lanes = {l.id: l for l in scene.map.lanes}
    own = _reachable(lanes, lane.id, depth=4)
    why = "no neighbour lane"
    for side, neighbour_id in (("left", lane.left_neighbor), ("right", lane.right_neighbor)):
        neighbour = lanes.get(neighbour_id) if neighbour_id else None
        if neighbour is None:
            continue
        if not neighbour.predecessors:  # interPlan's IDM+MOBIL searches the neighbour's path from its predecessor
            why = "the neighbour lane has no predecessor"
            continue
        target = _next_roadblock_lane(lanes, neighbour)
        if target is None:
            why = "the neighbour lane leads out of the map context"
            continue
        if target.id in own:
            why = "the ego's own lane leads to the goal lane"
            continue
        path = LanePath(target.centerline)
        if path.length < GOAL_MIN_AHEAD_M:
            why = "the goal lane is too short"
            continue
        x, y = path.state_at(min(GOAL_AHEAD_M, 0.5 * path.length))[:2]
        return LaneChangeGoal(ref, side, (round(float(x), 2), round(float(y), 2))), ""
    return None, why


def _log_end_us(path: str) -> int:
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as con:
        return int(con.execute("SELECT max(timestamp) FROM lidar_pc").fetchone()[0])


def long_enough(dataset: "NuPlanDataset") -> Tuple[List[ScenarioRef], int]:
    """(the scenarios whose log runs on ≥ 30 s after them, how many others): interPlan simulates each for 30 s."""
    ends: Dict[str, int] = {}
    for ref in dataset.scenarios:
        if ref.log_path not in ends:
            ends[ref.log_path] = _log_end_us(ref.log_path)
    refs = [r for r in dataset.scenarios if ends[r.log_path] - r.timestamp_us >= SCENARIO_S * 1e6]
    return refs, len(dataset.scenarios) - len(refs)


def lane_change_candidates(dataset: "NuPlanDataset") -> Tuple[List[LaneChangeGoal], Counter]:
    """Every scenario of `dataset` that qualifies for a lane change (module docstring), and why the others did not."""
    refs, short = long_enough(dataset)
    out, skipped = [], Counter({"log ends within 30 s": short} if short else {})
    for ref in refs:
        goal, why = lane_change_goal(dataset.builder(ref, (0,)).build(0), ref)
        if goal is None:
            skipped[why] += 1
        else:
            out.append(goal)
    return out, skipped


def spread_over_logs(candidates: Sequence, n: int) -> List:
    """`n` candidates (anything with a `.ref`) taking one per log in turn (logs in name order, each log's scenarios
    in time order)."""
    by_log: Dict[str, List] = defaultdict(list)
    for c in sorted(candidates, key=lambda c: (c.ref.log_name, c.ref.timestamp_us)):
        by_log[c.ref.log_name].append(c)
    queues, picked = [list(v) for _, v in sorted(by_log.items())], []
    while len(picked) < n and any(queues):
        for q in queues:
            if q and len(picked) < n:
                picked.append(q.pop(0))
    return picked


def _pick(ordered: Sequence, n: int, used: set) -> List:
    """The first `n` of `ordered` whose base scenario is not in `used`, topped up with used ones if too few."""
    fresh = [c for c in ordered if c.ref.token not in used]
    return (fresh + [c for c in ordered if c.ref.token in used])[:n]


def suite(candidates: Sequence[LaneChangeGoal], categories: Sequence[str], per_category: int,
          special: Optional[Dict[str, List[SpecialScenario]]] = None) -> Dict[str, List[object]]:
    """{category: its scenarios}: `LaneChangeGoal`s for the densities, `SpecialScenario`s for the special types;
    distinct base scenarios across categories where there are enough."""
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown:
        raise ValueError(f"unknown interPlan categories {unknown} (expected some of {', '.join(CATEGORIES)})")
    ordered = spread_over_logs(candidates, len(candidates))
    out: Dict[str, List[object]] = {}
    used: set = set()
    for category in categories:
        if category in DENSITIES:
            mine = _pick(ordered, per_category, used)
        else:
            pool = (special or {}).get(category, [])
            mine = _pick(spread_over_logs(pool, len(pool)), per_category, used)
        used.update(c.ref.token for c in mine)
        out[category] = list(mine)
    return out


def tokens_of(picked: Dict[str, List[object]]) -> Tuple[Dict[str, List[str]], Dict[str, Dict[str, dict]]]:
    """({category: interPlan tokens}, {base token: {N: special entry}}): a lane change's token carries its density,
    goal side and a behaviour cycling c / a / m; a special scenario's `-s<N>` numbers the entries of its base token."""
    tokens: Dict[str, List[str]] = {}
    entries: Dict[str, Dict[str, dict]] = defaultdict(dict)
    for category, items in picked.items():
        tokens[category] = []
        for j, c in enumerate(items):
            if category in DENSITIES:
                tokens[category].append(f"{c.ref.token}-d{DENSITIES[category]}g{c.side[0]}"
                                        f"o{BEHAVIOURS[j % len(BEHAVIOURS)]}")
            else:
                n = str(len(entries[c.ref.token]))
                entries[c.ref.token][n] = c.entry()
                tokens[category].append(f"{c.ref.token}-s{n}")
    return tokens, dict(entries)


def filter_content(picked: Dict[str, List[object]], log_names: bool = True) -> Dict[str, object]:
    """The scenario filter in interPlan's format (its `interplan10.yaml` fields) for the picked scenarios."""
    tokens, entries = tokens_of(picked)
    details: Dict[str, dict] = {}
    logs = set()
    for category, items in picked.items():
        for c in items:
            logs.add(c.ref.log_name)
            d = details.setdefault(c.ref.token, {"extra_agents_to_spawn": [], "roadblock_locations_to_spawn_agents": [],
                                                 "goal": {"left": None, "right": None, "straight": None}})
            if category in DENSITIES:
                d["goal"][c.side] = f"{c.goal_xy[0]}, {c.goal_xy[1]}"
    for base, mine in entries.items():
        details[base]["special_scenario"] = mine
    return {
        "_target_": FILTER_TARGET, "_convert_": "all", "scenario_types": None,
        "scenario_tokens": [t for ts in tokens.values() for t in ts],
        "log_names": sorted(logs) if log_names else None, "map_names": None, "num_scenarios_per_type": None,
        "limit_total_scenarios": None, "timestamp_threshold_s": None, "ego_displacement_minimum_m": None,
        "ego_start_speed_threshold": None, "ego_stop_speed_threshold": None, "speed_noise_tolerance": None,
        "expand_scenarios": False, "remove_invalid_goals": False, "shuffle": False,
        "modifications": {"accel_max": 1, "decel_max": 2, "scenario_specifics": None,
                          "modification_details_dictionary": details},
    }


def write_filter(data_root: Path, maps_root: Path, split: Optional[str], out: Path, name: str = "synthetic_interplan",
                 categories: Sequence[str] = CATEGORIES, per_category: int = 10) -> Dict[str, object]:
    """Write `out/scenario_filter/<name>.yaml`; returns {"path", "tokens" per category, "candidates" and "skipped"
    per kind of candidate ("lane_change" or a special type), "picked": the scenarios behind the tokens}."""
    import yaml

    from rapid_planner.data.scene_builder import NuPlanDataset

    suite([], categories, per_category)  # refuse unknown categories before reading any log
    dataset = NuPlanDataset(data_root, maps_root, split, ScenarioFilter(timestamp_threshold_s=15.0))
    lane_changes: List[LaneChangeGoal] = []
    counts: Dict[str, int] = {}
    skipped: Dict[str, Dict[str, int]] = {}
    if any(c in DENSITIES for c in categories):
        lane_changes, why = lane_change_candidates(dataset)
        counts["lane_change"], skipped["lane_change"] = len(lane_changes), dict(why)
    kinds = [c for c in categories if c in SPECIAL]
    special: Dict[str, List[SpecialScenario]] = {}
    if kinds:
        refs, short = long_enough(dataset)
        special, why_not = special_candidates(dataset, refs, kinds)
        for k in kinds:
            counts[k], skipped[k] = len(special[k]), dict(why_not[k])
            skipped[k]["log ends within 30 s"] = short
    picked = suite(lane_changes, categories, per_category, special)
    tokens, _ = tokens_of(picked)
    path = Path(out) / "scenario_filter" / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"# interPlan scenario filter written by `rapid interplan-suite` from {data_root} "
                    f"(split {split}): {', '.join(f'{k} {len(v)}' for k, v in tokens.items())}\n"
                    + yaml.safe_dump(filter_content(picked), sort_keys=False))
    return {"path": str(path), "tokens": tokens, "candidates": counts, "skipped": skipped, "picked": picked}


def special_figure(data_root: Path, maps_root: Path, split: Optional[str], picked: Dict[str, List[object]],
                   path: Path, radius: float = 75.0) -> Optional[Path]:
    """A picture of the first scenario of each special category as interPlan starts it (`modified_scene`)."""
    from rapid_planner.data.interplan_special import modified_scene
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.viz import save_scene_grid_png

    firsts = [(k, v[0]) for k, v in picked.items() if k in SPECIAL and v]
    if not firsts:
        return None
    dataset = NuPlanDataset(data_root, maps_root, split, ScenarioFilter(timestamp_threshold_s=15.0))
    scenes = [modified_scene(dataset.builder(item.ref, (0,)).build(0), item) for _, item in firsts]
    titles = [f"{kind}\n{item.ref.token}, obstacle {item.station_m:.0f} m ahead" for kind, item in firsts]
    return save_scene_grid_png(path, scenes, titles, radius=radius)


def _cli(args) -> int:
    result = write_filter(Path(args.data_root), Path(args.maps_root), args.split, Path(args.out), args.name,
                          args.categories, args.per_category)
    print(f"wrote {result['path']}")
    if args.figure:
        made = special_figure(Path(args.data_root), Path(args.maps_root), args.split, result["picked"],
                              Path(args.figure))
        print(f"wrote {made}" if made else "no special category: no figure")
    for kind, n in result["candidates"].items():
        why = ", ".join(f"{k} {v}" for k, v in result["skipped"][kind].items() if v) or "none"
        print(f"  {n} scenarios qualify for {kind} (skipped: {why})")
    for category, tokens in result["tokens"].items():
        print(f"  {category}: {len(tokens)} scenarios")
    return 0


__all__ = ["write_filter", "lane_change_candidates", "lane_change_goal", "suite", "tokens_of", "filter_content",
           "CATEGORIES", "DENSITIES", "SPECIAL", "LaneChangeGoal", "SpecialScenario"]
