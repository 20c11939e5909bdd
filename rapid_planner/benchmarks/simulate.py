"""`rapid bench devkit-loop`: closed-loop throughput (scenario-steps per second) of the harness, beside the devkit's.

For a few scenarios, the harness runs the log-replay planner with non-reactive (log) and reactive (IDM) agents;
when `nuplan` imports, the devkit's `Simulation` + `SimulationRunner` (LogFuturePlanner, TracksObservation /
IDMAgents, TwoStageController with the default LQR and bicycle) runs the same scenarios, and its metric engine
scores them so the per-scenario CLS can be compared. Wall time of the simulation loop only (metrics apart), one
process, after a warm-up scenario (maps loaded).

Also the devkit side of the harness's parity test (`devkit_simulate`, `devkit_metrics`; lazy devkit imports).
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES
from rapid_planner.sim.metrics import closed_loop_score

IDM_AGENT_ARGS = dict(target_velocity=10, min_gap_to_lead_agent=1.0, headway_time=1.5, accel_max=1.0, decel_max=2.0,
                      open_loop_detections_types=["PEDESTRIAN", "BARRIER", "CZONE_SIGN", "TRAFFIC_CONE",
                                                  "GENERIC_OBJECT"], minimum_path_length=20, radius=100)
METRIC_NAMES = ["no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                "driving_direction_compliance", "ego_progress_along_expert_route", "time_to_collision_within_bound",
                "speed_limit_compliance", "ego_is_comfortable"]


def writable_maps(maps_root) -> Path:
    """A private copy of a maps root (the devkit writes `.maplocks/` into it)."""
    dst = Path(tempfile.mkdtemp(prefix="rapid_maps_")) / "maps"
    shutil.copytree(maps_root, dst)
    for path in dst.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    return dst


def devkit_scenarios(data_root, maps_root, log_files, tokens) -> Dict[str, object]:
    """Devkit `NuPlanScenario`s of the given tokens (the devkit's scenario mapping)."""
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    mapping = ScenarioMapping({name: (15.0, -3.0) for name in DEVKIT_MAPPED_TYPES}, 0.5)
    builder = NuPlanScenarioBuilder(str(data_root), str(maps_root), str(data_root), [str(p) for p in log_files],
                                    "nuplan-maps-v1.0", scenario_mapping=mapping)
    flt = ScenarioFilter(None, list(tokens), None, None, None, None, None, None, False, True, False)
    return {s.token: s for s in builder.get_scenarios(flt, Sequential())}


def devkit_simulate(scenario, planner="log_replay", agents: str = "log"):
    """(SimulationHistory, wall seconds) of a devkit closed-loop run (`run_simulation`'s loop without callbacks).

    :param planner: "log_replay", "idm" (the devkit's own planners) or a devkit `AbstractPlanner` instance (e.g. this
        project's `rapid_planner.nuplan.planners.RAPiDPlanner`).
    """
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel
    from nuplan.planning.simulation.controller.tracker.lqr import LQRTracker
    from nuplan.planning.simulation.controller.two_stage_controller import TwoStageController
    from nuplan.planning.simulation.observation.idm_agents import IDMAgents
    from nuplan.planning.simulation.observation.tracks_observation import TracksObservation
    from nuplan.planning.simulation.planner.idm_planner import IDMPlanner
    from nuplan.planning.simulation.planner.log_future_planner import LogFuturePlanner
    from nuplan.planning.simulation.runner.simulations_runner import SimulationRunner
    from nuplan.planning.simulation.simulation import Simulation
    from nuplan.planning.simulation.simulation_setup import SimulationSetup
    from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
        StepSimulationTimeController)

    observation = TracksObservation(scenario) if agents == "log" else IDMAgents(scenario=scenario, **IDM_AGENT_ARGS)
    tracker = LQRTracker(q_longitudinal=[10.0], r_longitudinal=[1.0], q_lateral=[1.0, 10.0, 0.0], r_lateral=[1.0],
                         discretization_time=0.1, tracking_horizon=10, jerk_penalty=1e-4,
                         curvature_rate_penalty=1e-2, stopping_proportional_gain=0.5, stopping_velocity=0.2)
    controller = TwoStageController(scenario, tracker, KinematicBicycleModel(get_pacifica_parameters()))
    setup = SimulationSetup(StepSimulationTimeController(scenario), observation, controller, scenario)
    simulation = Simulation(setup, callback=None, simulation_history_buffer_duration=2.0)
    if planner == "log_replay":
        chosen = LogFuturePlanner(scenario, 16, 8.0)
    elif planner == "idm":
        chosen = IDMPlanner(10.0, 1.0, 1.5, 1.0, 3.0, 16, 0.5, 40.0)
    elif not isinstance(planner, str):
        chosen = planner
    else:
        raise ValueError(f"devkit comparison supports log_replay, idm or a planner instance, not {planner!r}")
    start = time.perf_counter()
    SimulationRunner(simulation, chosen).run()
    return simulation.history, time.perf_counter() - start


