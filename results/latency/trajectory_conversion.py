"""The plan -> devkit trajectory conversion per step: the devkit's transform_predictions_to_states vs
rapid_planner.nuplan.trajectory.plan_to_ego_states (each followed by InterpolatedTrajectory, as the planners return
it), alternating in one process, thread CPU time. Needs nuplan-devkit. Run: python results/latency/trajectory_conversion.py"""
import statistics
import time
from collections import deque

import numpy as np
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
from nuplan.planning.simulation.planner.ml_planner.transform_utils import transform_predictions_to_states
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

from rapid_planner.nuplan.trajectory import plan_to_ego_states

vp = get_pacifica_parameters()
hist = deque(EgoState.build_from_rear_axle(StateSE2(i * 0.5, 0, 0), StateVector2D(5, 0), StateVector2D(0, 0), 0.0,
                                           TimePoint(int(i * 1e5)), vp) for i in range(21))
plan = np.stack([np.arange(1, 81) * 0.5, np.zeros(80), np.zeros(80)], 1)
fns = {"devkit": lambda: InterpolatedTrajectory(transform_predictions_to_states(plan, hist, 8.0, 0.1)),
       "ours": lambda: InterpolatedTrajectory(plan_to_ego_states(plan, hist, 8.0, 0.1)),
       "devkit states only": lambda: transform_predictions_to_states(plan, hist, 8.0, 0.1),
       "ours states only": lambda: plan_to_ego_states(plan, hist, 8.0, 0.1)}
times = {k: [] for k in fns}
for _ in range(5):
    for f in fns.values():
        f()
for _ in range(60):
    for k, f in fns.items():
        t = time.thread_time()
        f()
        times[k].append((time.thread_time() - t) * 1e3)
for k, v in times.items():
    print(f"{k:<20} median {statistics.median(v):6.2f} ms   min {min(v):6.2f} ms")
