"""The learned planners of the closed-loop harness: thin wrappers of the one planning step of
`rapid_planner.policy.policy_step` (the devkit planners of `rapid_planner.nuplan.planners` wrap the same step)."""
from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np
import torch

from rapid_planner.data.scene import Scene
from rapid_planner.policy.policy_step import PolicyStep, StepOutput, TeacherStep, load_rapid_step, load_teacher_step
from rapid_planner.sim.planner import Planner, PlannerInitialization
from rapid_planner.teacher import Teacher


class LearnedPlanner(Planner):
    """A harness planner over a `PolicyStep` (`rapid_planner.policy.policy_step`): the scene of each step in, the
    step's global plan out; the scenario's own noise stream, re-seeded with `seed` at every `initialize`.

    :param load: builds the step (networks from the process-wide model cache); called at the first `initialize`.
    :param seed: seed of each scenario's noise stream.
    :param generator: a noise stream to continue instead of re-seeding one per scenario.
    """

    def __init__(self, load: Callable[[], PolicyStep], seed: int = 0,
                 generator: Optional[torch.Generator] = None) -> None:
        self._load, self.seed, self._fixed_generator = load, int(seed), generator
        self.step: Optional[PolicyStep] = None
        self._generator: Optional[torch.Generator] = None
        self.last: Optional[StepOutput] = None  # the last step's output (candidates, scores, timings)

    def name(self) -> str:
        return self.step.name if self.step is not None else "learned"

    def initialize(self, initialization: PlannerInitialization) -> None:
        if self.step is None:
            self.step = self._load()
        self._generator = self._fixed_generator or PolicyStep.generator(self.seed)

    def compute_plan(self, scene: Scene) -> np.ndarray:
        if self.step is None:
            raise RuntimeError(f"{type(self).__name__}.compute_plan called before initialize")
        self.last = self.step.plan([scene], [self._generator])
        return self.last.plans[0]

    def report(self) -> Dict[str, float]:
        return dict(self.last.timings) if self.last is not None else {}


class TeacherPlanner(LearnedPlanner):
    """The DiffusionPlanner teacher (official sampler; `policy_step.TeacherStep`), one model call a step.

    :param checkpoint: a teacher checkpoint (official folder / .pth, or ours); ignored when `teacher` is given.
    :param device: torch device (None: cuda when available).
    :param teacher: an already loaded `Teacher`.
    :param seed: seed of each scenario's noise stream.
    :param generator: a noise stream to continue across scenarios instead (the replay buffer's rollouts).
    """

    def __init__(self, checkpoint: Optional[str] = None, device: Optional[str] = None, teacher: Optional[Teacher] = None,
                 seed: int = 0, generator: Optional[torch.Generator] = None) -> None:
        if teacher is None and checkpoint is None:
            raise ValueError("TeacherPlanner needs a checkpoint (or a loaded teacher)")
        load = (lambda: TeacherStep(teacher)) if teacher is not None else (
            lambda: load_teacher_step(str(checkpoint), device))
        super().__init__(load, seed, generator)

    def name(self) -> str:
        return "teacher"


class RAPiDPlanner(LearnedPlanner):
    """RAPiD (`policy_step.RAPiDStep`): K student candidates in one batched pass, the critic picks one.

    :param teacher, student, critic: checkpoint paths (the critic may be None with selection "random" / "none").
    :param device: torch device (None: cuda when available).
    :param seed: seed of each scenario's noise stream (`DeployConfig.seed`).
    :param deploy_overrides: further `DeployConfig` fields (num_candidates, nfe, selection, clip, ...).
    """

    def __init__(self, teacher: str, student: str, critic: Optional[str] = None, device: Optional[str] = None,
                 seed: int = 0, **deploy_overrides) -> None:
        super().__init__(lambda: load_rapid_step(teacher, student, critic, device, **deploy_overrides), seed)

    def name(self) -> str:
        return "rapid"
