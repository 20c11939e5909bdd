"""`rapid distill` (RAPiD Stage 3): reward-guided consistency distillation of the frozen teacher into a few-step student.

Discrete student (deployed; paper Sec. III-E, supplementary "Consistency Distillation: Full Formulation", Alg. 1
lines "Stage 3"). Per batch (s, a0), with the grid t_ε = t_0 < … < t_N = T (N = 20, uniform in log-SNR by default):

    n ~ U{0..N-1},  ε ~ N(0, I),  x_{n+1} = α_{n+1} a0 + σ_{n+1} ε
    x̂_n = α_n â0 + σ_n ε̂,  â0 = D_ψ(x_{n+1}, t_{n+1}, s),  ε̂ = (x_{n+1} - α_{n+1} â0)/σ_{n+1}    teacher DDIM, no grad
    L_CD  = w(t_n) d( f_θ(x_{n+1}, t_{n+1}, s), sg f_θ⁻(x̂_n, t_n, s) )       θ⁻: EMA target (μ = 0.999), eval mode
    L_DSM = d( f_θ(α_d a0 + σ_d ε_d, t_d, s), a0 ),  t_d ~ U(t_ε, t_max_anchor)                   low-noise anchor
    L_Q   = -E[ Q̄(s, clip(f_θ(σ_T z, T, s), ±1)) / mean|Q| ]                         critic guidance, running mean|Q|
            (`guidance_readout="two_step"`: Q̄ of the deployed 2-step readout instead, re-noise at t_1 and read out
             again, skip copy cancelled; the gradient flows through both student calls)
    L     = w_q L_Q + λ L_CD + w_dsm L_DSM

Warm start (ours; `init_steps`, default 500): the consistency-distillation recipe (Song et al. 2023) starts the
student at the teacher's denoiser, f_θ = D_ψ, which comes for free when both share one parameterisation. With the
boundary preconditioning (`preconditioning="boundary"`, the default: `models.student`) they nearly do: away from t_ε
f_θ ≈ F_θ, an x0 predictor reading x_t as the teacher does, and the warm start only teaches the ego-only network the
teacher's joint decode. With the paper's EDM preconditioning they do not: the student is c_skip x̃ + c_out F_θ(c_in x̃),
so F_θ with the teacher's weights is f_θ ≈ c_out D_ψ ≈ ½ D_ψ at high noise. For the first `init_steps` steps the loss
is therefore

    L_init = d( f_θ(x_n, t_n, s), D_ψ(x_n, t_n, s) ),  n ~ U{1..N},  x_n = α_n a0 + σ_n ε        (+ w_dsm L_DSM)

and the EMA target copies the student (μ = 0), so that L_CD starts from a student that already is the teacher's
denoiser on the grid (up to the noise its skip path copies, which no training removes: `policy.deploy_config.SKIP_NOISE`).

Noise floors: every logged loss term comes with its floor on the same draws (`<term>_floor`, `Distiller.noise_floor`):
the loss of a student whose network were exact but blind to the per-pose noise, i.e. the noise the skip paths copy.
In closed loop its effect on the synthetic splits stays within the scenario noise (see results/), so `init_steps` is
a choice, not an established gain.

d is the per-dimension Huber loss (δ = 1) summed over the 80 x 4 trajectory dims (`distance`; "squared" and the iCT
pseudo-Huber sqrt(||·||² + c²) - c are options). The teacher decodes the ego and its predicted neighbours jointly, so
its DDIM step runs on the joint trajectory (ego + neighbour futures from the data, the current states clean in slot 0,
as the teacher was trained); the student reads and predicts the ego slot only.

Continuous-time sibling (`student="scm"`, supplementary "Continuous-Time Student (sCM)"), TrigFlow t ∈ (0, π/2):

    log tan t ~ N(P_mean, P_std),  x_t = cos t a0 + sin t z,  teacher at VP τ = φ(t) (α_τ = cos t):
    v_t = (ε̂ - sin t x_t)/cos t  (= cos t ε̂ - sin t â0, the form computed: it does not divide by cos t)
    df_θ/dt = JVP of f_θ along (x_t, t) with tangent (v_t, 1)   (torch.func.jvp, no grad: θ⁻ = sg θ, no EMA)
    g = cos² t (v_t - σ_d F_θ⁻) - r cos t sin t (x_t + σ_d dF_θ⁻/dt)
      = cos t [(1 - r) cos t (v_t - σ_d F_θ⁻) + r df_θ/dt]              (f = cos t x_t - σ_d sin t F: the form computed)
    L_sCM = || F_θ - sg[F_θ + g/(||g|| + c)] ||²,  L_diff = || F_θ - (cos t z - sin t a0) ||²
    L = w_q L_Q + w_cons L_sCM + w_diff L_diff
    (x0 output: both terms × (σ_d sin t)², i.e. on f_θ: L_diff = || f_θ - a0 ||², same minimiser per t)

r is the sCM recipe's tangent warm-up (Lu & Song 2024): it rises linearly from 0 to 1 over `scm_warmup_steps`; at
r = 0 the target pulls F_θ toward the teacher's velocity v_t (f_θ toward the teacher's â0). F_θ is the student's
`trigflow_velocity`: with `scm_output="x0"` (default) the velocity implied by its preconditioned x0 predictor, so the
teacher-initialised student starts at the teacher (`models.student`).

Data: every sample of a `FeatureCache` (or any map-style dataset of the same dicts) holds the raw features and the
future targets (the cache's "future" [P, F, 4]: ego + neighbour slots, ego frame; `future_targets` documents the
accepted keys). The critic is optional (no critic: w_q has no effect).

Everything is seeded: the data order and every noise draw of step k derive from (seed, k), so a run resumed from
`last.pt` (written atomically every `save_every` steps) continues exactly as if never stopped. The loop, snapshots,
resume (refused when the configuration changed) and data parallelism are `trainer.Trainer`'s.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from rapid_planner.checkpoint import load_state_dict_strict
from rapid_planner.diffusion import ddim_step, eps_from_x0, sample_consistency, time_grid
from rapid_planner.diffusion.schedule import VPSchedule
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS
from rapid_planner.figures import pyplot, save_figure
from rapid_planner.models.critic import load_critic
from rapid_planner.models.student import (
    ConsistencyStudent,
    StudentContext,
    save_student,
    trigflow_time,
    vp_time,
)
from rapid_planner.teacher import Teacher
from rapid_planner.training.distillation_config import DISTANCES, DistillConfig
from rapid_planner.training.feature_cache import FeatureCache
from rapid_planner.training.trainer import Distributed, Stage, Trainer, columns, ema_update

# Fields that may differ when a run is continued from last.pt (everything else must match).
RESUMABLE_FIELDS = frozenset({"out", "steps", "device", "num_workers", "log_every", "save_every", "progress"})


# ---------------------------------------------------------------------------------------------- pieces of the loss
def distance(a: Tensor, b: Tensor, kind: str = "huber", delta: float = 1.0, c: Optional[float] = None) -> Tensor:
    """d(a, b) per sample [B] over all trailing dims: Huber (δ) summed, squared error summed, or pseudo-Huber."""
    diff = (a - b).flatten(1)
    if kind == "huber":
        return F.huber_loss(diff, torch.zeros_like(diff), reduction="none", delta=delta).sum(1)
    if kind == "squared":
        return diff.square().sum(1)
    if kind == "pseudo_huber":
        c = 0.00054 * math.sqrt(diff.shape[1]) if c is None else c
        return torch.sqrt(diff.square().sum(1) + c * c) - c
    raise ValueError(f"unknown distance {kind!r}; expected one of {DISTANCES}")


def consistency_grid(schedule: VPSchedule, num_intervals: int, t_eps: float, t_max: float, spacing: str = "logSNR",
                     device: Optional[torch.device] = None) -> Tensor:
    """The Stage-3 grid t_0 = t_ε < t_1 < … < t_N = T [N + 1], increasing (float64)."""
    return time_grid(schedule, num_intervals, t_max, t_eps, spacing, device=device).flip(0)


class RunningAbsMean:
    """The running mean |Q| that normalises the critic term (an EMA of the batch mean |Q|, first value = first batch)."""

    def __init__(self, momentum: float = 0.99):
        self.momentum = float(momentum)
        self.value: Optional[Tensor] = None

    def update(self, q: Tensor) -> Tensor:
        m = q.detach().abs().mean()
        self.value = m if self.value is None else self.momentum * self.value + (1.0 - self.momentum) * m
        return self.value

    def state(self) -> Optional[float]:
        return None if self.value is None else float(self.value)


def sample_scm_times(batch: int, p_mean: float, p_std: float, t_min: float, t_max: float,
                     generator: Optional[torch.Generator], device, dtype) -> Tensor:
    """TrigFlow times with log tan t ~ N(P_mean, P_std), clamped to [t_min, t_max]."""
    n = torch.randn(batch, generator=generator, device=device, dtype=dtype)
    return torch.atan(torch.exp(p_mean + p_std * n)).clamp(t_min, t_max)


def scm_tangent(student: ConsistencyStudent, x: Tensor, t: Tensor, v: Tensor, ctx: StudentContext) -> Tuple[Tensor, Tensor]:
    """(f_θ, df_θ/dt) at (x_t, t): forward-mode JVP of the TrigFlow f_θ along (x_t, t) with tangent (v_t, 1), no grad."""
    net = student.net
    previous = net.force_explicit_attention
    net.force_explicit_attention = True  # the fused attention kernels have no forward-mode derivative
    try:
        with torch.no_grad():
            return torch.func.jvp(lambda xx, tt: student.trigflow(xx, tt, ctx), (x, t), (v, torch.ones_like(t)))
    finally:
        net.force_explicit_attention = previous


# ---------------------------------------------------------------------------------------------- data
EGO_TARGET_KEYS = ("ego_agent_future", "ego_future")  # [B, F, 3 | 4] ego future (x, y, heading | cos, sin)
NEIGHBOR_TARGET_KEYS = ("neighbor_agents_future", "neighbors_future", "neighbor_future")  # [B, A, F, 3 | 4]
JOINT_TARGET_KEYS = ("future", "target", "joint_future")  # [B, P, F, 4] ego + predicted neighbours


def _as_cos_sin(x: Tensor, key: str) -> Tensor:
    if x.shape[-1] == 4:
        return x
    if x.shape[-1] == 3:
        return torch.cat([x[..., :2], torch.cos(x[..., 2:3]), torch.sin(x[..., 2:3])], dim=-1)
    raise ValueError(f"target '{key}' must end in 3 (x, y, heading) or 4 (x, y, cos, sin) values, got "
                     f"{tuple(x.shape)}")


def future_targets(batch: Mapping[str, Tensor], num_agents: int, future_len: int) -> Tensor:
    """The raw joint future [B, P, F, 4] (ego frame, x, y, cos, sin) of a batch: a joint key (`JOINT_TARGET_KEYS`), or
    an ego key (`EGO_TARGET_KEYS`) plus optionally a neighbour key (`NEIGHBOR_TARGET_KEYS`; missing or short
    neighbour slots are zero, i.e. absent, as in the teacher's training)."""
    for key in JOINT_TARGET_KEYS:
        if key in batch:
            x = _as_cos_sin(batch[key].float(), key)
            if x.ndim != 4 or x.shape[1] != num_agents or x.shape[2] != future_len:
                raise ValueError(f"target '{key}' must be [B, {num_agents}, {future_len}, 4], got {tuple(x.shape)}")
            return x
    ego_key = next((k for k in EGO_TARGET_KEYS if k in batch), None)
    if ego_key is None:
        raise KeyError(f"batch has no future target: expected one of {JOINT_TARGET_KEYS + EGO_TARGET_KEYS}, got keys "
                       f"{sorted(batch)}")
    ego = _as_cos_sin(batch[ego_key].float(), ego_key)
    if ego.ndim != 3 or ego.shape[1] != future_len:
        raise ValueError(f"target '{ego_key}' must be [B, {future_len}, 3|4], got {tuple(ego.shape)}")
    out = ego.new_zeros(ego.shape[0], num_agents, future_len, 4)
    out[:, 0] = ego
    nb_key = next((k for k in NEIGHBOR_TARGET_KEYS if k in batch), None)
    if nb_key is not None and num_agents > 1:
        nb = batch[nb_key].float()
        nb = _as_cos_sin(nb, nb_key)[:, : num_agents - 1, :future_len]
        missing = (nb[..., :2] == 0).all(-1, keepdim=True)
        out[:, 1: 1 + nb.shape[1], : nb.shape[2]] = torch.where(missing, torch.zeros_like(nb), nb)
    return out


class StepBatches:
    """Batch index lists for steps start, start+1, …: step k draws `batch_size` indices without replacement from a
    generator seeded by (seed, k), so any step's batch is reproducible without replaying the ones before; with
    `dist`, each process gets its rank-strided share."""

    def __init__(self, size: int, batch_size: int, seed: int, start: int, steps: int,
                 dist: Optional[Distributed] = None):
        if size < 1:
            raise ValueError("the dataset is empty")
        self.size, self.batch_size, self.seed, self.start, self.steps = size, batch_size, seed, start, steps
        self.dist = dist or Distributed()

    def __len__(self) -> int:
        return max(self.steps - self.start, 0)

    def __iter__(self) -> Iterator[List[int]]:
        for k in range(self.start, self.steps):
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + k)
            n = min(self.batch_size, self.size)
            yield self.dist.share(torch.randperm(self.size, generator=g)[:n].tolist())


