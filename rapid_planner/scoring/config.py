"""Scorer configuration: the Diffusion-ES modified PDM scorer by default, plain PDM via `pdm_closed()`.

Aggregate (Diffusion-ES): S = NC · DA · DD · SPD · [LANE] × (2·EP + 5·TTC + 5·C + 1·LF + 5·PROX) / 18;
plain PDM: S = NC · DA · DD × (5·EP + 5·TTC + 2·C) / 12.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional, Tuple


@dataclass
class ComfortBounds:
    """Comfort limits over the simulated states (Savitzky–Golay derivatives); defaults: Diffusion-ES."""

    max_abs_mag_jerk: float = 8.37  # [m/s³] |jerk| of the acceleration magnitude
    max_abs_lat_accel: float = 4.89  # [m/s²] |lateral acceleration|
    max_lon_accel: float = 2.0  # [m/s²] longitudinal acceleration upper bound (nuPlan 2.40)
    min_lon_accel: float = -3.6  # [m/s²] longitudinal acceleration lower bound (nuPlan −4.05)
    max_abs_yaw_accel: float = 1.93  # [rad/s²] |yaw acceleration|
    max_abs_lon_jerk: float = 3.0  # [m/s³] |longitudinal jerk| (nuPlan 4.13)
    max_abs_yaw_rate: float = 0.95  # [rad/s] |yaw rate|
    accel_at_center: bool = True  # shift longitudinal acceleration from the rear axle to the box centre
    accel_window: Optional[int] = None  # SG window of the lon / lat accelerations (None: all states)
    jerk_window: Optional[int] = None  # SG window of the jerk derivative (None: all states)
    lon_jerk_window: Optional[int] = 15  # SG window of the longitudinal-jerk derivative (None: all states)


FORECASTS = ("constant_velocity", "log")  # how the scorer moves the agents (`observation.build_observation`)
ALL_OFFROAD = ("compliant", "latest", "zero")  # DA when every candidate leaves the drivable area (`all_offroad`)


@dataclass
class ScorerConfig:
    """Weights, thresholds and switches of the PDM scorer (defaults: the Diffusion-ES variant RAPiD uses)."""

    # weighted terms
    weight_progress: float = 2.0  # ego progress along the centerline, normalised over candidates
    weight_ttc: float = 5.0  # time-to-collision within bound
    weight_comfort: float = 5.0  # all comfort bounds met
    weight_lane_following: float = 1.0  # closeness / heading agreement with on-route lane centerlines
    weight_proximity: float = 5.0  # clearance to the lead agent
    # multiplicative terms
    speed_limit_multiplier: bool = True  # SPD: overspeed penalty as a multiplier
    centerline_multiplier: bool = False  # [LANE]: mean distance to the centerline as a multiplier
    # simulation
    horizon_steps: int = 40  # scored steps (4 s at 0.1 s), states = horizon_steps + 1
    dt: float = 0.1  # [s] candidate / simulation sampling
    track_full_reference: bool = False  # fit the tracker's reference on all candidate poses (PDM: the scored horizon)
    # observation
    velocity_ratios: Tuple[float, ...] = (0.8, 1.0)  # constant-velocity forecasts per agent (all polygons occupy)
    forecast: str = "constant_velocity"  # agents' future: constant_velocity (deployable) | log (hindsight; the log's)
    observation_resolution_steps: int = 2  # forecasts are held for this many 0.1 s steps (PDM: occupancy every 0.2 s)
    map_radius: float = 50.0  # [m] objects farther from the ego centre are ignored
    max_vehicles: int = 50  # nearest vehicles kept
    max_pedestrians: int = 25  # nearest pedestrians kept
    max_bicycles: int = 10  # nearest bicycles kept
    max_static_objects: int = 50  # nearest static objects kept
    red_light_blocks: bool = True  # entering a red on-route connector counts as an at-fault collision
    red_light_score: float = 0.0  # NC value of running a red light
    # ego areas
    drivable_area_on_route_only: bool = True  # drivable area = on-route lanes / connectors + car parks
    all_offroad: str = "compliant"  # every candidate leaves the drivable area: DA 1 for all | latest leaver 1 | 0
    max_drivable_area_violation: float = 0.3  # [m] ego box shrunk by this·√2 (length and width) for area checks
    # collision / TTC
    stopped_speed_threshold: float = 5e-2  # [m/s] ego or track at most this fast is "stopped" (collision type)
    ttc_offsets: Tuple[int, ...] = (0, 3, 6, 9)  # projection offsets (steps) of the TTC check
    ttc_fixed_speed: Optional[float] = 1.5  # [m/s] projection speed; None: the ego speed clipped below ttc_min_speed
    ttc_min_speed: float = 1.5  # [m/s] lower clip of the projection speed when ttc_fixed_speed is None
    ttc_skip_stopped_speed: Optional[float] = None  # [m/s] skip TTC when ego is slower (PDM 5e-3; None: never)
    # driving direction
    driving_direction_compliance_threshold: float = 2.0  # [m] oncoming progress below → 1
    driving_direction_violation_threshold: float = 6.0  # [m] oncoming progress below → 0.5, else 0
    # speed limit
    max_overspeed_value_threshold: float = 2.23  # [m/s] normaliser of the overspeed integral
    # progress
    progress_distance_threshold: float = 0.1  # [m] below this best progress every valid candidate gets 1
    progress_on_nearby_centerline: bool = True  # measure along the centerline from the ego, max(4·v_lim, 25 m)
    progress_min_length: float = 25.0  # [m] minimum nearby-centerline length
    progress_clip_negative: bool = False  # clip raw progress at 0 (plain PDM)
    # lane following / centerline / proximity
    max_lane_deviation: float = 10.0  # [m] LF position term and [LANE] saturate here
    lane_following_subsample: int = 5  # LF evaluates every n-th state
    min_distance_to_lead: float = 1.0  # [m] PROX = clip(min distance / this, 0, 1)
    proximity_steps: Tuple[int, ...] = (0, 10, 20, 30, 40)  # steps at which the lead clearance is measured
    comfort: ComfortBounds = field(default_factory=ComfortBounds)  # comfort limits

    def __post_init__(self):
        if self.forecast not in FORECASTS:
            raise ValueError(f"ScorerConfig.forecast must be one of {FORECASTS}, got {self.forecast!r}")
        if self.all_offroad not in ALL_OFFROAD:
            raise ValueError(f"ScorerConfig.all_offroad must be one of {ALL_OFFROAD}, got {self.all_offroad!r}")

    @property
    def area_shrink(self) -> float:
        """[m] length and width reduction of the ego box for area, progress and direction checks."""
        return self.max_drivable_area_violation * math.sqrt(2.0)


def nuplan_comfort() -> ComfortBounds:
    """nuPlan's `ego_is_comfortable` metric: its bounds, the devkit state extractors' windows (8 for the
    accelerations, 15 for the jerks) and accelerations at the box centre."""
    return ComfortBounds(max_lon_accel=2.40, min_lon_accel=-4.05, max_abs_lon_jerk=4.13, accel_window=8,
                         jerk_window=15, lon_jerk_window=15)


def diffusion_es() -> ScorerConfig:
    """The modified PDM scorer of Diffusion-ES (the reward RAPiD trains on)."""
    return ScorerConfig()


def run_time_selection(config: "ScorerConfig | None" = None) -> ScorerConfig:
    """`config` (default: the modified scorer) as PDM selection ranks a step's candidates at run time, with two rules
    the reward does not have:
    - when every candidate leaves the drivable area within the horizon, the one that stays on longest gets DA 1 and
      the others their share of its steps (`all_offroad="latest"`), where the reward's rule (DA 1 for all) leaves
      the pick to the other terms while the ego drifts off the road;
    - Diffusion-ES's optional [LANE] multiplier (`centerline_multiplier`): the mean distance to the route centerline
      costs its share of 10 m, where lane following (weight 1 of 18) lets a plan on the lane's edge win by a little
      more progress."""
    return replace(config or ScorerConfig(), all_offroad="latest", centerline_multiplier=True)


def hindsight(config: "ScorerConfig | None" = None) -> ScorerConfig:
    """`config` (default: the modified scorer) with the agents moved as the log moved them: what a plan executed open
    loop for the horizon would have met among the logged agents (needs `Scene.agents_future`)."""
    return replace(config or ScorerConfig(), forecast="log")


def pdm_closed() -> ScorerConfig:
    """Plain PDM-Closed scoring (tuplan_garage): nuPlan comfort bounds, weights 5 / 5 / 2, no extra terms."""
    return replace(
        ScorerConfig(),
        weight_progress=5.0, weight_ttc=5.0, weight_comfort=2.0, weight_lane_following=0.0, weight_proximity=0.0,
        speed_limit_multiplier=False, centerline_multiplier=False, velocity_ratios=(1.0,),
        drivable_area_on_route_only=False, all_offroad="zero", ttc_fixed_speed=None, ttc_min_speed=0.0,
        ttc_skip_stopped_speed=5e-3, progress_on_nearby_centerline=False, progress_clip_negative=True,
        comfort=ComfortBounds(max_lon_accel=2.40, min_lon_accel=-4.05, max_abs_lon_jerk=4.13, accel_at_center=False,
                              lon_jerk_window=None),
    )


# The named scorer settings (`BufferConfig.scorer`, the buffer's reward): the modified scorer RAPiD trains on, the
# same with the run-time selection's rules, and plain PDM-Closed.
SCORERS = {"diffusion_es": diffusion_es, "run_time": run_time_selection, "pdm_closed": pdm_closed}
