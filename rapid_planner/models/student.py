"""The consistency student f_θ(a_t, t, s) of RAPiD Stage 3 and its continuous-time (TrigFlow / sCM) sibling.

Discrete student (deployed). On the teacher's VP process write x̃ = x_t / α_t = a0 + σ̃ ε, σ̃ = σ_t / α_t. Two
preconditionings (`StudentConfig.preconditioning`):

- "boundary" (default, ours): the skip is confined to the consistency boundary, as in the original consistency-model
  parameterisation (Song et al. 2023, Appendix C: c_skip = σ_d² / ((t - ε)² + σ_d²) with σ_d small against the noise
  range), and F_θ is an x0 predictor that reads x_t exactly as the teacher's DiT does:

      c_skip = σ_b² / (σ̃² + σ_b²),   c_out = 1 - c_skip,   f_θ(x_t, t, s) = c_skip x̃ + c_out F_θ(x_t, t, s)

  with σ_b = `skip_sigma` a few times σ̃(t_ε). Away from the boundary f_θ ≈ F_θ, so a teacher-initialised student
  starts as the teacher's denoiser, and the per-pose noise ε that the skip path copies into f_θ (and into every
  distillation target) is c_skip σ̃ ε, negligible except next to t_ε.
- "edm" (the paper's; supplementary "Student Parameterization (EDM Preconditioning)", the ablation), σ_d = 0.5:

      c_skip = σ_d² / (σ̃² + σ_d²)          c_out = σ̃ σ_d / sqrt(σ̃² + σ_d²)          c_in = 1 / sqrt(σ̃² + σ_d²)
      f_θ(x_t, t, s) = c_skip x̃ + c_out F_θ(c_in x̃, t, s)

  Over most of the grid c_skip ≈ 1, so f_θ carries σ̃ ε of per-pose white noise, which F_θ cannot cancel: it reads
  the whole plan as one token through a bottleneck narrower than the plan, and its cross-attention replaces the
  hidden state.

Both give c_skip = 1, c_out = 0 at t = 0 (σ_0 = 0 exactly): f_θ(x, 0) = x exactly (the consistency boundary
condition).

TrigFlow student (`parameterization="scm"`, supplementary "Continuous-Time Student (sCM)"): x_t = cos t · a0 + sin t · z,
σ_d = 1, f_θ(x_t, t, s) = cos t · x_t - sin t · F_θ(x_t, t, s), again f_θ(x, 0) = x exactly. Two outputs
(`StudentConfig.scm_output`):

- "x0" (default, ours): F_θ is the velocity implied by a preconditioned x0 predictor D_θ,

      F_θ(x_t, t) = (cos t · x_t - D_θ(x_t, t)) / (σ_d sin t),   so   f_θ(x_t, t) = D_θ(x_t, t),

  with D_θ the discrete student's c_skip x̃ + c_out N_θ(c_in x̃, φ(t)) at x̃ = x_t / cos t, σ̃ = tan t and the VP time
  φ(t) (α_φ(t) = cos t). The TrigFlow sample at t is the VP sample at φ(t) (σ_d = 1), so this student is the discrete
  one read in TrigFlow time, starts as the teacher's denoiser (its implied velocity is the teacher's: the velocity
  of the PF-ODE, cos t ε̂ - sin t â0 = (cos t x_t - â0) / sin t), and only the objective differs.
- "velocity" (the paper's; students saved before `scm_output` existed): F_θ = N_θ(x_t / σ_d, φ(t)) is the velocity
  itself. A teacher-initialised N_θ predicts x0, not a velocity, so at initialisation f_θ points backwards.

Spline head (`StudentConfig.output_basis` = M > 0, x0 predictors only): the network's plan is projected on M clamped
cubic B-splines over the horizon, D_θ = c_skip x̃ + c_out P N_θ(c_in x̃), P = B B⁺ (`geometry.spline_basis`). Expert
futures lie in that span to millimetres, pose-to-pose jitter does not, so N_θ cannot return the per-pose noise it
reads in x_t, nor follow a jagged guidance gradient pose by pose (Pᵀ = P filters it). The skip term is left as is, so
the boundary condition holds exactly; P is a fixed buffer, not a weight, and M = 0 (the default) leaves N_θ free.

Both students expose the same VP-time call `student(x, t_vp, context)` (a VP sample at τ is the TrigFlow sample at
t = arctan(σ_τ / α_τ)), so the deployment sampler and the distillation code treat them alike; `trigflow(x, t,
context)` is the sCM-native call and `trigflow_velocity` its F_θ.

F_θ is the teacher's DiT decoder, initialised from the teacher's weights (`ConsistencyStudent.from_teacher`), with
three choices of ours, all for deployment speed:
- Ego only. The student decodes one token per candidate: the ego row [current state, 80 future states]. The
  neighbour slots the teacher decodes jointly are dropped: the student's self-attention sees the ego token alone
  (softmax over one key is 1, so it reduces to out_proj(W_v h + b_v) with no score computation). With every neighbour
  slot absent, the teacher's ego output is exactly this network (tested). The neighbours still shape the student
  through the teacher's joint DDIM targets during distillation; the planner only needs the ego plan.
- Conditioning is the frozen teacher encoder's output: the scene tokens ("encoding") and the teacher's route
  encoding ("route_encoding" from `Teacher.encode`), so the student owns no route encoder and nothing the encoder
  produced is recomputed. `StudentContext` precomputes, once per scene, every block's cross-attention keys and values.
- K candidates are K query tokens of one scene: x [B, K, F, 4] attends to the B scene encodings directly (no copy of
  the encoding per candidate), and per-candidate work is only token-wise MLPs and the K x N cross-attention.

Shapes: x [B, K, F, 4] normalised (x, y, cos, sin) ego futures; t a scalar, [B] or [B, K]; output [B, K, F, 4].
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from rapid_planner.checkpoint import (CheckpointError, config_from_dict, load_checkpoint, load_state_dict_strict,
                                      save_checkpoint)
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE, VPSchedule, append_dims
from rapid_planner.geometry.spline_basis import spline_projection
from rapid_planner.models.diffusion_planner.config import (DIT_PREPROJ_HIDDEN, MLP_RATIO, STATE_DIM,
                                                           DiffusionPlannerConfig)
from rapid_planner.models.diffusion_planner.decoder import TimestepEmbedder
from rapid_planner.models.diffusion_planner.layers import DiTBlock, FinalLayer, Mlp

STUDENT_KIND = "student"
PARAMETERIZATIONS = ("discrete", "scm")
PRECONDITIONINGS = ("boundary", "edm")
SCM_OUTPUTS = ("x0", "velocity")
LEGACY_PRECONDITIONING = "edm"  # students saved before `preconditioning` existed were all EDM-preconditioned
LEGACY_SCM_OUTPUT = "velocity"  # sCM students saved before `scm_output` existed output the velocity
LEGACY_OUTPUT_BASIS = 0  # students saved before `output_basis` existed decode every pose freely
EDM_SIGMA_DATA = 0.5  # σ_d of the discrete student (supplementary, EDM preconditioning)
TRIGFLOW_SIGMA_DATA = 1.0  # σ_d of the TrigFlow student


# ---------------------------------------------------------------------------------------------- preconditioning
def edm_coefficients(sigma_tilde: Tensor, sigma_data: float = EDM_SIGMA_DATA) -> Tuple[Tensor, Tensor, Tensor]:
    """(c_skip, c_out, c_in) of EDM preconditioning at the VE-equivalent noise level σ̃ (supplementary Eq. (EDM))."""
    s2 = sigma_tilde ** 2 + sigma_data ** 2
    c_skip = sigma_data ** 2 / s2
    c_out = sigma_tilde * sigma_data / s2.sqrt()
    c_in = s2.rsqrt()
    return c_skip, c_out, c_in


def boundary_coefficients(sigma_tilde: Tensor, skip_sigma: float) -> Tuple[Tensor, Tensor, Tensor]:
    """(c_skip, c_out, c_in) of the boundary preconditioning: c_skip = σ_b² / (σ̃² + σ_b²), c_out = 1 - c_skip, and
    c_in = α_t (F_θ reads x_t = α_t x̃, the teacher's input)."""
    c_skip = skip_sigma ** 2 / (sigma_tilde ** 2 + skip_sigma ** 2)
    c_in = (1.0 + sigma_tilde ** 2).rsqrt()  # α_t = 1 / sqrt(1 + σ̃²) on the VP process
    return c_skip, 1.0 - c_skip, c_in


def trigflow_time(t_vp: Tensor, schedule: VPSchedule = DEFAULT_SCHEDULE) -> Tensor:
    """TrigFlow time of a VP time: t = arctan(σ_τ / α_τ), so that (cos t, sin t) = (α_τ, σ_τ)."""
    return torch.atan2(schedule.sigma(t_vp), schedule.alpha(t_vp))


def vp_time(t_trig: Tensor, schedule: VPSchedule = DEFAULT_SCHEDULE) -> Tensor:
    """The sCM teacher time map φ(t): the VP τ with α_τ = cos t (method.md, the positive root of the quadratic
    a τ² + b τ + L = 0, a = ¼(β1-β0), b = ½β0, L = log cos t; computed cancellation-free by `t_from_log_alpha`)."""
    return schedule.t_from_log_alpha(torch.log(torch.cos(t_trig)))


# ---------------------------------------------------------------------------------------------- configuration
@dataclass
class StudentConfig:
    """What defines a student network (stored in its checkpoint)."""

    model: Dict[str, Any] = field(default_factory=lambda: DiffusionPlannerConfig().to_dict())  # the teacher's config
    parameterization: str = "discrete"  # "discrete" (deployed) or "scm" (TrigFlow sibling)
    preconditioning: str = "boundary"  # x0 predictors: "boundary" (skip confined to t_ε, ours) or "edm" (the paper's)
    skip_sigma: float = 0.05  # σ_b of the boundary preconditioning (normalised units; σ̃(t_ε = 1e-3) ≈ 0.01)
    scm_output: str = "x0"  # sCM: "x0" (velocity implied by a preconditioned x0 predictor, ours) or "velocity"
    output_basis: int = 0  # x0 predictors: N_θ's plan projected on this many cubic B-splines (0: every pose free)
    sigma_data: Optional[float] = None  # σ_d; None = 0.5 for "discrete", 1.0 for "scm"
    dropout: Optional[float] = None  # attention dropout in train mode; None = the teacher's decoder_drop_path_rate
    beta_0: float = DEFAULT_SCHEDULE.beta_0  # teacher VP schedule β0
    beta_1: float = DEFAULT_SCHEDULE.beta_1  # teacher VP schedule β1

    def __post_init__(self) -> None:
        if self.parameterization not in PARAMETERIZATIONS:
            raise ValueError(f"parameterization must be one of {PARAMETERIZATIONS}, got {self.parameterization!r}")
        if self.preconditioning not in PRECONDITIONINGS:
            raise ValueError(f"preconditioning must be one of {PRECONDITIONINGS}, got {self.preconditioning!r}")
        if not self.skip_sigma > 0.0:
            raise ValueError(f"skip_sigma must be positive, got {self.skip_sigma}")
        if self.scm_output not in SCM_OUTPUTS:
            raise ValueError(f"scm_output must be one of {SCM_OUTPUTS}, got {self.scm_output!r}")
        if (self.parameterization == "scm" and self.scm_output == "x0" and self.sigma_data is not None
                and self.sigma_data != TRIGFLOW_SIGMA_DATA):
            raise ValueError("the sCM student with scm_output='x0' reads TrigFlow samples as VP samples, which needs "
                             f"sigma_data = {TRIGFLOW_SIGMA_DATA}, got {self.sigma_data}")
        if isinstance(self.model, DiffusionPlannerConfig):
            self.model = self.model.to_dict()
        if self.output_basis:
            if self.parameterization == "scm" and self.scm_output == "velocity":
                raise ValueError("output_basis smooths an x0 prediction; the velocity sCM student has none")
            future_len = self.model_config.future_len
            if not 4 <= self.output_basis <= future_len:
                raise ValueError(f"output_basis must be 0 or 4..{future_len} (cubic B-splines over the "
                                 f"{future_len} poses), got {self.output_basis}")

    @property
    def model_config(self) -> DiffusionPlannerConfig:
        return DiffusionPlannerConfig.from_dict(dict(self.model))

    @property
    def data_scale(self) -> float:
        if self.sigma_data is not None:
            return float(self.sigma_data)
        return EDM_SIGMA_DATA if self.parameterization == "discrete" else TRIGFLOW_SIGMA_DATA

    @property
    def attention_dropout(self) -> float:
        return float(self.model_config.decoder_drop_path_rate if self.dropout is None else self.dropout)

    @property
    def schedule(self) -> VPSchedule:
        return VPSchedule(self.beta_0, self.beta_1)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StudentConfig":
        return config_from_dict(cls, d)


# ---------------------------------------------------------------------------------------------- conditioning
@dataclass
class StudentContext:
    """Everything per scene that the student reads, computed once (`ConsistencyStudent.context`) and shared by every
    candidate and every sampling step: route encoding [B, D], normalised ego current state [B, 4], and per DiT block
    the cross-attention keys and values [B, heads, N, D/heads] of the scene encoding."""

    route_encoding: Tensor
    ego_current: Tensor
    keys: List[Tensor]
    values: List[Tensor]

    @property
    def batch(self) -> int:
        return self.route_encoding.shape[0]


def _attention(q: Tensor, k: Tensor, v: Tensor, dropout: float, fused: bool) -> Tensor:
    """softmax(q kᵀ / sqrt(d)) v on [B, h, L, d]; explicit on CPU (and under forward-mode AD), fused on CUDA."""
    if fused:
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout)
    w = torch.softmax(torch.matmul(q * q.shape[-1] ** -0.5, k.transpose(-2, -1)), dim=-1)
    if dropout > 0.0:
        w = F.dropout(w, p=dropout)
    return torch.matmul(w, v)


