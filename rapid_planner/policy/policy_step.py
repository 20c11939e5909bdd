"""One planning step of a learned planner, shared by every caller: Scenes → global-frame plans.

    step = load_rapid_step(teacher=..., student=..., critic=..., device="cpu")   # or load_teacher_step(checkpoint)
    generators = [step.generator(seed) for _ in scenes]          # one noise stream per scenario
    out = step.plan(scenes, generators)                          # B scenes in one batched model call
    out.plans, out.ego_plans                                     # [B, F, 3] global / ego frame, float64
    out.candidates, out.scores, out.index                        # RAPiD: [B, K, F, 4], [B, K] Q̄ or None, [B]
    out.timings                                                  # ms: feature_ms, inference_ms, and model stages

The step is: Scene ─build_features→ raw tensors [B, ...] on the model's device ─model→ ego-frame plan [B, F, 3]
(F = the model config's `future_len` at `timing.PLAN_DT_S`) ─ego_to_global→ global rear-axle poses. The closed-loop
harness planners (`sim.planner`), the nuplan-devkit planners (`nuplan.planners`) and the replay buffer's teacher
rollout wrap it; they add only their own input / output conversion.

Noise convention (one for every caller and device): all sampling noise of a scene is drawn on the CPU from that
scene's own `torch.Generator` (CPU), in the order the sampler consumes it, and then moved to the model's device.
So the same seed gives the same noise — and on one device the same plan — in the harness and under the devkit, on
CPU and on CUDA, and a scene's plan does not depend on which other scenes share its batch.
"""
from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from rapid_planner.allocator import tune_malloc
from rapid_planner.data.scene import Scene
from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch
from rapid_planner.features.ego_dynamics import ego_dynamics_batch
from rapid_planner.geometry.frames import ego_to_global
from rapid_planner.policy import model_cache
from rapid_planner.policy.deploy_config import SCENE_SELECTIONS
from rapid_planner.teacher import Teacher

Generators = Optional[Sequence[Optional[torch.Generator]]]
EGO_DYNAMICS_KEY = "ego_dynamics"  # RAPiD's raw inputs carry the scenes' ego dynamics under it for a critic that reads them


@dataclass
class StepOutput:
    """One planning step for B scenes."""

    plans: np.ndarray  # [B, F, 3] float64 rear-axle x, y, heading in the GLOBAL frame at t = dt … F·dt
    ego_plans: np.ndarray  # [B, F, 3] float64 the same plans in each scene's ego frame
    candidates: Optional[Tensor] = None  # [B, K, F, 4] RAPiD's candidates (normalised action space), else None
    scores: Optional[Tensor] = None  # [B, K] the critic's Q̄ ("critic", "cascade") or PDM score ("pdm") per candidate, else None
    index: Optional[Tensor] = None  # [B] the chosen candidate (RAPiD), else None
    timings: Dict[str, float] = field(default_factory=dict)  # ms: feature_ms, inference_ms, and the model's stages


class PolicyStep(abc.ABC):
    """Scenes → features → model → plans in the global frame, with timings (batched over scenes)."""

    name: str = "learned"  # planner name results are filed under

    def __init__(self, model: Any, teacher: Teacher) -> None:
        self.model = model
        self.teacher = teacher
        self.device = teacher.device
        self.feature_config = FeatureConfig.from_model_config(teacher.config)
        self.future_len = int(teacher.config.future_len)

    @staticmethod
    def generator(seed: int) -> torch.Generator:
        """A scenario's noise stream: a CPU generator seeded with `seed` (see the module's noise convention)."""
        return torch.Generator(device="cpu").manual_seed(int(seed))

    def features(self, scenes: Sequence[Scene]) -> Dict[str, Tensor]:
        """Raw ego-frame feature tensors [B, ...] of the scenes, on the model's device."""
        return to_torch(build_features_batch(scenes, self.feature_config), self.device)

    @abc.abstractmethod
    def infer(self, raw: Dict[str, Tensor], generators: Generators) -> StepOutput:
        """The model on raw features: a `StepOutput` with `ego_plans` filled (and `plans` still empty)."""

    def plan(self, scenes: Sequence[Scene], generators: Generators = None) -> StepOutput:
        """One planning step for the scenes, each with its own generator (None: torch's global CPU generator)."""
        if generators is not None and len(generators) != len(scenes):
            raise ValueError(f"{self.name}: {len(scenes)} scenes but {len(generators)} generators")
        t0 = time.perf_counter()
        raw = self.features(scenes)
        t1 = time.perf_counter()
        out = self.infer(raw, generators)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t2 = time.perf_counter()
        ego = out.ego_plans
        if ego.shape != (len(scenes), self.future_len, 3) or not np.isfinite(ego).all():
            raise RuntimeError(f"{self.name}: the model returned plans of shape {ego.shape} (expected "
                               f"({len(scenes)}, {self.future_len}, 3)) or with non-finite values")
        out.plans = np.stack([ego_to_global(p, s.ego.current) for p, s in zip(ego, scenes)])
        out.timings = {"feature_ms": 1e3 * (t1 - t0), "inference_ms": 1e3 * (t2 - t1), **out.timings}
        return out