# ---------------------------------------------------------------------------------------------- the trainer
class Distiller:
    """One optimiser step of Stage 3 at a time: `step(batch)` -> detached losses (gradients averaged over the
    processes of a data-parallel run, `dist`)."""

    def __init__(self, teacher: Any, student: ConsistencyStudent, config: DistillConfig, critic: Optional[Any] = None,
                 dist: Optional[Distributed] = None):
        self.config = cfg = config
        self.dist = dist or Distributed()
        self.teacher = teacher
        self.device = teacher.device
        self.student = student.to(self.device).train()
        if student.parameterization != cfg.student:
            raise ValueError(f"config.student is {cfg.student!r} but the student is {student.parameterization!r}")
        teacher.model.eval().requires_grad_(False)
        self.critic = critic.to(self.device).eval().requires_grad_(False) if critic is not None else None
        self.target = student.ema_copy() if cfg.student == "discrete" else None
        self.schedule = student.schedule
        self.grid = consistency_grid(self.schedule, cfg.num_intervals, cfg.t_eps, cfg.t_max, cfg.grid, self.device)
        self.optimizer = torch.optim.AdamW(self.student.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.q_scale = RunningAbsMean(cfg.q_scale_momentum)
        self.step_count = 0
        # TrigFlow times of the VP range [t_ε, T] (host floats, computed once: no sync per step)
        bounds = trigflow_time(torch.tensor([cfg.t_eps, cfg.t_max], dtype=torch.float64), self.schedule).tolist()
        self.scm_bounds: Tuple[float, float] = (bounds[0], bounds[1])

    # -------------------------------------------------------------- data
    @torch.no_grad()
    def prepare(self, batch: Mapping[str, Tensor]) -> Tuple[Dict[str, Tensor], Dict[str, Tensor], Tensor]:
        """Raw batch -> (normalised inputs, frozen teacher encoder outputs, normalised joint a0 [B, P, F, 4])."""
        c = self.teacher.config
        raw = {k: batch[k].to(self.device) for k in FEATURE_KEYS if k in batch}
        inputs = self.teacher.normalize(raw)
        encoded = self.teacher.encode(inputs)
        a0 = future_targets(batch, c.num_decoded_agents, c.future_len).to(self.device)
        return inputs, encoded, self.teacher.state_normalizer.normalize(a0)

    def teacher_x0(self, x_future: Tensor, t: Tensor, encoded: Mapping[str, Tensor], inputs: Mapping[str, Tensor]) -> Tensor:
        """The teacher's joint x0 prediction [B,P,F,4] for noisy futures x_future [B,P,F,4] at VP times t [B]."""
        x = torch.cat([encoded["current_states"][:, :, None].to(x_future.dtype), x_future], dim=2)
        return self.teacher.denoise(x, t, encoded, inputs)[:, :, 1:]

    # -------------------------------------------------------------- discrete losses
    def _d(self, a: Tensor, b: Tensor) -> Tensor:
        cfg = self.config
        return distance(a, b, cfg.distance, cfg.huber_delta, cfg.pseudo_huber_c)

    def noise_floor(self, eps: Tensor, t_online: Tensor, t_target: Optional[Tensor] = None) -> Tensor:
        """The loss [B] a student reaches whose network term is exact but blind to the per-pose noise ε [B,1,F,4]:
        only the noise the skip paths copy is left, d((c(t_online) - c(t_target)) ε, 0) with c = c_skip σ̃
        (`ConsistencyStudent.copied_noise`; c(t_target) = 0 when the target is noise-free, e.g. a0 or D_ψ). For L_CD
        the target f_θ⁻(x̂_n, t_n) carries c(t_n) ε̂, and ε̂ = ε + α_{n+1}(a0 - â0)/σ_{n+1} has the same per-pose
        noise ε."""
        c = self.student.copied_noise(t_online)
        if t_target is not None:
            c = c - self.student.copied_noise(t_target)
        c = c.to(eps.dtype)[:, None, None, None]
        return self._d(c * eps, torch.zeros_like(eps)).detach()

    def loss_cd(self, ctx: StudentContext, ctx_target: StudentContext, encoded, inputs, a0: Tensor,
                g: torch.Generator, floors: Optional[Dict[str, Tensor]] = None) -> Tensor:
        """L_CD on one adjacent grid pair per sample (teacher DDIM step and EMA target under no grad); with `floors`,
        its noise floor on the same draws goes to floors["cd"]."""
        b = a0.shape[0]
        n = torch.randint(self.config.num_intervals, (b,), generator=g, device=self.device)
        t_next, t_cur = self.grid[n + 1], self.grid[n]  # t_{n+1} > t_n, float64
        eps = torch.randn(a0.shape, generator=g, device=self.device, dtype=a0.dtype)
        x_next = self.schedule.add_noise(a0, eps, t_next)
        with torch.no_grad():
            x0_hat = self.teacher_x0(x_next, t_next.to(a0.dtype), encoded, inputs)
            x_cur = ddim_step(x_next, x0_hat, t_next, t_cur, self.schedule)  # joint, [B, P, F, 4]
            target = self.target(x_cur[:, :1], t_cur.to(a0.dtype), ctx_target)
        online = self.student(x_next[:, :1], t_next.to(a0.dtype), ctx)
        w = torch.ones_like(t_cur) if self.config.weighting == "uniform" else \
            (self.schedule.alpha(t_cur) / self.schedule.sigma(t_cur)) ** 2
        if floors is not None:
            floors["cd"] = (w.to(a0.dtype) * self.noise_floor(eps[:, :1], t_next, t_cur)).mean()
        return (w.to(a0.dtype) * self._d(online, target)).mean()

    def loss_init(self, ctx: StudentContext, encoded, inputs, a0: Tensor, g: torch.Generator,
                  floors: Optional[Dict[str, Tensor]] = None) -> Tensor:
        """L_init (warm start): f_θ(x_n, t_n) regressed onto the teacher's ego x0 prediction at grid nodes n ≥ 1
        (its noise floor to floors["init"])."""
        b = a0.shape[0]
        n = torch.randint(1, self.config.num_intervals + 1, (b,), generator=g, device=self.device)
        t = self.grid[n]
        eps = torch.randn(a0.shape, generator=g, device=self.device, dtype=a0.dtype)
        x = self.schedule.add_noise(a0, eps, t)
        with torch.no_grad():
            target = self.teacher_x0(x, t.to(a0.dtype), encoded, inputs)[:, :1]
        if floors is not None:
            floors["init"] = self.noise_floor(eps[:, :1], t).mean()
        return self._d(self.student(x[:, :1], t.to(a0.dtype), ctx), target).mean()

    def in_warm_start(self) -> bool:
        return self.config.student == "discrete" and self.step_count < self.config.init_steps

    def loss_anchor(self, ctx: StudentContext, a0_ego: Tensor, g: torch.Generator,
                    floors: Optional[Dict[str, Tensor]] = None) -> Tensor:
        """L_DSM: the student's readout at a low noise level t_d ~ U(t_ε, anchor_t_max) regressed to a0 (its noise
        floor to floors["anchor"])."""
        cfg = self.config
        b = a0_ego.shape[0]
        u = torch.rand(b, generator=g, device=self.device, dtype=torch.float64)
        t_d = cfg.t_eps + (cfg.anchor_t_max - cfg.t_eps) * u
        eps = torch.randn(a0_ego.shape, generator=g, device=self.device, dtype=a0_ego.dtype)
        x_d = self.schedule.add_noise(a0_ego, eps, t_d)
        if floors is not None:
            floors["anchor"] = self.noise_floor(eps, t_d).mean()
        return self._d(self.student(x_d, t_d.to(a0_ego.dtype), ctx), a0_ego).mean()

    def one_step_readout(self, ctx: StudentContext, shape: Sequence[int], g: torch.Generator) -> Tensor:
        """clip(f_θ(σ_T z, T, s), ±c) with c = `readout_clip` (the paper's ±1; see `policy.deploy_config.ACTION_CLIP` for why ours
        is wider), differentiable (zero gradient where the clip is active)."""
        z = torch.randn(tuple(shape), generator=g, device=self.device)
        t_max = torch.tensor(self.config.t_max, dtype=torch.float64, device=self.device)
        x = self.schedule.sigma(t_max).to(z.dtype) * z
        c = float(self.config.readout_clip)
        return self.student(x, t_max.to(z.dtype), ctx).clamp(-c, c)

    def two_step_readout(self, ctx: StudentContext, shape: Sequence[int], g: torch.Generator) -> Tensor:
        """The deployed NFE = 2 sample (`diffusion.sample_consistency` on linspace(T, t_floor, 3), the skip copy of the
        re-noise cancelled as `DeployConfig.skip_noise="cancel"`), clipped like `one_step_readout`, differentiable
        through both student calls."""
        cfg = self.config
        z = torch.randn(tuple(shape), generator=g, device=self.device)
        ts = torch.linspace(cfg.t_max, cfg.guidance_t_floor, 3, dtype=torch.float64, device=self.device)
        x = self.schedule.sigma(ts[0]).to(z.dtype) * z
        return sample_consistency(self.student.denoiser(ctx), x, ts, self.schedule, generator=g,
                                  skip=self.student.skip_weight, clip=float(cfg.readout_clip))

    def loss_q(self, ctx: StudentContext, encoded: Mapping[str, Tensor], shape: Sequence[int],
               g: torch.Generator, ego_dynamics: Optional[Tensor] = None,
               raw: Optional[Mapping[str, Tensor]] = None) -> Tuple[Tensor, Tensor]:
        """(L_Q, mean Q̄): -Q̄(s, a_gen) / running mean |Q̄| on the one-step readout (or the two-step one,
        `guidance_readout`). `ego_dynamics` [B, 6]: the batch's, for a critic that reads them; `raw`: the batch's raw
        inputs, for a critic that reads plan interactions."""
        if self.config.guidance_readout == "two_step":
            a_gen = self.two_step_readout(ctx, shape, g)
        else:
            a_gen = self.one_step_readout(ctx, shape, g)
        with torch.no_grad():
            s = self.critic.state_input(encoded, None if ego_dynamics is None else ego_dynamics.to(self.device),
                                        None if raw is None else {k: v.to(self.device) for k, v in raw.items()})
        q = self.critic.q(s, a_gen)
        scale = self.q_scale.update(q)
        return -(q / (scale + 1e-8)).mean(), q.detach().mean()

    # -------------------------------------------------------------- sCM losses
    def tangent_warmup(self) -> float:
        """r ∈ [0, 1] of the sCM tangent warm-up at the current step (1 when `scm_warmup_steps` = 0)."""
        n = self.config.scm_warmup_steps
        return 1.0 if n <= 0 else min(1.0, self.step_count / n)

    def loss_scm(self, ctx: StudentContext, encoded, inputs, a0: Tensor, g: torch.Generator,
                 floors: Optional[Dict[str, Tensor]] = None) -> Tuple[Tensor, Tensor, Tensor]:
        """(L_sCM, L_diff, mean ||g||) of the TrigFlow student. With `floors`, the noise floor of L_diff on the same
        draws goes to floors["diff"]: F_θ - v = (a0 - f_θ) / (σ_d sin t) = -c ε / sin t for a noise-blind network,
        c = `copied_noise` (cos t sin t for the velocity output, whose floor is ||cos t z||²; c_skip tan t for x0)."""
        cfg = self.config
        b = a0.shape[0]
        t = sample_scm_times(b, cfg.scm_p_mean, cfg.scm_p_std, *self.scm_bounds, g, self.device, torch.float64)
        z = torch.randn(a0.shape, generator=g, device=self.device, dtype=a0.dtype)
        cos, sin = torch.cos(t).to(a0.dtype)[:, None, None, None], torch.sin(t).to(a0.dtype)[:, None, None, None]
        x_t = cos * a0 + sin * z
        with torch.no_grad():
            tau = vp_time(t, self.schedule)
            x0_hat = self.teacher_x0(x_t, tau.to(a0.dtype), encoded, inputs)
            eps_hat = eps_from_x0(x_t, x0_hat, tau, self.schedule)
            v_t = (cos * eps_hat - sin * x0_hat)[:, :1]
            ctx_sg = StudentContext(ctx.route_encoding.detach(), ctx.ego_current.detach(),
                                    [k.detach() for k in ctx.keys], [v.detach() for v in ctx.values])
            f_sg, df_dt = scm_tangent(self.student, x_t[:, :1], t.to(a0.dtype), v_t, ctx_sg)
            r = self.tangent_warmup()
            if r < 1.0:  # σ_d F_θ⁻ = (cos t x_t - f_θ⁻) / sin t
                sigma_F = (cos * x_t[:, :1] - f_sg) / sin
                grad = cos * ((1.0 - r) * cos * (v_t - sigma_F) + r * df_dt)
            else:
                grad = cos * df_dt
            g_norm = grad.flatten(1).norm(dim=1)
        F_pred = self.student.trigflow_velocity(x_t[:, :1], t.to(a0.dtype), ctx)
        target = (F_pred + grad / (g_norm[:, None, None, None] + cfg.scm_tangent_c)).detach()
        v_true = (cos * z - sin * a0)[:, :1]
        # per-sample weight: 1 in F-space (the paper's, velocity output); (σ_d sin t)² for the x0 output, i.e. both
        # terms measured on f_θ = cos t x_t - σ_d sin t F_θ (F_θ - v = (a0 - f_θ) / (σ_d sin t) would weigh the
        # x0 predictor's error by 1 / sin² t, without bound as t → 0)
        w = torch.ones_like(t) if self.student.outputs_velocity else (self.student.sigma_data * torch.sin(t)) ** 2
        w = w.to(a0.dtype)
        l_scm = (w * (F_pred - target).square().flatten(1).sum(1)).mean()
        l_diff = (w * (F_pred - v_true).square().flatten(1).sum(1)).mean()
        if floors is not None:
            c = (self.student.copied_noise(tau) / torch.sin(t)).to(a0.dtype)[:, None, None, None]
            floors["diff"] = (w * (c * z[:, :1]).square().flatten(1).sum(1)).mean().detach()
        return l_scm, l_diff, g_norm.mean()

    # -------------------------------------------------------------- one step
    def losses(self, batch: Mapping[str, Tensor], g: torch.Generator) -> Dict[str, Tensor]:
        """Every loss term of one batch ("loss" = the weighted total, with gradient)."""
        cfg = self.config
        inputs, encoded, a0 = self.prepare(batch)
        ctx = self.student.context(encoded)
        out: Dict[str, Tensor] = {}
        floors: Dict[str, Tensor] = {}
        if self.in_warm_start():
            out["init"] = self.loss_init(ctx, encoded, inputs, a0, g, floors)
            out["anchor"] = self.loss_anchor(ctx, a0[:, :1], g, floors)
            out["loss"] = out["init"] + cfg.w_dsm * out["anchor"]
            out.update({f"{k}_floor": v for k, v in floors.items()})
            return out
        if cfg.student == "discrete":
            with torch.no_grad():
                ctx_target = self.target.context(encoded)
            out["cd"] = self.loss_cd(ctx, ctx_target, encoded, inputs, a0, g, floors)
            out["anchor"] = self.loss_anchor(ctx, a0[:, :1], g, floors)
            out.update({f"{k}_floor": v for k, v in floors.items()})
            total = cfg.w_cd * out["cd"] + cfg.w_dsm * out["anchor"]
        else:
            out["scm"], out["diff"], out["tangent_norm"] = self.loss_scm(ctx, encoded, inputs, a0, g)
            out["tangent_r"] = torch.tensor(self.tangent_warmup())
            total = cfg.w_cons * out["scm"] + cfg.w_diff * out["diff"]
        if self.critic is not None and cfg.w_q != 0.0:
            raw = {k: batch[k] for k in FEATURE_KEYS if k in batch}
            out["q_loss"], out["q_mean"] = self.loss_q(ctx, encoded, a0[:, :1].shape, g, batch.get("ego_dynamics"),
                                                       raw)
            total = total + cfg.w_q * out["q_loss"]
        out["loss"] = total
        return out

    def learning_rate(self, step: int) -> float:
        cfg = self.config
        return cfg.lr * min(1.0, (step + 1) / max(cfg.warmup_steps, 1))

    def step(self, batch: Mapping[str, Tensor]) -> Dict[str, Tensor]:
        """One optimiser step (+ EMA update); noise of step k seeded by (seed, k). Returns detached losses."""
        cfg = self.config
        seed = self.dist.seed(cfg.seed * 1_000_003 + self.step_count + 7)
        g = torch.Generator(device=self.device).manual_seed(seed)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate(self.step_count)
        self.student.train()
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):  # dropout masks use the global generator: seed it per step
            torch.manual_seed(seed)
            out = self.losses(batch, g)
            self.optimizer.zero_grad(set_to_none=True)
            out["loss"].backward()
        self.dist.average_gradients(self.student.parameters())
        if cfg.grad_clip > 0:
            out["grad_norm"] = torch.nn.utils.clip_grad_norm_(self.student.parameters(), cfg.grad_clip)
        self.optimizer.step()
        if self.target is not None:  # during the warm start the target copies the student
            ema_update(self.target, self.student, 0.0 if self.in_warm_start() else cfg.ema_decay)
        self.step_count += 1
        return {k: v.detach() for k, v in out.items()}

    # -------------------------------------------------------------- resume
    def state_dict(self) -> Dict[str, Any]:
        """Student, EMA target, optimiser, step and running mean |Q|: everything `load_state_dict` continues from."""
        state = {"student": self.student.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "step": self.step_count, "q_scale": self.q_scale.state()}
        if self.target is not None:
            state["target"] = self.target.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any], source: str) -> None:
        load_state_dict_strict(self.student, state["student"], f"{source} (student)")
        if self.target is not None:
            load_state_dict_strict(self.target, state["target"], f"{source} (EMA target)")
        self.optimizer.load_state_dict(state["optimizer"])
        self.step_count = int(state["step"])
        q = state["q_scale"]
        self.q_scale.value = None if q is None else torch.tensor(float(q), device=self.device)