# ---------------------------------------------------------------------------------------------- the network
class StudentNet(nn.Module):
    """F_θ: the teacher's DiT decoder restricted to the ego token (module and parameter names as in the teacher's
    `DiT`, minus `route_encoder` and with the ego row of `agent_embedding` as `ego_embedding`)."""

    def __init__(self, config: DiffusionPlannerConfig, dropout: float = 0.0):
        super().__init__()
        c = config
        self.future_len = c.future_len
        self.num_heads = c.num_heads
        self.dropout = float(dropout)
        self.ego_embedding = nn.Parameter(torch.zeros(c.hidden_dim))
        self.preproj = Mlp(c.trajectory_dim, DIT_PREPROJ_HIDDEN, c.hidden_dim)
        self.t_embedder = TimestepEmbedder(c.hidden_dim)
        self.blocks = nn.ModuleList(
            [DiTBlock(c.hidden_dim, c.num_heads, 0.0, MLP_RATIO) for _ in range(c.decoder_depth)])
        self.final_layer = FinalLayer(c.hidden_dim, c.trajectory_dim)
        self.force_explicit_attention = False  # set during forward-mode AD (the sCM tangent)

    # -------------------------------------------------------------- weights from the teacher
    def load_teacher_dit(self, dit: nn.Module, source: str = "teacher DiT") -> None:
        """Copy the teacher DiT's weights (every key but the route encoder; the ego row of the agent embedding)."""
        sd = {k: v for k, v in dit.state_dict().items() if not k.startswith("route_encoder.")}
        sd["ego_embedding"] = sd.pop("agent_embedding.weight")[0]
        load_state_dict_strict(self, {k: v.detach().clone() for k, v in sd.items()}, source)

    # -------------------------------------------------------------- calls
    def _split_heads(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.num_heads, d // self.num_heads).transpose(1, 2)

    def context(self, encoding: Tensor, route_encoding: Tensor, ego_current: Tensor) -> StudentContext:
        """Per-scene conditioning: encoding [B,N,D] (frozen teacher encoder tokens), route_encoding [B,D],
        ego_current [B,4] (normalised) -> `StudentContext` with each block's cross-attention K and V."""
        keys, values = [], []
        d = encoding.shape[-1]
        for block in self.blocks:
            attn = block.cross_attn
            kv = F.linear(encoding, attn.in_proj_weight[d:], attn.in_proj_bias[d:])
            k, v = kv.chunk(2, dim=-1)
            keys.append(self._split_heads(k))
            values.append(self._split_heads(v))
        return StudentContext(route_encoding, ego_current[..., :STATE_DIM], keys, values)

    def forward(self, x: Tensor, t: Tensor, ctx: StudentContext) -> Tensor:
        """x [B,K,F,4] (already scaled by c_in), t (network time input) scalar / [B] / [B,K] -> F_θ [B,K,F,4]."""
        b, k = x.shape[:2]
        dtype = x.dtype
        row = torch.cat([ctx.ego_current[:, None, :].to(dtype).expand(b, k, STATE_DIM), x.reshape(b, k, -1)], -1)
        h = self.preproj(row) + self.ego_embedding
        t = torch.as_tensor(t, device=x.device, dtype=dtype)
        emb = self.t_embedder(t.reshape(-1)).reshape(t.shape + (-1,))  # [..., D]
        if t.ndim == 0:
            emb = emb[None, None]
        elif t.ndim == 1:
            emb = emb[:, None]
        y = ctx.route_encoding[:, None, :] + emb  # [B, 1 or K, D]
        p = self.dropout if self.training else 0.0
        fused = x.is_cuda and not self.force_explicit_attention
        d = h.shape[-1]
        for block, keys, values in zip(self.blocks, ctx.keys, ctx.values):
            shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = block.adaLN_modulation(y).chunk(6, -1)
            hn = block.norm1(h) * (1 + scale_msa) + shift_msa
            # self-attention over the single ego token: the softmax weight is 1, the output is the value
            attn = block.attn
            v_self = F.linear(hn, attn.in_proj_weight[2 * d:], attn.in_proj_bias[2 * d:])
            if p > 0.0:  # attention-weight dropout on a single weight = dropping the head's value
                keep = torch.bernoulli(torch.full((b, k, self.num_heads, 1), 1.0 - p, device=x.device, dtype=dtype))
                v_self = (v_self.view(b, k, self.num_heads, -1) * keep / (1.0 - p)).view(b, k, d)
            h = h + gate_msa * attn.out_proj(v_self)
            hn = block.norm2(h) * (1 + scale_mlp) + shift_mlp
            h = h + gate_mlp * block.mlp1(hn)
            cross = block.cross_attn
            q = self._split_heads(F.linear(block.norm3(h), cross.in_proj_weight[:d], cross.in_proj_bias[:d]))
            o = _attention(q, keys.to(dtype), values.to(dtype), p, fused)  # [B, h, K, d/h]
            h = cross.out_proj(o.transpose(1, 2).reshape(b, k, d))
            h = block.mlp2(block.norm4(h))
        shift, scale = self.final_layer.adaLN_modulation(y).chunk(2, -1)
        out = self.final_layer.proj(self.final_layer.norm_final(h) * (1 + scale) + shift)
        return out[..., STATE_DIM:].reshape(b, k, self.future_len, STATE_DIM)


class ConsistencyStudent(nn.Module):
    """f_θ: `StudentNet` F_θ inside the discrete (EDM-on-VP) or TrigFlow consistency parameterisation."""

    def __init__(self, config: StudentConfig):
        super().__init__()
        self.config = config
        self.schedule = config.schedule
        self.sigma_data = config.data_scale
        self.parameterization = config.parameterization
        self.preconditioning = config.preconditioning
        self.skip_sigma = float(config.skip_sigma)
        self.scm_output = config.scm_output
        mc = config.model_config
        self.future_len = mc.future_len
        self.net = StudentNet(mc, dropout=config.attention_dropout)
        projection = (torch.from_numpy(spline_projection(mc.future_len, config.output_basis)).float()
                      if config.output_basis else torch.zeros(0))
        self.register_buffer("output_projection", projection, persistent=False)  # [F, F], or empty: poses free

    @classmethod
    def from_teacher(cls, teacher: Any, parameterization: str = "discrete", **overrides: Any) -> "ConsistencyStudent":
        """A student whose F_θ starts from the teacher's DiT weights (`teacher`: a `Teacher` or `DiffusionPlanner`)."""
        model = getattr(teacher, "model", teacher)
        config = StudentConfig(model=model.config.to_dict(), parameterization=parameterization, **overrides)
        student = cls(config)
        student.net.load_teacher_dit(model.dit)
        device = next(model.parameters()).device
        return student.to(device)

    # -------------------------------------------------------------- conditioning
    def context(self, encoded: Mapping[str, Tensor]) -> StudentContext:
        """From `Teacher.encode(...)` output ("encoding", "route_encoding", "current_states")."""
        missing = [k for k in ("encoding", "route_encoding", "current_states") if k not in encoded]
        if missing:
            raise KeyError(f"student context needs the teacher encoder outputs {missing} (use Teacher.encode)")
        return self.net.context(encoded["encoding"], encoded["route_encoding"], encoded["current_states"][:, 0])

    # -------------------------------------------------------------- the consistency function
    def _times(self, t: Union[Tensor, float], x: Tensor) -> Tensor:
        t = torch.as_tensor(t, device=x.device, dtype=x.dtype)
        if t.ndim > 2:
            raise ValueError(f"time must be a scalar, [B] or [B, K], got shape {tuple(t.shape)}")
        return t

    @staticmethod
    def _bcast(c: Tensor, x: Tensor) -> Tensor:
        """A coefficient of shape [], [B] or [B, K] against x [B, K, F, 4]."""
        if c.ndim == 1:
            return c[:, None, None, None]
        return append_dims(c, x.ndim)

    @property
    def outputs_velocity(self) -> bool:
        """True for the sCM student whose network output is the TrigFlow velocity ("velocity"); every other
        student is a preconditioned x0 predictor D_θ (discrete, and sCM with scm_output="x0")."""
        return self.parameterization == "scm" and self.scm_output == "velocity"

    def preconditioning_coefficients(self, sigma_tilde: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """(c_skip, c_out, c_in) of D_θ = c_skip x̃ + c_out N_θ(c_in x̃) at the VE-equivalent noise level σ̃."""
        if self.preconditioning == "boundary":
            return boundary_coefficients(sigma_tilde, self.skip_sigma)
        return edm_coefficients(sigma_tilde, self.sigma_data)

    def coefficients(self, t: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """(1/α_t, c_skip, c_out, c_in) of the x0-predicting student at VP time t (any shape): f = c_skip x̃ +
        c_out F(c_in x̃)."""
        alpha, sigma = self.schedule.alpha(t), self.schedule.sigma(t)
        return (1.0 / alpha,) + tuple(self.preconditioning_coefficients(sigma / alpha))

    def copied_noise(self, t: Union[Tensor, float]) -> Tensor:
        """c_skip(t) σ̃(t): how much of the per-pose noise ε of x_t = α_t a0 + σ_t ε the skip path copies into f_θ
        (f_θ = c_skip (a0 + σ̃ ε) + c_out F). The velocity sCM student's output cos t x_t carries cos t sin t ε."""
        t = torch.as_tensor(t)
        if self.outputs_velocity:
            return self.schedule.alpha(t) * self.schedule.sigma(t)
        alpha, sigma = self.schedule.alpha(t), self.schedule.sigma(t)
        _, c_skip, _, _ = self.coefficients(t)
        return c_skip * sigma / alpha

    def smooth(self, plans: Tensor) -> Tensor:
        """P · plans along the pose axis of [..., F, 4] (`geometry.spline_basis.spline_projection`, `output_basis`
        cubic B-splines), or the plans unchanged when every pose is free (output_basis = 0)."""
        if not self.output_projection.numel():
            return plans
        return torch.matmul(self.output_projection.to(plans.dtype), plans)

    def _x0(self, x_tilde: Tensor, sigma_tilde: Tensor, t_net: Tensor, ctx: StudentContext) -> Tensor:
        """D_θ = c_skip x̃ + c_out P N_θ(c_in x̃, t_net) (coefficients broadcast against x̃ [B,K,F,4]; P = `smooth`,
        the identity unless `output_basis` is set). The skip term stays unprojected: f_θ(x, t_ε) = x."""
        c_skip, c_out, c_in = (self._bcast(c, x_tilde) for c in self.preconditioning_coefficients(sigma_tilde))
        return c_skip * x_tilde + c_out * self.smooth(self.net(c_in * x_tilde, t_net, ctx))

    def forward(self, x: Tensor, t: Union[Tensor, float], ctx: StudentContext) -> Tensor:
        """f_θ(x_t, t, s) at VP time t: x [B,K,F,4] -> clean trajectories [B,K,F,4]."""
        t = self._times(t, x)
        if self.outputs_velocity:
            return self.trigflow(x, trigflow_time(t, self.schedule), ctx)
        alpha = self.schedule.alpha(t)
        return self._x0(x * self._bcast(1.0 / alpha, x), self.schedule.sigma(t) / alpha, t, ctx)

    def skip_weight(self, t: Union[Tensor, float]) -> Tensor:
        """s(t), the weight of the VP sample x_t in f_θ(x_t, t) = s(t) x_t + (network term): c_skip / α_t
        (x0 predictors) or cos t = α_t (the velocity sCM student, TrigFlow t of VP time t)."""
        t = torch.as_tensor(t)
        if self.outputs_velocity:
            return self.schedule.alpha(t)
        inv_alpha, c_skip, _, _ = self.coefficients(t)
        return c_skip * inv_alpha

    def trigflow_velocity(self, x: Tensor, t_trig: Union[Tensor, float], ctx: StudentContext) -> Tensor:
        """F_θ of the TrigFlow student at TrigFlow time t. "velocity": N_θ(x_t / σ_d, φ(t)) (the network reads the VP
        time φ(t), what the teacher-initialised time embedding knows; α_φ(t) = cos t). "x0": the velocity implied by
        D_θ, (cos t x_t - D_θ(x_t, t)) / (σ_d sin t)."""
        t_trig = self._times(t_trig, x)
        if self.outputs_velocity:
            return self.net(x / self.sigma_data, vp_time(t_trig, self.schedule), ctx)
        c, s = self._bcast(torch.cos(t_trig), x), self._bcast(torch.sin(t_trig), x)
        return (c * x - self.trigflow(x, t_trig, ctx)) / (self.sigma_data * s)

    def trigflow(self, x: Tensor, t_trig: Union[Tensor, float], ctx: StudentContext) -> Tensor:
        """f_θ(x_t, t, s) at TrigFlow time t (sCM): cos t · x_t - σ_d sin t · F_θ(x_t / σ_d, t, s) ("velocity"), or
        D_θ(x_t / cos t, σ̃ = tan t, φ(t)) ("x0"; the same function written without the division by sin t)."""
        t_trig = self._times(t_trig, x)
        if self.outputs_velocity:
            c, s = self._bcast(torch.cos(t_trig), x), self._bcast(torch.sin(t_trig), x)
            return c * x - self.sigma_data * s * self.trigflow_velocity(x, t_trig, ctx)
        return self._x0(x / self._bcast(torch.cos(t_trig), x), torch.tan(t_trig), vp_time(t_trig, self.schedule), ctx)

    def denoiser(self, ctx: StudentContext):
        """`denoiser(x, t) -> f_θ(x, t)` for `rapid_planner.diffusion.sample_consistency` (x [B,K,F,4], t [B])."""
        return lambda x, t: self(x, t, ctx)

    def ema_copy(self) -> "ConsistencyStudent":
        """A frozen copy (the EMA target θ⁻): eval mode, no gradients."""
        target = copy.deepcopy(self).eval()
        target.requires_grad_(False)
        return target

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


# ---------------------------------------------------------------------------------------------- checkpoints
def save_student(path, student: ConsistencyStudent, metadata: Optional[Mapping[str, Any]] = None,
                 normalizers: Any = None):
    """Write the student with `save_checkpoint(kind="student")` (weights + `StudentConfig` + metadata)."""
    return save_checkpoint(path, {"student": student}, student.config.to_dict(), normalizers, metadata,
                           kind=STUDENT_KIND)


def load_student(path, device: Union[str, torch.device] = "cpu") -> ConsistencyStudent:
    """Read a student checkpoint strictly (wrong kind, keys, shapes or non-finite weights raise `CheckpointError`)."""
    ckpt = load_checkpoint(path, kind=STUDENT_KIND, state_dicts=("student",), what="a consistency student")
    if "preconditioning" not in ckpt.config:
        ckpt.config["preconditioning"] = LEGACY_PRECONDITIONING
    if "scm_output" not in ckpt.config:
        ckpt.config["scm_output"] = LEGACY_SCM_OUTPUT
    if "output_basis" not in ckpt.config:
        ckpt.config["output_basis"] = LEGACY_OUTPUT_BASIS
    config = ckpt.config_as(StudentConfig, str(path), "student")
    try:
        config.model_config
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad student config: {e}") from None
    student = ConsistencyStudent(config)
    load_state_dict_strict(student, ckpt.state_dicts["student"], str(path))
    student.metadata = dict(ckpt.metadata)
    return student.to(device).eval()