def _to_numpy(plan: Tensor) -> np.ndarray:
    return plan.detach().to("cpu", torch.float64).numpy()


class TeacherStep(PolicyStep):
    """The DiffusionPlanner teacher with its official sampler (DPM-Solver++(2M), 10 steps + denoise-to-zero)."""

    name = "teacher"

    def __init__(self, teacher: Teacher) -> None:
        super().__init__(teacher, teacher)

    def noise(self, generators: Generators, batch: int) -> Optional[Tensor]:
        """Unit Gaussian [B, P, F, 4] on the CPU, scene b's slice from generator b (None: the global generator)."""
        if generators is None:
            return self.teacher.noise(batch, None)
        return torch.cat([self.teacher.noise(1, g) for g in generators])

    @torch.no_grad()
    def infer(self, raw: Dict[str, Tensor], generators: Generators) -> StepOutput:
        batch = next(iter(raw.values())).shape[0]
        plan = self.teacher.plan(raw, noise=self.noise(generators, batch))
        return StepOutput(plans=np.empty(0), ego_plans=_to_numpy(plan))


# scene_selector(scenes, ego-frame candidates [B, K, F, 3] float64) -> (index [B] int, scores [B, K]): a selection
# that needs the scenes (selections "pdm" and "cascade": `scoring.pdm_selection.pdm_selector`)
SceneSelector = Callable[[Sequence[Scene], np.ndarray], Tuple[np.ndarray, np.ndarray]]


