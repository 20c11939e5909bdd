"""nuPlan's timing constants, in one place (a leaf module: it imports nothing of the project).

nuPlan logs are recorded at 20 Hz; closed-loop simulation runs at 0.1 s steps over 15 s scenarios with a 2 s
history buffer; the devkit's reference planners return 8 s plans at 0.1 s. A learned planner's plan length comes
from its model config (`DiffusionPlannerConfig.future_len`, 80 for the official checkpoint) at `PLAN_DT_S`; the
defaults below are for the planners that have no model (log replay, IDM) and for the metrics' horizons.
"""
from __future__ import annotations

import numpy as np

LOG_DT_S = 0.05  # [s] interval between log frames (20 Hz)
SIM_DT_S = 0.1  # [s] closed-loop simulation step = scenario iteration interval
SCENARIO_DURATION_S = 15.0  # [s] simulated time of a nuPlan scenario
HISTORY_S = 2.0  # [s] simulation history buffer length
PLAN_DT_S = 0.1  # [s] interval between plan poses
PLAN_HORIZON_S = 8.0  # [s] default plan horizon
PLAN_STEPS = int(round(PLAN_HORIZON_S / PLAN_DT_S))  # poses of a default plan (80)


def plan_times(steps: int = PLAN_STEPS, dt: float = PLAN_DT_S) -> np.ndarray:
    """[steps] plan times dt … steps·dt (0.1 … 8.0 s by default)."""
    return dt * np.arange(1, int(steps) + 1)
