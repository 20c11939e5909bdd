"""The teacher's VP noise process, time grids, the DDIM step and samplers that share one signature."""
from rapid_planner.diffusion.ddim import ddim_step, eps_from_x0, x0_from_eps
from rapid_planner.diffusion.grids import SPACINGS, time_grid
from rapid_planner.diffusion.samplers import (
    SAMPLERS,
    sample_consistency,
    sample_ddim,
    sample_dpmpp_multistep,
)
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE, VPSchedule, append_dims
from rapid_planner.diffusion.teacher_sampling import sample_teacher_x0, teacher_x_T

__all__ = [
    "DEFAULT_SCHEDULE", "SAMPLERS", "SPACINGS", "VPSchedule", "append_dims", "ddim_step", "eps_from_x0",
    "sample_consistency", "sample_ddim", "sample_dpmpp_multistep", "sample_teacher_x0", "teacher_x_T", "time_grid",
    "x0_from_eps",
]