class RAPiDStep(PolicyStep):
    """RAPiD (paper Alg. 2, `deploy.RAPiDPolicy`): encode once, K student candidates in one batch, critic argmax.

    With a `scene_selector` (selection "pdm") the K candidates are re-ranked on the scenes after the policy's pass:
    `index`, `scores`, `plans` and `ego_plans` are the selector's, its time is `pdm_ms` in the timings and is part of
    `inference_ms`. Selection "cascade" hands the selector only the critic's `cascade_top` best candidates of each
    scene (`cascade_candidates`) and drives its pick among them; `scores` stay the critic's Q̄ of all K."""

    name = "rapid"

    def __init__(self, policy: RAPiDPolicy, scene_selector: Optional[SceneSelector] = None) -> None:
        super().__init__(policy, policy.teacher)
        if policy.config.selection in SCENE_SELECTIONS and scene_selector is None:
            raise ValueError(f"selection {policy.config.selection!r} ranks the candidates on the scenes: pass "
                             f"scene_selector= (scoring.pdm_selection.pdm_selector(); the harness and devkit "
                             f"planners do)")
        self.scene_selector = scene_selector

    def features(self, scenes: Sequence[Scene]) -> Dict[str, Tensor]:
        """The raw features, plus "ego_dynamics" [B, 6] when the critic reads them (`RAPiDPolicy.needs_ego_dynamics`)."""
        raw = super().features(scenes)
        if self.model.needs_ego_dynamics:
            raw[EGO_DYNAMICS_KEY] = torch.from_numpy(ego_dynamics_batch(scenes)).to(self.device)
        return raw

    def plan(self, scenes: Sequence[Scene], generators: Generators = None) -> StepOutput:
        out = super().plan(scenes, generators)
        if self.scene_selector is None:
            return out
        t0 = time.perf_counter()
        ego = _to_numpy(self.model.to_ego_plan(out.candidates))  # [B, K, F, 3]
        rows = np.arange(len(scenes))
        if self.model.config.selection == "cascade":
            top = cascade_candidates(_to_numpy(out.scores), self.model.config.cascade_top)  # [B, m]
            picked, _ = self.scene_selector(scenes, ego[rows[:, None], top])
            index = top[rows, picked]
        else:
            index, scores = self.scene_selector(scenes, ego)
            out.scores = torch.as_tensor(scores)
        out.ego_plans = ego[rows, index]
        out.plans = np.stack([ego_to_global(p, s.ego.current) for p, s in zip(out.ego_plans, scenes)])
        out.index = torch.as_tensor(index)
        ms = 1e3 * (time.perf_counter() - t0)
        out.timings.update(pdm_ms=ms, inference_ms=out.timings.get("inference_ms", 0.0) + ms)
        return out

    def infer(self, raw: Dict[str, Tensor], generators: Generators) -> StepOutput:
        ego = raw.get(EGO_DYNAMICS_KEY)
        if ego is not None:  # not a model input: passed on its own
            raw = {k: v for k, v in raw.items() if k != EGO_DYNAMICS_KEY}
        out = self.model.plan(raw, generator=generators, ego_dynamics=ego)
        stages = {k: float(v) for k, v in (out.timings or {}).items()}
        return StepOutput(plans=np.empty(0), ego_plans=_to_numpy(out.ego_plan), candidates=out.candidates,
                          scores=out.q, index=out.index, timings=stages)


def cascade_candidates(q: np.ndarray, top: int) -> np.ndarray:
    """Indices [B, m] of the m = min(top, K) candidates with the highest critic values q [B, K], best first (the
    first of equal ones first): what selection "cascade" hands the scorer."""
    m = min(int(top), q.shape[1])
    return np.argsort(-q, axis=1, kind="stable")[:, :m]


# ------------------------------------------------------------------------------------------------ loading
def load_teacher_step(checkpoint: str, device: Optional[str] = "auto",
                      state_dict_key: str = "ema_state_dict") -> TeacherStep:
    """The teacher step of a checkpoint, its network loaded once per (checkpoint, key, device) per process (and the
    process's allocator tuned for planning steps, `allocator.tune_malloc`)."""
    tune_malloc()
    device = model_cache.resolve_device(device)
    key = ("teacher", model_cache.path_key(checkpoint), state_dict_key, device)
    teacher = model_cache.cached(key, lambda: Teacher.from_checkpoint(checkpoint, device=device,
                                                                      state_dict_key=state_dict_key))
    return TeacherStep(teacher)


def load_rapid_step(teacher: str, student: str, critic: Optional[str] = None, device: Optional[str] = "auto",
                    scene_selector: Optional[SceneSelector] = None, **deploy_overrides: Any) -> RAPiDStep:
    """The RAPiD step of three checkpoints and `DeployConfig` overrides, its networks loaded once per process.

    The teacher network is the one `load_teacher_step` caches (teacher baseline and RAPiD share it). The deploy
    `seed` is the seed of each scenario's noise stream (the caller's generators), not part of the loaded policy:
    policies that differ only in it share one cache entry. Tunes the process's allocator (`allocator.tune_malloc`).
    `scene_selector`: the scene-level pick of selection "pdm" (see `RAPiDStep`).
    """
    tune_malloc()
    device = model_cache.resolve_device(device)
    overrides = {k: v for k, v in deploy_overrides.items() if k != "seed"}
    paths = tuple(None if p is None else model_cache.path_key(p) for p in (teacher, student, critic))
    key = ("rapid", paths, tuple(sorted(overrides.items())), device)
    policy = model_cache.cached(key, lambda: RAPiDPolicy.from_checkpoints(
        teacher=load_teacher_step(teacher, device).teacher, student=student, critic=critic, device=device,
        **overrides))
    return RAPiDStep(policy, scene_selector)
