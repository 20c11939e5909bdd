"""Scenario listing with nuplan-devkit v1.2.2's rules, and the scenario filter.

Rules reproduced (`database/nuplan_db/nuplan_scenario_queries.py::get_scenarios_from_db`,
`planning/scenario_builder/nuplan_db/nuplan_scenario_filter_utils.py`, `nuplan_scenario_builder.py`):
- per log, scenes are ordered by name and the first two and the last two are dropped; every frame (lidar_pc) of a
  kept scene is a scenario candidate, typed by one of its tags (the largest name among those the type filter allows),
  'unknown' when untagged (untagged frames never pass a type filter);
- with `remove_invalid_goals` a candidate needs its scene's goal ego pose to exist;
- the per-type lists (logs in sorted path order, frames by time) then pass `num_scenarios_per_type` (equisampling or,
  with `shuffle`, random sampling), `limit_total_scenarios` ('unknown' removed first) and `timestamp_threshold_s`;
- the final list is sorted by token (then shuffled with `shuffle`).
Random choices use `random.Random(seed)` instead of the devkit's global generator, so they are reproducible but not
the devkit's draws.

A scenario spans the frames `[t0 + offset, t0 + offset + duration]` of its log sub-sampled by `1 / subsample_ratio`
(`ScenarioMapping`); `ScenarioMapping.devkit_default()` is the devkit's `nuplan_scenario_mapping.yaml` (every listed
type 15 s starting 3 s before the tag, 10 Hz; other types and 'unknown' 20 s from the frame, 10 Hz) — the mapping the
official DiffusionPlanner features and the nuPlan simulation configs use.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.nuplan_db import NuPlanLogDB
from rapid_planner.timing import LOG_DT_S

DEFAULT_SCENARIO_TYPE = "unknown"
FIRST_VALID_SCENE = 2  # scenes before this index (by name) are dropped
LAST_VALID_SCENE = -2  # scenes from this index on (by name) are dropped
DATABASE_ROW_INTERVAL_S = LOG_DT_S  # [s] between rows of a nuPlan log (20 Hz)

# The scenario types of the devkit's nuplan_scenario_mapping.yaml (each [15.0 s, -3.0 s]).
DEVKIT_MAPPED_TYPES = (
    "accelerating_at_crosswalk", "accelerating_at_stop_sign", "accelerating_at_stop_sign_no_crosswalk",
    "accelerating_at_traffic_light", "accelerating_at_traffic_light_with_lead",
    "accelerating_at_traffic_light_without_lead", "behind_bike", "behind_long_vehicle",
    "behind_pedestrian_on_driveable", "behind_pedestrian_on_pickup_dropoff", "changing_lane", "changing_lane_to_left",
    "changing_lane_to_right", "changing_lane_with_lead", "changing_lane_with_trail", "crossed_by_bike",
    "crossed_by_vehicle", "following_lane_with_lead", "following_lane_with_slow_lead", "following_lane_without_lead",
    "high_lateral_acceleration", "high_magnitude_jerk", "high_magnitude_speed", "low_magnitude_speed",
    "medium_magnitude_speed", "near_barrier_on_driveable", "near_construction_zone_sign", "near_high_speed_vehicle",
    "near_long_vehicle", "near_multiple_bikes", "near_multiple_pedestrians", "near_multiple_vehicles",
    "near_pedestrian_at_pickup_dropoff", "near_pedestrian_on_crosswalk", "near_pedestrian_on_crosswalk_with_ego",
    "near_trafficcone_on_driveable", "on_all_way_stop_intersection", "on_carpark", "on_intersection",
    "on_pickup_dropoff", "on_stopline_crosswalk", "on_stopline_stop_sign", "on_stopline_traffic_light",
    "on_traffic_light_intersection", "starting_high_speed_turn", "starting_left_turn", "starting_low_speed_turn",
    "starting_protected_cross_turn", "starting_protected_noncross_turn", "starting_right_turn",
    "starting_straight_stop_sign_intersection_traversal", "starting_straight_traffic_light_intersection_traversal",
    "starting_u_turn", "starting_unprotected_cross_turn", "starting_unprotected_noncross_turn", "stationary",
    "stationary_at_crosswalk", "stationary_at_traffic_light_with_lead", "stationary_at_traffic_light_without_lead",
    "stationary_in_traffic", "stopping_at_crosswalk", "stopping_at_stop_sign_no_crosswalk",
    "stopping_at_stop_sign_with_lead", "stopping_at_stop_sign_without_lead", "stopping_at_traffic_light_with_lead",
    "stopping_at_traffic_light_without_lead", "stopping_with_lead", "traversing_crosswalk", "traversing_intersection",
    "traversing_narrow_lane", "traversing_pickup_dropoff", "traversing_traffic_light_intersection",
    "waiting_for_pedestrian_to_cross",
)


@dataclass(frozen=True)
class ExtractionInfo:
    """How a scenario is cut from its log around the anchor frame."""

    duration_s: float = 20.0  # [s] scenario length
    offset_s: float = 0.0  # [s] start relative to the anchor frame (negative = before)
    subsample_ratio: float = 1.0  # fraction of 20 Hz frames kept (0.5 → 10 Hz)

    @property
    def step(self) -> int:
        """Log rows per scenario iteration."""
        skip = 1.0 / self.subsample_ratio
        if abs(int(skip) - skip) > 1e-3:
            raise ValueError(f"subsample ratio {self.subsample_ratio} does not skip an integer number of rows")
        return int(skip)

    @property
    def interval_s(self) -> float:
        """[s] time between iterations (the devkit's `database_interval`)."""
        return float(DATABASE_ROW_INTERVAL_S / self.subsample_ratio)


@dataclass
class ScenarioMapping:
    """Scenario type → extraction (duration, offset, subsample ratio); unlisted types get the default."""

    mapping: Dict[str, ExtractionInfo] = field(default_factory=dict)  # per-type extraction
    default_subsample_ratio: float = 1.0  # ratio for unlisted types (the devkit's subsample_ratio_override)

    def extraction(self, scenario_type: str) -> ExtractionInfo:
        return self.mapping.get(scenario_type, ExtractionInfo(subsample_ratio=self.default_subsample_ratio))

    @staticmethod
    def devkit_default() -> "ScenarioMapping":
        """The devkit's nuplan_scenario_mapping.yaml: listed types 15 s from 3 s before the tag; all at 10 Hz."""
        info = ExtractionInfo(duration_s=15.0, offset_s=-3.0, subsample_ratio=0.5)
        return ScenarioMapping({name: info for name in DEVKIT_MAPPED_TYPES}, default_subsample_ratio=0.5)


@dataclass
class ScenarioFilter:
    """Which scenarios to list (the devkit's ScenarioFilter fields that apply without the devkit)."""

    scenario_types: Optional[List[str]] = None  # keep only these tag types (None = all, incl. 'unknown')
    scenario_tokens: Optional[List[str]] = None  # keep only these initial lidar_pc tokens (hex)
    log_names: Optional[List[str]] = None  # keep only these logs (file stem)
    map_names: Optional[List[str]] = None  # keep only these map locations (log.map_version)
    num_scenarios_per_type: Optional[int] = None  # at most this many per type
    limit_total_scenarios: Optional[Union[int, float]] = None  # total count (int) or fraction (float)
    timestamp_threshold_s: Optional[float] = None  # min time between kept scenarios of one type
    remove_invalid_goals: bool = True  # drop scenarios whose scene goal pose does not exist
    expand_scenarios: bool = False  # single-frame scenarios (no extraction window)
    shuffle: bool = False  # random sampling in the count filters and a shuffled output
    seed: int = 0  # seed of the random choices


@dataclass(frozen=True)
class ScenarioRef:
    """One scenario: a log, the anchor (initial) lidar_pc and the extraction window."""

    log_path: str  # path of the log DB
    log_name: str  # log name (file stem)
    token: str  # anchor lidar_pc token (hex); the scenario token
    timestamp_us: int  # anchor lidar_pc timestamp
    scenario_type: str  # tag type or 'unknown'
    map_name: str  # map location
    extraction: Optional[ExtractionInfo]  # window; None = just the anchor frame


def _candidates(db: NuPlanLogDB, flt: ScenarioFilter, mapping: ScenarioMapping) -> List[ScenarioRef]:
    if flt.map_names is not None and db.map_name not in flt.map_names:
        return []
    scenes = db.scenes
    order = sorted(range(len(scenes)), key=lambda i: scenes[i].name)
    kept_scenes = set(order[FIRST_VALID_SCENE:len(order) + LAST_VALID_SCENE])
    tokens = set(flt.scenario_tokens) if flt.scenario_tokens is not None else None
    types = set(flt.scenario_types) if flt.scenario_types is not None else None
    tags = db.tags
    refs = []
    for frame, scene_index in enumerate(db.frame_scene.tolist()):
        if scene_index not in kept_scenes:
            continue
        token = db.frame_tokens[frame]
        if tokens is not None and token not in tokens:
            continue
        if flt.remove_invalid_goals and scenes[scene_index].goal is None:
            continue
        frame_tags = tags.get(frame, [])
        if types is not None:
            frame_tags = [tag for tag in frame_tags if tag in types]
            if not frame_tags:
                continue
        scenario_type = max(frame_tags) if frame_tags else DEFAULT_SCENARIO_TYPE
        extraction = None if flt.expand_scenarios else mapping.extraction(scenario_type)
        refs.append(ScenarioRef(str(db.path), db.log_name, token, int(db.timestamps_us[frame]), scenario_type,
                                db.map_name, extraction))
    return refs


def _sample(items: list, count: int, rng: Optional[random.Random]) -> list:
    """The devkit's equisampling (or random sampling) of `count` items."""
    if rng is not None and count < len(items):
        return rng.sample(items, count)
    step = max(len(items) // count, 1)
    return items[::step][:count]


def _limit_total(by_type: Dict[str, List[ScenarioRef]], limit: Union[int, float],
                 rng: Optional[random.Random]) -> Dict[str, List[ScenarioRef]]:
    total = sum(len(v) for v in by_type.values())
    if isinstance(limit, bool) or not isinstance(limit, (int, float)):
        raise TypeError("limit_total_scenarios must be an int or a float")
    if isinstance(limit, int):
        if limit <= 0:
            raise ValueError("limit_total_scenarios must be > 0")
        required = limit
        if required >= total:
            return by_type
    else:
        if not 0.0 < limit < 1.0:
            raise ValueError(f"limit_total_scenarios fraction must be in (0, 1), got {limit}")
        required = math.ceil(limit * total)
    if total == 0 or required == 0 or not by_type:
        return {}
    if DEFAULT_SCENARIO_TYPE in by_type:
        num_default = len(by_type[DEFAULT_SCENARIO_TYPE])
        if total - required < num_default:
            by_type[DEFAULT_SCENARIO_TYPE] = _sample(by_type[DEFAULT_SCENARIO_TYPE], num_default - (total - required),
                                                     rng)
            return by_type
        by_type.pop(DEFAULT_SCENARIO_TYPE)
    flat = sorted((s for v in by_type.values() for s in v), key=lambda s: s.token)
    out: Dict[str, List[ScenarioRef]] = {}
    for scenario in _sample(flat, required, rng):
        out.setdefault(scenario.scenario_type, []).append(scenario)
    return out


def _thin_by_time(scenarios: List[ScenarioRef], threshold_s: float) -> List[ScenarioRef]:
    scenarios = sorted(scenarios, key=lambda s: s.timestamp_us)
    kept, next_time = [], -math.inf
    for scenario in scenarios:
        if scenario.timestamp_us * 1e-6 >= next_time:
            kept.append(scenario)
            next_time = scenario.timestamp_us * 1e-6 + threshold_s
    return kept


def list_scenarios(log_files: Sequence[Union[str, Path]], scenario_filter: Optional[ScenarioFilter] = None,
                   mapping: Optional[ScenarioMapping] = None,
                   dbs: Optional[Dict[str, NuPlanLogDB]] = None) -> List[ScenarioRef]:
    """All scenarios of the given log DBs that pass the filter, sorted by token (devkit order).

    :param log_files: log DB paths (searched in sorted order).
    :param scenario_filter: the filter (default: everything, invalid goals removed).
    :param mapping: extraction per type (default: `ScenarioMapping.devkit_default()`).
    :param dbs: optional cache path → opened `NuPlanLogDB`, filled as logs are opened.
    """
    flt = scenario_filter or ScenarioFilter()
    mapping = mapping or ScenarioMapping.devkit_default()
    rng = random.Random(flt.seed) if flt.shuffle else None
    allowed_logs = set(flt.log_names) if flt.log_names is not None else None
    by_type: Dict[str, List[ScenarioRef]] = {}
    for path in sorted(str(p) for p in log_files):
        name = Path(path).name[:-3] if path.endswith(".db") else Path(path).name
        if allowed_logs is not None and name not in allowed_logs:
            continue
        db = dbs.get(path) if dbs is not None else None
        if db is None:
            db = NuPlanLogDB(path)
            if dbs is not None:
                dbs[path] = db
        for ref in _candidates(db, flt, mapping):
            by_type.setdefault(ref.scenario_type, []).append(ref)
    if flt.num_scenarios_per_type is not None:
        by_type = {t: _sample(v, flt.num_scenarios_per_type, rng) for t, v in by_type.items()}
    if flt.limit_total_scenarios is not None:
        by_type = _limit_total(by_type, flt.limit_total_scenarios, rng)
    if flt.timestamp_threshold_s is not None:
        by_type = {t: _thin_by_time(v, flt.timestamp_threshold_s) for t, v in by_type.items()}
    scenarios = sorted((s for v in by_type.values() for s in v), key=lambda s: s.token)
    if rng is not None:
        rng.shuffle(scenarios)
    return scenarios


def scenario_from_token(db: NuPlanLogDB, token: str, scenario_type: Optional[str] = None,
                        mapping: Optional[ScenarioMapping] = None) -> ScenarioRef:
    """The scenario anchored at a lidar_pc token of a log (type: its largest tag, or 'unknown').

    :raises NuPlanDataError: the token is not a frame of the log.
    """
    frame = db.frame_of(token)
    mapping = mapping or ScenarioMapping.devkit_default()
    if scenario_type is None:
        tags = db.tags.get(frame, [])
        scenario_type = max(tags) if tags else DEFAULT_SCENARIO_TYPE
    return ScenarioRef(str(db.path), db.log_name, token, int(db.timestamps_us[frame]), scenario_type, db.map_name,
                       mapping.extraction(scenario_type))


def sample_indices_with_time_horizon(num_samples: int, time_horizon: float, time_interval: float) -> List[int]:
    """Row offsets of `num_samples` samples over `time_horizon` from rows `time_interval` apart (devkit formula)."""
    if time_horizon <= 0.0 or time_interval <= 0.0 or time_horizon < time_interval:
        raise ValueError(f"time horizon {time_horizon} must be >= interval {time_interval}, both positive")
    num_intervals = int(time_horizon / time_interval) + 1
    step = num_intervals // num_samples
    if step <= 0:
        raise ValueError(f"cannot take {num_samples} samples in {time_horizon} s at {time_interval} s")
    indices = list(range(step, num_intervals + 1, step))[:num_samples]
    if len(indices) != num_samples:
        raise ValueError(f"expected {num_samples} samples, got {len(indices)}")
    return indices


def scenario_rows(db: NuPlanLogDB, scenario: ScenarioRef) -> Tuple[List[int], float]:
    """(frame indices of the scenario's iterations, seconds per iteration)."""
    anchor = db.frame_of(scenario.token)
    if scenario.extraction is None:
        return [anchor], DATABASE_ROW_INTERVAL_S
    info = scenario.extraction
    start = int(scenario.timestamp_us + info.offset_s * 1e6)
    end = int(start + info.duration_s * 1e6)
    first = int(db.timestamps_us.searchsorted(start, side="left"))
    last = int(db.timestamps_us.searchsorted(end, side="right"))
    rows = list(range(first, last, info.step))
    if not rows:
        raise NuPlanDataError(db.path, f"scenario {scenario.token} has no frames in [{start}, {end}] µs")
    return rows, info.interval_s
