"""RAPiD deployment: 2-step consistency sampling of K candidates in one batch, critic best-of-K (paper Alg. 2).

    policy = RAPiDPolicy.from_checkpoints(teacher="ckpt/teacher", student="ckpt/student.pt", critic="ckpt/critic.pt")
    out = policy.plan(raw_features)          # dict of [B, ...] raw ego-frame features (one planning step per scene)
    out.ego_plan                             # [B, 80, 3] x, y (m), heading (rad) in the ego frame
    out.candidates, out.q, out.index         # [B, K, 80, 4] normalised, [B, K] critic values (or None), [B]
    out.timings                              # ms per stage: normalize, encoder, sampler, critic, total

One planning step (Alg. 2; method.md "Deployment"):

    s = E(o)                                               the teacher encoder, ONCE per step
    a_k = f_θ(σ_T z_k, T, s),  z_k ~ N(0, I), k = 1..K     all K candidates as one batch of K query tokens
    for t in the interior nodes of linspace(T, t_floor, NFE + 1):
        a_k = f_θ(α_t a_k + σ_t z'_k, t, s) - s(t) σ_t z'_k     re-noise with fresh z', decode again, remove the copy
                                                           of z' the skip path passes through (SKIP_NOISE; Alg. 2
                                                           itself, without the subtraction: skip_noise="keep")
    a_k = clip(a_k, ±ACTION_CLIP)                          (the paper's ±1: clip=1; see ACTION_CLIP)
    a* = argmax_k Q̄(s, a_k)                               selection "critic" (argmax and gather on the device)

Selections: "critic" (the deployed rule), "random" (a uniformly random candidate: the ablation that separates sampling
K from ranking them; the critic is not evaluated), "pdm" (the candidate the modified PDM scorer ranks first, PDM-Closed
style: the upper bound of any learned ranking; it needs the scene, so the policy returns the K candidates with index 0
and `policy_step.RAPiDStep` picks), "cascade" (the critic ranks the K as for "critic", then `RAPiDStep` scores its
`cascade_top` best on the scene with the same scorer and drives the scorer's pick: PDM selection at the cost of a few
plans' scoring instead of K) and "none" (a single candidate, K = 1, as the paper's "single" column;
`num_candidates` is ignored). Speed: the student decodes only the ego trajectory, its cross-attention keys and
values are computed once per step from the encoder output and shared by all K candidates and all NFE calls
(`ConsistencyStudent.context`), and nothing in the sampling loop reads a value back to the host. The only host syncs
of a step are the optional input-finiteness check (one, before the encoder) and, when `measure_time`, reading the
stage timers at the end (CUDA events; CPU perf_counter).

`compile_student`: the student's per-call network f_θ(x, t, s) runs through `torch.compile`, compiled and warmed up
when the policy is built (one planning step on an empty scene at batch 1 and the configured K, so no planning step pays
for it; another batch size compiles on its first step). `compile_critic` does the same for the critic's scoring of the
candidates (its state summary, the plan interactions, the Q heads: a few hundred small operations on CPU, which the
compiler fuses). Where compilation fails (no C++ compiler, an unsupported platform) the policy warns and runs that
part eagerly; `student_compiled` and `critic_compiled` say which.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from rapid_planner.diffusion import sample_consistency
from rapid_planner.diffusion.schedule import VPSchedule
from rapid_planner.features.diffusion_planner_features import FeatureConfig, empty_features, to_torch
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM
from rapid_planner.features.normalization import ego_plan_in_metres
from rapid_planner.models.critic import load_critic
from rapid_planner.models.student import ConsistencyStudent, StudentContext, load_student
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.teacher import Teacher

STAGES = ("normalize", "encoder", "sampler", "critic", "total")


@dataclass
class PlanOutput:
    """One planning step for a batch of B scenes."""

    ego_plan: Tensor  # [B, F, 3] x, y (m), heading (rad) in the ego frame
    candidates: Tensor  # [B, K, F, 4] clipped candidates in the normalised action space
    q: Optional[Tensor]  # [B, K] Q̄ of every candidate (selection "critic"), else None
    index: Tensor  # [B] the chosen candidate
    timings: Dict[str, float]  # milliseconds per stage (empty when measure_time is off)
    encoded: Mapping[str, Tensor]  # the teacher encoder's outputs for the B scenes (reused by diagnostics)


class StageTimer:
    """Wall-clock milliseconds per stage: CUDA events on a CUDA device (read once, at the end), else perf_counter."""

    def __init__(self, device: torch.device, enabled: bool = True):
        self.enabled = enabled
        self.cuda = enabled and device.type == "cuda"
        self.marks: List[Tuple[str, Any]] = []

    def mark(self, name: str) -> None:
        """Close the stage `name` (the first call, name "start", opens the step)."""
        if not self.enabled:
            return
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            self.marks.append((name, event))
        else:
            self.marks.append((name, time.perf_counter()))

    def result(self) -> Dict[str, float]:
        if not self.enabled or len(self.marks) < 2:
            return {}
        if self.cuda:
            self.marks[-1][1].synchronize()
            elapsed = lambda a, b: a.elapsed_time(b)  # noqa: E731
        else:
            elapsed = lambda a, b: (b - a) * 1e3  # noqa: E731
        out = {name: elapsed(prev, cur) for (_, prev), (name, cur) in zip(self.marks, self.marks[1:])}
        out["total"] = elapsed(self.marks[0][1], self.marks[-1][1])
        return out


GeneratorArg = Union[None, torch.Generator, Sequence[torch.Generator]]


class BatchNoise:
    """The sampling noise of a batch of B scenes, drawn on each generator's device (by convention the CPU) and moved
    to `device`: from one generator for the whole batch, or scene b's slice from generator b, so a scene's noise
    does not depend on the other scenes of its batch. Draws happen in the order the sampler consumes them."""

    def __init__(self, generator: Union[torch.Generator, Sequence[torch.Generator]], batch: int,
                 device: torch.device) -> None:
        self.per_scene = not isinstance(generator, torch.Generator)
        self.generators = list(generator) if self.per_scene else [generator]
        if self.per_scene and len(self.generators) != batch:
            raise ValueError(f"{len(self.generators)} generators for a batch of {batch} scenes")
        self.batch, self.device = int(batch), device

    def randn(self, shape: Sequence[int], dtype: torch.dtype) -> Tensor:
        """Unit Gaussian of `shape` (leading dimension B)."""
        if not self.per_scene:
            g = self.generators[0]
            return torch.randn(tuple(shape), generator=g, device=g.device, dtype=dtype).to(self.device)
        rest = tuple(shape[1:])
        return torch.cat([torch.randn((1,) + rest, generator=g, device=g.device, dtype=dtype)
                          for g in self.generators]).to(self.device)

    def randint(self, high: int) -> Tensor:
        """[B] uniform integers in [0, high)."""
        if not self.per_scene:
            g = self.generators[0]
            return torch.randint(high, (self.batch,), generator=g, device=g.device).to(self.device)
        return torch.cat([torch.randint(high, (1,), generator=g, device=g.device)
                          for g in self.generators]).to(self.device)


class RAPiDPolicy:
    """Teacher encoder + consistency student + critic, on one device, in eval mode (paper Alg. 2)."""

    def __init__(self, teacher: Any, student: ConsistencyStudent, critic: Optional[Any] = None,
                 config: Optional[DeployConfig] = None):
        self.config = config or DeployConfig()
        self.teacher = teacher
        self.device = teacher.device
        self.student = student.to(self.device).eval()
        self.critic = critic.to(self.device).eval() if critic is not None else None
        if self.config.uses_critic and self.critic is None:
            raise ValueError(f"selection {self.config.selection!r} needs a critic (pass critic=..., or "
                             f"selection='random' / 'pdm' / 'none')")
        if student.config.model_config.to_dict() != teacher.config.to_dict():
            raise ValueError("the student was built for a different teacher configuration than this teacher's")
        self.schedule: VPSchedule = student.schedule
        self.ts = self.config.time_grid(self.device)
        self.generator = torch.Generator(device="cpu")  # noise is drawn on the CPU (see BatchNoise)
        self.reset(self.config.seed)
        state = teacher.state_normalizer
        self._ego_mean = state.mean[0, 0].to(self.device)
        self._ego_std = state.std[0, 0].to(self.device)
        self._student_call: Any = self.student  # f_θ(x, t, ctx): the student, or its compiled forward
        self._critic_call: Any = self._critic_scores  # Q̄ of the candidates: eager, or compiled
        self.student_compiled = self.critic_compiled = False
        if self.config.compile_student:
            self._compile("student")
        if self.config.compile_critic and self.config.uses_critic:
            self._compile("critic")

    @classmethod
    def from_checkpoints(cls, teacher: Any, student: Any, critic: Any = None,
                         device: Union[str, torch.device] = "cpu", **deploy_overrides: Any) -> "RAPiDPolicy":
        """Load the three networks (paths; `teacher` may also be a `Teacher`) and build the policy."""
        teacher = teacher if isinstance(teacher, Teacher) else Teacher.from_checkpoint(teacher, device=device)
        student = student if isinstance(student, ConsistencyStudent) else load_student(student, device=device)
        if critic is not None and not isinstance(critic, torch.nn.Module):
            critic = load_critic(critic, device=device)
        return cls(teacher, student, critic, DeployConfig(**deploy_overrides))

    def _compile(self, part: str) -> None:
        """torch.compile the student's forward or the critic's scoring ("student" / "critic") and warm it up with one
        planning step on an empty scene (`compile_student`, `compile_critic` in the module docstring)."""
        attr, eager = ("_student_call", self.student) if part == "student" else ("_critic_call", self._critic_scores)
        try:
            setattr(self, attr, torch.compile(eager))
            raw = to_torch({k: v[None] for k, v in empty_features(FeatureConfig.from_model_config(
                self.teacher.config)).items()}, self.device)
            ego = torch.zeros(1, EGO_DYNAMICS_DIM, device=self.device) if self.needs_ego_dynamics else None
            self.plan(raw, torch.Generator(device="cpu").manual_seed(0), ego_dynamics=ego)
            setattr(self, f"{part}_compiled", True)
        except Exception as e:  # noqa: BLE001 - any compiler failure falls back to the eager network
            setattr(self, attr, eager)
            reason = (str(e).strip().splitlines() or [""])[0][:300]
            warnings.warn(f"RAPiDPolicy: compile_{part}: torch.compile of the {part} failed "
                          f"({type(e).__name__}: {reason}); running the {part} eagerly", RuntimeWarning, stacklevel=3)

    def reset(self, seed: Optional[int] = None) -> None:
        """Re-seed the noise generator (a new episode with the same seed replays the same noise)."""
        self.generator.manual_seed(self.config.seed if seed is None else int(seed))

    # ------------------------------------------------------------------ the step
    def _check_finite(self, raw: Mapping[str, Tensor]) -> None:
        floats = [(k, v) for k, v in raw.items() if isinstance(v, Tensor) and v.is_floating_point()]
        if not floats:
            return
        ok = torch.stack([torch.isfinite(v).all() for _, v in floats])
        if not bool(ok.all()):
            bad = [k for (k, _), good in zip(floats, ok.tolist()) if not good]
            raise ValueError(f"RAPiDPolicy.plan: inputs {bad} contain NaN or inf")

    def normalize(self, raw_features: Mapping[str, Tensor]) -> Dict[str, Tensor]:
        """Raw features -> normalised inputs on the device (shapes checked; finiteness if `check_finite`)."""
        raw = {k: v.to(self.device) if isinstance(v, Tensor) else v for k, v in raw_features.items()}
        self.teacher.model.check_inputs(raw)
        if self.config.check_finite:
            self._check_finite(raw)
        return self.teacher.observation_normalizer.normalize(raw)

    def sample(self, ctx: StudentContext, generator: GeneratorArg = None) -> Tensor:
        """K clipped candidates [B, K, F, 4] for each scene of the context: NFE batched student calls."""
        cfg = self.config
        draw = BatchNoise(self.generator if generator is None else generator, ctx.batch, self.device)
        shape = (ctx.batch, cfg.candidates, self.student.future_len, 4)
        dtype = torch.promote_types(ctx.route_encoding.dtype, torch.float32)  # noise never drawn in bf16 / fp16
        z = draw.randn(shape, dtype) * cfg.noise_scale
        sigma_t = self.schedule.sigma(self.ts[0]).to(dtype)
        noise = lambda x0: cfg.noise_scale * draw.randn(x0.shape, x0.dtype)  # noqa: E731
        skip = self.student.skip_weight if cfg.skip_noise == "cancel" else None
        call = self._student_call
        return sample_consistency(lambda x, t: call(x, t, ctx), sigma_t * z, self.ts, self.schedule,
                                  noise_sampler=noise, clip=cfg.clip, skip=skip)

    @property
    def needs_ego_dynamics(self) -> bool:
        """Whether `plan` needs the scenes' ego dynamics (a critic that reads them, a selection that evaluates it)."""
        config = getattr(self.critic, "config", None)
        return self.config.uses_critic and bool(getattr(config, "ego_dynamics", False))

    def select(self, encoded: Mapping[str, Tensor], candidates: Tensor, generator: GeneratorArg = None,
               ego_dynamics: Optional[Tensor] = None, raw: Optional[Mapping[str, Tensor]] = None
               ) -> Tuple[Tensor, Optional[Tensor]]:
        """(index [B], q [B, K] or None) by the configured rule; everything stays on the device. `ego_dynamics`
        [B, 6]: the scenes' `features.ego_dynamics`, for a critic that reads them; `raw`: the raw inputs, for a
        critic that reads plan interactions (`CriticConfig.interactions`)."""
        b, k = candidates.shape[:2]
        sel = self.config.selection
        if self.config.uses_critic:  # "cascade": the caller re-ranks the critic's best on the scenes
            ego = None if ego_dynamics is None else ego_dynamics.to(self.device)
            q = self._critic_call(encoded, ego, raw, candidates)
            return q.argmax(dim=-1), q
        if sel == "random":
            return BatchNoise(self.generator if generator is None else generator, b, self.device).randint(k), None
        return torch.zeros(b, dtype=torch.long, device=self.device), None

    def _critic_scores(self, encoded: Mapping[str, Tensor], ego_dynamics: Optional[Tensor],
                       raw: Optional[Mapping[str, Tensor]], candidates: Tensor) -> Tensor:
        """The critic's scores [B, K] of the candidates (what `select` ranks; compiled with `compile_critic`)."""
        return self.critic.q(self.critic.state_input(encoded, ego_dynamics, raw), candidates)

    def to_ego_plan(self, action: Tensor) -> Tensor:
        """Normalised ego future [..., F, 4] -> [..., F, 3] x, y (m) and heading atan2(sin, cos) (rad), ego frame."""
        return ego_plan_in_metres(action, self._ego_mean, self._ego_std)

    @torch.inference_mode()
    def plan(self, raw_features: Mapping[str, Tensor], generator: GeneratorArg = None,
             ego_dynamics: Optional[Tensor] = None) -> PlanOutput:
        """One planning step for B scenes: encode once, K candidates in one batch per NFE step, select, de-normalise.

        `generator`: one generator for the whole batch, a sequence of one per scene (scene b's noise then comes from
        generator b alone, whatever else is in the batch), or None (the policy's own, seeded by `reset`).
        `ego_dynamics` [B, 6]: the scenes' ego dynamics (`features.ego_dynamics`), needed when
        `needs_ego_dynamics`."""
        timer = StageTimer(self.device, self.config.measure_time)
        timer.mark("start")
        normalized = self.normalize(raw_features)
        timer.mark("normalize")
        encoded = self.teacher.encode(normalized)
        ctx = self.student.context(encoded)
        timer.mark("encoder")
        candidates = self.sample(ctx, generator)
        timer.mark("sampler")
        raw = None  # the raw inputs only for a critic that reads plan interactions (nothing added to other steps)
        if self.config.uses_critic and bool(getattr(getattr(self.critic, "config", None), "interactions", False)):
            raw = {k: v.to(self.device) for k, v in raw_features.items() if isinstance(v, Tensor)}
        index, q = self.select(encoded, candidates, generator, ego_dynamics, raw)
        best = candidates.gather(1, index.view(-1, 1, 1, 1).expand(-1, 1, *candidates.shape[2:])).squeeze(1)
        ego_plan = self.to_ego_plan(best)
        timer.mark("critic")
        return PlanOutput(ego_plan=ego_plan, candidates=candidates, q=q, index=index, timings=timer.result(),
                          encoded=encoded)

    def __repr__(self) -> str:
        c = self.config
        return (f"RAPiDPolicy(K={c.candidates}, nfe={c.nfe}, selection={c.selection!r}, device={self.device}, "
                f"student={self.student.parameterization})")