# ---------------------------------------------------------------------------------------------- the command
def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def collate(samples: Sequence[Mapping[str, Any]]) -> Dict[str, Tensor]:
    """Stack the tensor entries of the samples (other entries, e.g. metadata strings, are dropped)."""
    first = samples[0]
    out = {}
    for key, value in first.items():
        if isinstance(value, Tensor):
            out[key] = torch.stack([s[key] for s in samples])
        elif hasattr(value, "__array__") and not isinstance(value, (str, bytes)):
            out[key] = torch.stack([torch.as_tensor(s[key]) for s in samples])
    return out


def plot_history(history: Mapping[str, Sequence[float]], steps: Sequence[int], path: Path) -> Path:
    """Loss curves (one panel per logged series, log-scale where positive) as a PNG."""
    names = [k for k in history if any(v is not None for v in history[k])]
    cols = min(3, max(len(names), 1))
    rows = max(1, math.ceil(len(names) / cols))
    fig, axes = pyplot().subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        xs, values = zip(*[(x, v) for x, v in zip(steps, history[name]) if v is not None])
        ax.plot(xs, values, lw=1)
        if all(v > 0 for v in values):
            ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel("step")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, path, dpi=110)


class DistillStage(Stage):
    """Stage 3 as a `trainer.Stage`: step k's batch from `StepBatches`, one `Distiller.step` per step."""

    name = "distill"

    def __init__(self, distiller: Distiller, dataset: Any, out: Path, dist: Distributed):
        self.distiller, self.dataset, self.out, self.dist = distiller, dataset, out, dist
        self.label = f"distill ({distiller.config.student})"
        self._batches: Optional[Iterator[Any]] = None

    def _loader(self, start: int) -> Iterator[Any]:
        cfg, dataset = self.distiller.config, self.dataset
        batches = StepBatches(len(dataset), cfg.batch_size, cfg.seed, start, cfg.steps, self.dist)
        if hasattr(dataset, "batch") and cfg.num_workers == 0:  # FeatureCache: gather whole batches from its shards
            keys = tuple(k for k in FEATURE_KEYS + ("future",) if k in dataset[0])
            return (dataset.batch(indices, keys) for indices in batches)
        return iter(torch.utils.data.DataLoader(dataset, batch_sampler=batches, collate_fn=collate,
                                                num_workers=cfg.num_workers))

    def batch(self, step: int) -> Any:
        if self._batches is None:  # one loader from the first step of this run on (workers prefetch ahead)
            self._batches = self._loader(step)
        return next(self._batches)

    def train_step(self, batch: Any) -> Dict[str, Tensor]:
        return self.distiller.step(batch)

    def postfix(self, means: Mapping[str, float]) -> Dict[str, str]:
        return {k: f"{v:.3g}" for k, v in means.items() if k in ("loss", "init", "cd", "scm", "q_mean")}

    def state_dict(self) -> Dict[str, Any]:
        return self.distiller.state_dict()

    def load_state_dict(self, state: Mapping[str, Any], source: str) -> None:
        self.distiller.load_state_dict(state, source)

    def history(self, points: List[Dict[str, Any]]) -> Dict[str, Any]:
        return {"steps": [p["step"] for p in points], **columns(points)}

    def plot(self, points: List[Dict[str, Any]]) -> None:
        plot_history(columns(points), [p["step"] for p in points], self.out / "loss_curves.png")


