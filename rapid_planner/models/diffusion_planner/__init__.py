"""The DiffusionPlanner teacher network (state-dict compatible with the official model)."""
from .config import DiffusionPlannerConfig
from .model import DiffusionPlanner

__all__ = ["DiffusionPlanner", "DiffusionPlannerConfig"]
