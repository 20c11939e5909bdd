"""The learned planners of the closed-loop harness: thin wrappers of the one planning step of
`rapid_planner.policy.policy_step` (the devkit planners of `rapid_planner.nuplan.planners` wrap the same step)."""
from __future__ import annotations

from typing import Callable, Dict, Hashable, List, Optional, Sequence

import numpy as np
import torch

from rapid_planner.data.scene import Scene
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.policy.policy_step import PolicyStep, StepOutput, TeacherStep, load_rapid_step, load_teacher_step
from rapid_planner.scoring.pdm_selection import scene_selector_for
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
        return self.plan_batch([self], [scene])[0]

    def noise_state(self) -> Optional[torch.Tensor]:
        return None if self._generator is None else self._generator.get_state()

    def set_noise_state(self, state: Optional[torch.Tensor]) -> None:
        if state is not None and self._generator is not None:
            self._generator.set_state(state)

    def batch_key(self) -> Optional[Hashable]:
        """Planners whose steps run the same loaded model (the process-wide model cache) plan together."""
        return None if self.step is None else ("policy_step", type(self.step), id(self.step.model))

    @classmethod
    def plan_batch(cls, planners: Sequence["LearnedPlanner"], scenes: Sequence[Scene]) -> List[np.ndarray]:
        """One batched `PolicyStep.plan` for B scenarios: scene b with planner b's own noise stream, so its plan does
        not depend on the batch's other scenes (`policy_step`'s noise convention). Each planner keeps its own slice of
        the output in `last`, with the batch's stage timings divided by B (the amortised cost of one scene)."""
        if not planners:
            return []
        step = planners[0].step
        if step is None:
            raise RuntimeError(f"{type(planners[0]).__name__}.compute_plan called before initialize")
        if any(p.batch_key() != planners[0].batch_key() for p in planners):
            raise ValueError("plan_batch needs planners that share one policy step (the same batch_key)")
        out = step.plan(scenes, [p._generator for p in planners])
        batch = len(planners)
        timings = {k: v / batch for k, v in out.timings.items()}
        for b, planner in enumerate(planners):
            planner.last = StepOutput(
                plans=out.plans[b:b + 1], ego_plans=out.ego_plans[b:b + 1],
                candidates=None if out.candidates is None else out.candidates[b:b + 1],
                scores=None if out.scores is None else out.scores[b:b + 1],
                index=None if out.index is None else out.index[b:b + 1], timings=dict(timings, batch=float(batch)))
        return [out.plans[b] for b in range(batch)]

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

    :param teacher, student, critic: checkpoint paths (the critic may be None with selection "random" / "pdm" /
        "none"; "pdm" ranks the candidates on the scene, `scoring.pdm_selection`, "cascade" the critic's best few).
    :param device: torch device (None: cuda when available).
    :param seed: seed of each scenario's noise stream (`DeployConfig.seed`).
    :param deploy_overrides: further `DeployConfig` fields (num_candidates, nfe, selection, clip, ...).
    """

    def __init__(self, teacher: str, student: str, critic: Optional[str] = None, device: Optional[str] = None,
                 seed: int = 0, **deploy_overrides) -> None:
        deploy = DeployConfig(**deploy_overrides)  # the defaults of the fields not given, checked
        selector = scene_selector_for(deploy.selection, deploy.pdm_rules)
        super().__init__(lambda: load_rapid_step(teacher, student, critic, device, scene_selector=selector,
                                                 **deploy_overrides), seed)

    def name(self) -> str:
        return "rapid"
