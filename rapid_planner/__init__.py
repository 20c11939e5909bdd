"""RAPiD: reward-aligned, real-time planning distilled from a frozen DiffusionPlanner (nuPlan plugin)."""

__version__ = "0.1.0"