def distill(config: DistillConfig, dataset: Optional[Any] = None, teacher: Optional[Any] = None,
            critic: Optional[Any] = None, student: Optional[ConsistencyStudent] = None,
            resume: bool = True) -> Path:
    """Run Stage 3 and write `<out>/student.pt`; returns its path. `dataset`, `teacher`, `critic` and `student` default
    to the config's paths (FeatureCache, teacher and critic checkpoints, a student initialised from the teacher)."""
    cfg = config
    dist = Distributed.from_env(resolve_device(cfg.device))
    device = dist.device(resolve_device(cfg.device))
    torch.manual_seed(cfg.seed)
    if teacher is None:

        if not cfg.teacher:
            raise ValueError("distill: no teacher checkpoint given (--teacher)")
        teacher = Teacher.from_checkpoint(cfg.teacher, device=device)
    if critic is None and cfg.critic:

        critic = load_critic(cfg.critic, device=teacher.device)
    if dataset is None:

        if not cfg.cache:
            raise ValueError("distill: no feature cache given (--cache)")
        dataset = FeatureCache(cfg.cache)
    if student is None:
        dropout = cfg.dropout if cfg.dropout is not None else (None if cfg.student == "discrete" else 0.0)
        student = ConsistencyStudent.from_teacher(teacher, cfg.student, dropout=dropout,
                                                  preconditioning=cfg.preconditioning, skip_sigma=cfg.skip_sigma,
                                                  scm_output=cfg.scm_output, output_basis=cfg.student_output_basis)
    distiller = Distiller(teacher, student, cfg, critic, dist)

    out = Path(cfg.out)
    stage = DistillStage(distiller, dataset, out, dist)
    trainer = Trainer(stage, out, total_steps=cfg.steps, config=cfg.to_dict(), resumable=RESUMABLE_FIELDS,
                      history_file="history.json", log_every=cfg.log_every, save_every=cfg.save_every,
                      progress=cfg.progress, device=distiller.device, dist=dist, restart_hint="--restart")
    if resume:
        trainer.resume()
    trainer.run()
    if not dist.main:
        return out / "student.pt"
    history = columns(trainer.points)
    teacher_info = {"teacher": str(cfg.teacher or getattr(teacher, "source", "") or ""),
                    "teacher_config": teacher.config.to_dict()}
    metadata = {**teacher_info, "critic": cfg.critic, "steps": distiller.step_count, "distill_config": cfg.to_dict(),
                "final_losses": {k: next(x for x in reversed(v) if x is not None) for k, v in history.items()
                                 if any(x is not None for x in v)}}
    normalizers = (teacher.observation_normalizer, teacher.state_normalizer)
    return save_student(out / "student.pt", distiller.student, metadata, normalizers)
