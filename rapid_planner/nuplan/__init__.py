"""The nuplan-devkit adapter: planners, hydra configs and the `nuplan run_simulation` bridge.

Importing this package never needs nuplan-devkit; the planners (which subclass the devkit's `AbstractPlanner`) are
loaded on first access, e.g. `from rapid_planner.nuplan import RAPiDPlanner` or the hydra `_target_`
`rapid_planner.nuplan.planners.RAPiDPlanner`.
"""
from __future__ import annotations

from typing import Any

_PLANNERS = ("DiffusionPlannerPlanner", "RAPiDPlanner")

__all__ = list(_PLANNERS)


def __getattr__(name: str) -> Any:
    if name in _PLANNERS:
        from rapid_planner.nuplan import planners

        return getattr(planners, name)
    raise AttributeError(f"module 'rapid_planner.nuplan' has no attribute {name!r}")