def devkit_metrics(history, scenario) -> Dict[str, float]:
    """The devkit's closed-loop metric scores (the `simulation_closed_loop_*_agents` set) and CLS."""
    from nuplan.planning.metrics.evaluation_metrics.common import (
        drivable_area_compliance as dac, driving_direction_compliance as ddc, ego_is_comfortable as comf,
        ego_is_making_progress as mp, ego_jerk, ego_lane_change, ego_lat_acceleration, ego_lon_acceleration,
        ego_lon_jerk, ego_progress_along_expert_route as ep, ego_yaw_acceleration, ego_yaw_rate,
        no_ego_at_fault_collisions as nc, speed_limit_compliance as slc, time_to_collision_within_bound as ttc)

    lane = ego_lane_change.EgoLaneChangeStatistics("ego_lane_change", "Planning", 0.3)
    jerk = ego_jerk.EgoJerkStatistics("ego_jerk", "Dynamics", max_abs_mag_jerk=8.37)
    lat = ego_lat_acceleration.EgoLatAccelerationStatistics("ego_lat_acceleration", "Dynamics", max_abs_lat_accel=4.89)
    lon = ego_lon_acceleration.EgoLonAccelerationStatistics("ego_lon_acceleration", "Dynamics", min_lon_accel=-4.05,
                                                            max_lon_accel=2.40)
    lon_jerk = ego_lon_jerk.EgoLonJerkStatistics("ego_lon_jerk", "Dynamics", max_abs_lon_jerk=4.13)
    yaw_acc = ego_yaw_acceleration.EgoYawAccelerationStatistics("ego_yaw_acceleration", "Dynamics",
                                                                max_abs_yaw_accel=1.93)
    yaw_rate = ego_yaw_rate.EgoYawRateStatistics("ego_yaw_rate", "Dynamics", max_abs_yaw_rate=0.95)
    progress = ep.EgoProgressAlongExpertRouteStatistics("ego_progress_along_expert_route", "Planning",
                                                        score_progress_threshold=2)
    drivable = dac.DrivableAreaComplianceStatistics("drivable_area_compliance", "Planning", lane,
                                                    max_violation_threshold=0.3)
    collisions = nc.EgoAtFaultCollisionStatistics("no_ego_at_fault_collisions", "Dynamics", lane, 0, 0, 1)
    ttc_metric = ttc.TimeToCollisionStatistics("time_to_collision_within_bound", "Planning", lane, collisions,
                                               time_step_size=0.1, time_horizon=3.0, least_min_ttc=0.95)
    speed = slc.SpeedLimitComplianceStatistics("speed_limit_compliance", "Violations", lane,
                                               max_violation_threshold=1, max_overspeed_value_threshold=2.23)
    comfort = comf.EgoIsComfortableStatistics("ego_is_comfortable", "Violations", jerk, lat, lon, lon_jerk, yaw_acc,
                                              yaw_rate)
    making = mp.EgoIsMakingProgressStatistics("ego_is_making_progress", "Planning", progress,
                                              min_progress_threshold=0.2)
    direction = ddc.DrivingDirectionComplianceStatistics("driving_direction_compliance", "Planning", lane, 2, 6, 1)
    out: Dict[str, float] = {}
    for metric in [lane, jerk, lat, lon, lon_jerk, yaw_acc, yaw_rate, progress, drivable, collisions, ttc_metric,
                   speed, comfort, making, direction]:
        results = metric.compute(history, scenario)
        if metric.name in METRIC_NAMES:
            out[metric.name] = float(results[0].metric_score)
    out["score"] = closed_loop_score(out)
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.sim.metrics import scenario_metrics
    from rapid_planner.sim.planners import build_planner
    from rapid_planner.sim.runner import SimulationConfig, run_scenario

    torch.set_num_threads(1)
    maps = Path(args.maps_root)
    try:
        import nuplan  # noqa: F401

        have_devkit = not args.no_devkit
    except ImportError:
        have_devkit = False
    if have_devkit:
        maps = writable_maps(maps)
    dataset = NuPlanDataset(args.data_root, maps, args.split)
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"]
    others = [s for s in dataset.scenarios if s.scenario_type == "unknown"]
    scenarios = (tagged + others)[:args.scenarios + 1]
    tokens = [s.token for s in scenarios]
    devkit = devkit_scenarios(args.data_root, maps, dataset.log_files, tokens) if have_devkit else {}
    rows: List[dict] = []
    for agents in ("log", "idm"):
        config = SimulationConfig(agents=agents, duration_s=None)
        ours_steps = ours_s = dk_steps = dk_s = 0.0
        gaps = []
        for k, token in enumerate(tokens):
            start = time.perf_counter()
            result = run_scenario(dataset, token, build_planner(args.planner), config)
            elapsed = time.perf_counter() - start
            if k > 0:  # the first scenario warms up (maps, caches)
                ours_steps += result.num_steps
                ours_s += elapsed
            if have_devkit:
                history, dk_elapsed = devkit_simulate(devkit[token], args.planner, agents)
                if k > 0:
                    dk_steps += len(history.data)
                    dk_s += dk_elapsed
                    theirs = devkit_metrics(history, devkit[token])
                    ours = scenario_metrics(result, dataset.map(result.map_name)).as_dict()
                    gaps.append(abs(theirs["score"] - ours["score"]))
        row = dict(agents=agents, scenarios=len(tokens) - 1, harness_steps_per_s=ours_steps / max(ours_s, 1e-9))
        if have_devkit:
            row.update(devkit_steps_per_s=dk_steps / max(dk_s, 1e-9), mean_abs_cls_gap=float(np.mean(gaps)))
        rows.append(row)
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    return 0
