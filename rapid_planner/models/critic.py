"""The IQL critic of RAPiD: twin Q(s, a), V(s) on a pooled summary of the frozen teacher encoder (paper III-E).

    s = critic_state(teacher.encode(inputs))        # [B, Ds], parameter-free, what the replay buffer stores
    q = critic.q(s, a)                              # a: [B, K, 80, 4] normalised ego plans -> [B, K] (Q̄ = ½(Q1+Q2))

State summary (`critic_state`, ours: the paper only says s = E(o)). The encoder gives N = agents + statics + lanes
fused tokens of width D (107 x 192 for the released model: 21 k floats per step). We keep, per token type
(neighbour agents, static objects, lanes), the masked mean and the masked max of the fused tokens; the fused tokens of
the `NEAREST_AGENTS` agents and `NEAREST_LANES` lanes closest to the ego (by the token position the encoder embeds,
in the normalised frame, measured from the ego's normalised current position); the route encoding the DiT
conditions on; the fraction of occupied slots per type and a validity flag per nearest slot:

    Ds = (3·2 + NEAREST_AGENTS + NEAREST_LANES + 1) · D + 3 + NEAREST_AGENTS + NEAREST_LANES

(2,505 floats for D = 192: 5 KB per state in float16). Padded tokens are ignored (the fused encoder still writes
values there) and the summary is invariant to the order of the slots (up to exact distance ties). An empty type gives
zeros. The summary reads only the encoder output, as in the paper; note that the teacher's encoder does not see the
ego's own speed (DiffusionPlanner zeroes that input), so that summary has none.

Ego dynamics (ours, issue 18; `CriticConfig.ego_dynamics`). The critic may also read the ego's own dynamics
(`features.ego_dynamics`: vx, vy, ax, ay, steering, yaw rate from the Scene), appended to the summary:
`critic.state_input(encoded, ego_dynamics)` builds whichever state the critic reads, so that every caller (selection,
guidance, diagnostics, the replay buffer) passes the same thing. They are standardised with the summary.

Action. The critic reads an ego plan in the teacher's normalised state space, [..., 80, 4] (x, y, cos ψ, sin ψ after
`StateNormalizer`, slot 0). Besides the poses it sees their first and second differences (the plan's per-step
displacement and its change, from the ego's normalised current pose `action_origin`), scaled by fixed constants, so
that speed, acceleration and comfort need not be discovered from raw positions. These are parameter-free input
features; everything learnt is in `Critic`.

With `standardize_actions` (what `rapid train-critic` sets since issue 18) the action features are standardised per
feature with statistics of the buffer's actions, alternatives included, so the student candidates the critic ranks
at deployment lie inside the range it was trained on.

Plan interactions (ours, issue 18; `CriticConfig.interactions`). The Q heads may also read how each plan meets its
scene (`features.plan_interactions`: clearances to the agents forecast at constant velocity and to the static
objects, lane, route and red-light margins, every 0.5 s), standardised on the buffer's actions and appended to the
action features. They need the scene's raw inputs: `state_input(encoded, ego_dynamics, raw)` then appends the scene
context (`plan_context(raw)`, `context_dim` wide) to the state, and only the state part before it is standardised
and embedded; V never reads it. A buffer of format 4 stores that context for every state.

Sub-score heads (ours, issue 18; `CriticConfig.subscore_heads`). The modified PDM score is the product of its
multipliers (no collision, drivable area, driving direction, speed limit) times a weighted mean of progress, TTC,
comfort, lane following and proximity, and within one scene the multipliers make most of its spread. A TD head that
must find "this plan leaves the drivable area" in pooled tokens of one state at a time does not (held-out within-state
Spearman 0.3); a state-free classifier of what a plan does in its scene does (held-out AUC 0.93 for drivable area
and for collisions, 0.99 for driving direction; `results/critic/five-town-v6/`). Each head reads the action
features, the plan-interaction features and the ego's dynamics (the standardised tail of the state, with
`ego_dynamics`) and predicts the sub-score's value m̂ = σ(logit) ∈ (0, 1), trained with a binary cross-entropy
against the buffer's sub-scores of every stored action (soft targets for the graded ones). `CriticConfig.score` says
what `q` returns for selection and guidance (`models.critic_scores`): Q̄, Π m̂ over the multiplier heads times
max(Q̄, 0) or times the route progress at `progress_time`, or the scorer's whole formula ("pdm") with every sub-score
predicted and the route progress normalised over the candidate set the query holds (its K axis).

Networks (CORL-style `TwinQ` / `ValueFunction`): s is standardised per feature with statistics of the training
buffer (stored in the critic); each Q head embeds the state (Linear -> LayerNorm -> SiLU) and the action features
(Linear -> LayerNorm -> SiLU) separately, so that for K candidates of one scene the
state embedding is computed once and broadcast, then an MLP on their concatenation gives a scalar. V is an MLP on the
state alone. The saved critic is the Polyak target of the trained twin Q (the paper selects and guides with the twin
*target* critics) plus V.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
from torch import Tensor

from rapid_planner.checkpoint import (CheckpointError, config_from_dict, load_checkpoint, load_state_dict_strict,
                                      save_checkpoint)
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM
from rapid_planner.models.critic_scores import HEAD_SUBSCORES, MULTIPLIERS, SCORES, WEIGHTED
from rapid_planner.features.normalization import ego_plan_in_metres
from rapid_planner.features.plan_interactions import (DEFAULT_FEATURES, INTERACTION_FEATURES, SAMPLE_STRIDE,
                                                      context_dim, num_features, plan_context, plan_interactions)

NEAREST_AGENTS = 4  # fused tokens of the agents nearest to the ego kept verbatim in the state summary
NEAREST_LANES = 2  # fused tokens of the lanes nearest to the ego kept verbatim in the state summary
TOKEN_TYPES = ("neighbor", "static", "lane")  # encoder token blocks, in the order of the fused sequence
STATE_LAYOUT_VERSION = 1  # bump when `critic_state` changes (a critic trained on another layout is refused)
CRITIC_KIND = "critic"  # checkpoint kind


# ---------------------------------------------------------------------------------------------------- state summary
def critic_state_dim(hidden_dim: int) -> int:
    """Ds of `critic_state` for an encoder of width `hidden_dim`."""
    tokens = 2 * len(TOKEN_TYPES) + NEAREST_AGENTS + NEAREST_LANES + 1
    return tokens * hidden_dim + len(TOKEN_TYPES) + NEAREST_AGENTS + NEAREST_LANES


def _masked_mean_max(tokens: Tensor, valid: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """tokens [B, n, D], valid [B, n] -> mean [B, D], max [B, D] over valid tokens (0 if none), valid fraction [B]."""
    w = valid.to(tokens.dtype).unsqueeze(-1)
    count = w.sum(1)
    mean = (tokens * w).sum(1) / count.clamp(min=1.0)
    neg = torch.finfo(tokens.dtype).min
    mx = torch.where(valid.unsqueeze(-1), tokens, torch.full_like(tokens, neg)).amax(1)
    mx = torch.where(count > 0, mx, torch.zeros_like(mx))
    fraction = count.squeeze(-1) / max(tokens.shape[1], 1)
    return mean, mx, fraction


def _nearest(tokens: Tensor, valid: Tensor, pos: Tensor, ego_xy: Tensor, k: int) -> Tuple[Tensor, Tensor]:
    """The k valid tokens nearest `ego_xy` -> ([B, k, D] zero-filled, [B, k] validity), nearest first."""
    B, n, D = tokens.shape
    if n == 0:
        return tokens.new_zeros(B, k, D), tokens.new_zeros(B, k)
    dist = (pos[..., :2] - ego_xy[:, None, :]).square().sum(-1)
    dist = torch.where(valid, dist, torch.full_like(dist, float("inf")))
    m = min(k, n)
    d, idx = torch.topk(dist, m, dim=1, largest=False)  # sorted ascending
    picked = torch.gather(tokens, 1, idx.unsqueeze(-1).expand(B, m, D))
    ok = torch.isfinite(d)
    picked = picked * ok.unsqueeze(-1).to(tokens.dtype)
    if m < k:
        picked = torch.cat([picked, tokens.new_zeros(B, k - m, D)], 1)
        ok = torch.cat([ok, ok.new_zeros(B, k - m)], 1)
    return picked, ok.to(tokens.dtype)


def critic_state(encoded: Mapping[str, Tensor]) -> Tensor:
    """The parameter-free state summary s [B, Ds] of one batch of teacher encoder outputs (`Teacher.encode`).

    Reads "encoding" [B, N, D] (fused tokens: neighbours, statics, lanes in this order), "<type>_mask" (True =
    padded) and "<type>_pos" of each type, "route_encoding" [B, D] and "current_states" [B, P, 4] (slot 0 = ego).
    """
    missing = [k for k in ("encoding", "route_encoding", "current_states",
                           *(f"{t}_{w}" for t in TOKEN_TYPES for w in ("mask", "pos"))) if k not in encoded]
    if missing:
        raise KeyError(f"critic_state: the encoder output lacks {missing} (pass the dict `Teacher.encode` returns)")
    fused = encoded["encoding"]
    B, N, D = fused.shape
    sizes = [encoded[f"{t}_mask"].shape[1] for t in TOKEN_TYPES]
    if sum(sizes) != N:
        raise ValueError(f"critic_state: token blocks {dict(zip(TOKEN_TYPES, sizes))} do not add up to the "
                         f"{N} fused tokens")
    blocks = dict(zip(TOKEN_TYPES, torch.split(fused, sizes, dim=1)))
    valid = {t: ~encoded[f"{t}_mask"].bool() for t in TOKEN_TYPES}
    ego_xy = encoded["current_states"][:, 0, :2].to(fused.dtype)
    pooled, fractions = [], []
    for t in TOKEN_TYPES:
        mean, mx, frac = _masked_mean_max(blocks[t], valid[t])
        pooled += [mean, mx]
        fractions.append(frac)
    agents, agents_ok = _nearest(blocks["neighbor"], valid["neighbor"], encoded["neighbor_pos"].to(fused.dtype),
                                 ego_xy, NEAREST_AGENTS)
    lanes, lanes_ok = _nearest(blocks["lane"], valid["lane"], encoded["lane_pos"].to(fused.dtype), ego_xy,
                               NEAREST_LANES)
    route = encoded["route_encoding"].to(fused.dtype)
    return torch.cat([*pooled, agents.flatten(1), lanes.flatten(1), route, torch.stack(fractions, -1), agents_ok,
                      lanes_ok], dim=-1)


# ---------------------------------------------------------------------------------------------------- action features
def action_features(a: Tensor, origin: Tensor, velocity_scale: float, accel_scale: float) -> Tensor:
    """Normalised plans [..., T, 4] -> flat features [..., T·12]: poses, scaled first and second differences.

    The differences start from `origin` [4] (the ego's current pose in the same normalised space), so the first
    displacement carries the plan's initial speed.
    """
    prev = torch.cat([origin.to(a).expand(*a.shape[:-2], 1, a.shape[-1]), a], dim=-2)
    vel = prev[..., 1:, :] - prev[..., :-1, :]
    acc = torch.cat([torch.zeros_like(vel[..., :1, :]), vel[..., 1:, :] - vel[..., :-1, :]], dim=-2)  # 0 at the start
    return torch.cat([a, velocity_scale * vel, accel_scale * acc], dim=-1).flatten(-2)


# ---------------------------------------------------------------------------------------------------- networks
@dataclass
class CriticConfig:
    """Sizes of the critic networks and of their inputs."""

    state_dim: int  # width of the state input: `critic_state_dim(teacher hidden_dim)`, + 6 with ego_dynamics
    encoder_hidden_dim: int = 192  # D of the teacher encoder the state summary was taken from
    state_layout_version: int = STATE_LAYOUT_VERSION  # version of the `critic_state` layout the critic reads
    future_len: int = 80  # poses per plan (8 s at 10 Hz)
    action_dim: int = 4  # x, y, cos, sin (normalised)
    action_origin: List[float] = field(default_factory=lambda: [-0.5, 0.0, 1.0, 0.0])  # ego now, normalised
    velocity_scale: float = 10.0  # multiplies per-step differences of the normalised plan
    accel_scale: float = 100.0  # multiplies second differences of the normalised plan
    hidden_dim: int = 256  # width of every hidden layer
    num_layers: int = 2  # hidden layers of the Q head after the state / action embeddings, and of V
    layer_norm: bool = True  # LayerNorm after every hidden linear layer (keeps out-of-data inputs bounded)
    dropout: float = 0.0  # dropout in the hidden layers (train mode only)
    standardize_actions: bool = False  # standardise the action features with statistics of the training actions
    ego_dynamics: bool = False  # the state input ends with the ego's 6 dynamics values (`features.ego_dynamics`)
    state_embed_dim: int = 0  # width of each Q head's state embedding (0: hidden_dim); small = a bottleneck
    state_dropout: float = 0.0  # dropout on the standardised state features a Q head reads (train mode only)
    interactions: bool = False  # the Q heads also read `features.plan_interactions` of each plan with its scene
    interaction_features: List[str] = field(default_factory=lambda: list(DEFAULT_FEATURES))  # which, in this order
    context_slots: List[int] = field(default_factory=lambda: [32, 5, 70, 20])  # agents, statics, lanes, lane points
    subscore_heads: List[str] = field(default_factory=list)  # scorer sub-scores (`HEAD_SUBSCORES`) given a head each
    subscore_hidden_dim: int = 128  # width of the sub-score heads' two hidden layers
    score: str = "q"  # what `q` returns: one of `SCORES` (module docstring)
    progress_time: float = 4.0  # [s] the route progress the scores read (the scorer's 4 s horizon)
    pdm_weights: List[float] = field(default_factory=lambda: [2.0, 5.0, 5.0, 1.0, 5.0])  # progress, then `WEIGHTED`
    pdm_progress_threshold: float = 0.1  # [m] below this best progress of a set every plan gets EP = 1 ("pdm")
    action_mean: List[float] = field(default_factory=lambda: [10.0, 0.0, 0.0, 0.0])  # ego normaliser mean (metres back)
    action_std: List[float] = field(default_factory=lambda: [20.0, 20.0, 1.0, 1.0])  # ego normaliser std

    @property
    def context_dim(self) -> int:
        """Width of the scene context after the state (0 without interactions)."""
        return context_dim(*self.context_slots) if self.interactions else 0

    @property
    def interaction_dim(self) -> int:
        """Width of the plan-interaction features (0 without interactions)."""
        return num_features(self.future_len, self.interaction_features) if self.interactions else 0

    @property
    def progress_index(self) -> int:
        """The sampled time of `plan_interactions` at `progress_time` (every `SAMPLE_STRIDE` poses of 0.1 s)."""
        return int(round(self.progress_time / (0.1 * SAMPLE_STRIDE))) - 1

    @property
    def action_feature_dim(self) -> int:
        """Width of what a Q head's action embedding reads."""
        return self.future_len * self.action_dim * 3 + self.interaction_dim

    def __post_init__(self) -> None:
        if self.state_dim <= 0 or self.hidden_dim <= 0 or self.num_layers < 1:
            raise ValueError(f"CriticConfig: state_dim, hidden_dim must be > 0 and num_layers >= 1 ({self})")
        if self.state_embed_dim < 0 or not 0.0 <= self.state_dropout < 1.0:
            raise ValueError(f"CriticConfig: state_embed_dim must be >= 0 and state_dropout in [0, 1) ({self})")
        if self.ego_dynamics and self.state_dim <= EGO_DYNAMICS_DIM:
            raise ValueError(f"CriticConfig: with ego_dynamics the state input ({self.state_dim}) must be wider than "
                             f"the {EGO_DYNAMICS_DIM} dynamics values")
        unknown = [f for f in self.interaction_features if f not in INTERACTION_FEATURES]
        if unknown or not self.interaction_features:
            raise ValueError(f"CriticConfig: unknown interaction_features {unknown} (known: "
                             f"{list(INTERACTION_FEATURES)})")
        bad = [m for m in self.subscore_heads if m not in HEAD_SUBSCORES]
        if bad or len(set(self.subscore_heads)) != len(self.subscore_heads):
            raise ValueError(f"CriticConfig: subscore_heads {self.subscore_heads} must name distinct sub-scores of "
                             f"{list(HEAD_SUBSCORES)}")
        if self.subscore_heads and not self.interactions:
            raise ValueError("CriticConfig: subscore_heads read the plan-interaction features: set interactions")
        if self.score not in SCORES:
            raise ValueError(f"CriticConfig: score must be one of {list(SCORES)}, got {self.score!r}")
        if self.score != "q" and not set(self.subscore_heads) & set(MULTIPLIERS):
            raise ValueError(f"CriticConfig: score {self.score!r} multiplies by the multiplier heads: name them "
                             f"(subscore_heads, of {list(MULTIPLIERS)})")
        missing = [t for t in WEIGHTED if t not in self.subscore_heads]
        if self.score == "pdm" and missing:
            raise ValueError(f"CriticConfig: score 'pdm' predicts every weighted term: subscore_heads lacks {missing}")
        if len(self.pdm_weights) != 1 + len(WEIGHTED):
            raise ValueError(f"CriticConfig: pdm_weights holds progress then {list(WEIGHTED)}: "
                             f"{1 + len(WEIGHTED)} values, got {len(self.pdm_weights)}")
        if self.score in ("multipliers_x_progress", "pdm"):
            if "route_progress" not in self.interaction_features:
                raise ValueError(f"CriticConfig: score {self.score!r} reads the route_progress interaction feature: "
                                 f"add it to interaction_features")
            if not 0 <= self.progress_index < self.future_len // SAMPLE_STRIDE:
                raise ValueError(f"CriticConfig: progress_time {self.progress_time} s is not a sampled time of a "
                                 f"{self.future_len}-pose plan")
        if len(self.action_origin) != self.action_dim:
            raise ValueError(f"CriticConfig: action_origin has {len(self.action_origin)} values, action_dim is "
                             f"{self.action_dim}")

    @classmethod
    def for_teacher(cls, encoder_hidden_dim: int, state_mean: Sequence[float] = (10.0, 0.0, 0.0, 0.0),
                    state_std: Sequence[float] = (20.0, 20.0, 1.0, 1.0), **overrides: Any) -> "CriticConfig":
        """The config matching a teacher: its encoder width and its ego state normaliser (slot-0 mean / std)."""
        origin = [(v - m) / s for v, m, s in zip((0.0, 0.0, 1.0, 0.0), state_mean, state_std)]
        width = critic_state_dim(encoder_hidden_dim) + (EGO_DYNAMICS_DIM if overrides.get("ego_dynamics") else 0)
        return cls(state_dim=width, encoder_hidden_dim=encoder_hidden_dim, action_origin=origin,
                   action_mean=[float(v) for v in state_mean], action_std=[float(v) for v in state_std], **overrides)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CriticConfig":
        return config_from_dict(cls, d)


def _mlp(in_dim: int, hidden: int, layers: int, out_dim: Optional[int], layer_norm: bool, dropout: float) -> nn.Sequential:
    mods: List[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods.append(nn.Linear(d, hidden))
        if layer_norm:
            mods.append(nn.LayerNorm(hidden))
        mods.append(nn.SiLU())
        if dropout > 0:
            mods.append(nn.Dropout(dropout))
        d = hidden
    if out_dim is not None:
        mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


@torch.no_grad()
def _fit_standardisation(x: Tensor, mean: Tensor, std: Tensor) -> None:
    """Per-feature mean / std of x [N, F] into the buffers (constant features keep std 1)."""
    m, s = x.mean(0), x.std(0, unbiased=False)
    mean.copy_(m)
    std.copy_(torch.where(s > 1e-6, s, torch.ones_like(s)))


class QNetwork(nn.Module):
    """One Q head: state and action embedded separately (the state once per scene), then an MLP -> scalar.

    `state_embed_dim` and `state_dropout` (ours, issue 18) limit what the head can memorise of a state: with few
    states a wide state embedding learns each training state's rewards by heart and ranks held-out states' actions
    poorly; a narrow, dropped-out one leaves the ranking to rules of the action that hold across states."""

    def __init__(self, config: CriticConfig):
        super().__init__()
        c = config
        width = c.state_embed_dim or c.hidden_dim
        self.state_dropout = nn.Dropout(c.state_dropout) if c.state_dropout > 0 else nn.Identity()
        self.state_embed = _mlp(c.state_dim, width, 1, None, c.layer_norm, c.dropout)
        self.action_embed = _mlp(c.action_feature_dim, c.hidden_dim, 1, None, c.layer_norm, c.dropout)
        self.head = _mlp(width + c.hidden_dim, c.hidden_dim, c.num_layers, 1, c.layer_norm, c.dropout)

    def forward(self, s: Tensor, a_features: Tensor) -> Tensor:
        """Standardised s [*S, Ds], action features [*S, *K, F] -> [*S, *K]."""
        hs = self.state_embed(self.state_dropout(s))
        ha = self.action_embed(a_features)
        extra = ha.dim() - hs.dim()
        hs = hs.reshape(*hs.shape[:-1], *([1] * extra), hs.shape[-1]).expand(*ha.shape[:-1], hs.shape[-1])
        return self.head(torch.cat([hs, ha], dim=-1)).squeeze(-1)


class ValueFunction(nn.Module):
    """V(s): an MLP on the state summary."""

    def __init__(self, config: CriticConfig):
        super().__init__()
        c = config
        self.net = _mlp(c.state_dim, c.hidden_dim, c.num_layers, 1, c.layer_norm, c.dropout)

    def forward(self, s: Tensor) -> Tensor:
        return self.net(s).squeeze(-1)


class SubscoreHeads(nn.Module):
    """The predicted value of each named scorer sub-score, state-free: one MLP on the action features (plan
    interactions included) and the ego's dynamics -> one logit per sub-score (m̂ = σ(logit))."""

    def __init__(self, config: CriticConfig):
        super().__init__()
        c = config
        self.ego_dim = EGO_DYNAMICS_DIM if c.ego_dynamics else 0
        self.net = _mlp(c.action_feature_dim + self.ego_dim, c.subscore_hidden_dim, 2, len(c.subscore_heads),
                        c.layer_norm, c.dropout)

    def forward(self, s: Tensor, a_features: Tensor) -> Tensor:
        """Standardised s [*S, Ds] (its ego-dynamics tail is read), action features [*S, *K, F] -> logits
        [*S, *K, M]."""
        x = a_features
        if self.ego_dim:
            ego = s[..., -self.ego_dim:]
            extra = a_features.dim() - s.dim()
            ego = ego.reshape(*ego.shape[:-1], *([1] * extra), self.ego_dim).expand(*a_features.shape[:-1], -1)
            x = torch.cat([a_features, ego.to(a_features)], dim=-1)
        return self.net(x)


class Critic(nn.Module):
    """Twin Q and V. `q(s [B, Ds], a [B, K, 80, 4]) -> [B, K]`; `a` may have any extra leading dims after s's."""

    def __init__(self, config: CriticConfig):
        super().__init__()
        self.config = config
        self.q_nets = nn.ModuleList([QNetwork(config), QNetwork(config)])
        self.value = ValueFunction(config)
        self.subscores = SubscoreHeads(config) if config.subscore_heads else None
        self.register_buffer("action_origin", torch.tensor(config.action_origin, dtype=torch.float32),
                             persistent=False)
        # per-feature standardisation of s, fitted on the training buffer (`set_state_statistics`), saved with it
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        if config.standardize_actions:  # per-feature standardisation of the action features (`set_action_statistics`)
            width = config.future_len * config.action_dim * 3
            self.register_buffer("action_feature_mean", torch.zeros(width))
            self.register_buffer("action_feature_std", torch.ones(width))
        if config.interactions:  # standardisation of the plan-interaction features (`set_action_statistics`)
            self.register_buffer("interaction_mean", torch.zeros(config.interaction_dim))
            self.register_buffer("interaction_std", torch.ones(config.interaction_dim))
        self.register_buffer("action_mean", torch.tensor(config.action_mean, dtype=torch.float32), persistent=False)
        self.register_buffer("action_std", torch.tensor(config.action_std, dtype=torch.float32), persistent=False)

    @torch.no_grad()
    def set_state_statistics(self, states: Tensor) -> None:
        """Fit the standardisation of s on states [N, Ds] (constant features keep std 1)."""
        _fit_standardisation(states.float(), self.state_mean, self.state_std)

    @torch.no_grad()
    def set_action_statistics(self, actions: Tensor, interactions: Optional[Tensor] = None) -> None:
        """Fit the standardisation of the action features on actions [N, 80, 4] (the distribution the critic will
        be queried on: executed actions and the alternatives, deployed candidates among them) and, with
        `CriticConfig.interactions`, of their plan-interaction features [N, F] (`interactions_of`)."""
        c = self.config
        if c.standardize_actions:
            _fit_standardisation(action_features(actions.float(), self.action_origin, c.velocity_scale,
                                                 c.accel_scale), self.action_feature_mean, self.action_feature_std)
        if c.interactions:
            if interactions is None:
                raise ValueError("critic: this critic reads plan interactions; pass their features to fit them")
            _fit_standardisation(interactions.float(), self.interaction_mean, self.interaction_std)
        if not (c.standardize_actions or c.interactions):
            raise ValueError("critic: set_action_statistics needs standardize_actions or interactions")

    def state_input(self, encoded: Mapping[str, Tensor], ego_dynamics: Optional[Tensor] = None,
                    raw: Optional[Mapping[str, Tensor]] = None) -> Tensor:
        """The state this critic reads [B, state_dim + context_dim]: `critic_state(encoded)`, followed by the ego's
        dynamics [B, 6] when the critic was trained with them (`CriticConfig.ego_dynamics`) and by the scene context
        of the raw (unnormalised) inputs when it reads plan interactions (`CriticConfig.interactions`); whichever it
        reads is required."""
        s = self._with_ego(critic_state(encoded), ego_dynamics)
        if not self.config.interactions:
            return s
        if raw is None:
            raise ValueError("critic: this critic reads plan interactions (CriticConfig.interactions): pass the raw "
                             "DiffusionPlanner inputs (raw=...) of the scenes")
        return torch.cat([s, plan_context(raw).to(s)], dim=-1)

    def _with_ego(self, s: Tensor, ego_dynamics: Optional[Tensor]) -> Tensor:
        if not self.config.ego_dynamics:
            return s
        if ego_dynamics is None:
            raise ValueError("critic: this critic reads the ego's dynamics (CriticConfig.ego_dynamics): pass "
                             "ego_dynamics [B, 6] (features.ego_dynamics of each scene)")
        if tuple(ego_dynamics.shape) != (s.shape[0], EGO_DYNAMICS_DIM):
            raise ValueError(f"critic: ego_dynamics must be [{s.shape[0]}, {EGO_DYNAMICS_DIM}], got "
                             f"{tuple(ego_dynamics.shape)}")
        return torch.cat([s, ego_dynamics.to(s)], dim=-1)

    def normalize_state(self, s: Tensor) -> Tensor:
        """(s − mean) / std of the state part (without the scene context), what every network of the critic reads."""
        s = s[..., :self.config.state_dim]
        return (s.to(self.state_mean.dtype) - self.state_mean) / self.state_std

    def _check(self, s: Tensor, a: Optional[Tensor] = None) -> None:
        c = self.config
        width = c.state_dim + (c.context_dim if a is not None else 0)
        if s.shape[-1] != width and not (a is None and s.shape[-1] == c.state_dim + c.context_dim):
            raise ValueError(f"critic: state has width {s.shape[-1]}, the critic reads {width} "
                             f"(critic_state of a D={c.encoder_hidden_dim} encoder"
                             f"{', + the ego dynamics' if c.ego_dynamics else ''}"
                             f"{', + the scene context' if c.interactions else ''}; build it with state_input)")
        if a is not None:
            if tuple(a.shape[-2:]) != (c.future_len, c.action_dim):
                raise ValueError(f"critic: actions must be [..., {c.future_len}, {c.action_dim}] normalised plans, "
                                 f"got {tuple(a.shape)}")
            if tuple(a.shape[:s.dim() - 1]) != tuple(s.shape[:-1]):
                raise ValueError(f"critic: action leading dims {tuple(a.shape[:-2])} do not start with the state's "
                                 f"{tuple(s.shape[:-1])}")

    def plans_in_metres(self, a: Tensor) -> Tensor:
        """Normalised plans [..., T, 4] -> ego-frame [..., T, 3] (x, y in m, heading atan2(sin, cos))."""
        return ego_plan_in_metres(a, self.action_mean, self.action_std)

    def interactions_of(self, s: Tensor, a: Tensor) -> Tensor:
        """Raw plan-interaction features [*S, *K, F] of plans a [*S, *K, T, 4] in the scenes of s [*S, Ds + Dc]
        (their context part); S is one batch dim."""
        c = self.config
        context = s[..., c.state_dim:]
        k_dims = a.shape[s.dim() - 1:-2]
        plans = self.plans_in_metres(a.to(self.action_mean.dtype)).reshape(s.shape[0], -1, *a.shape[-2:-1], 3)
        f = plan_interactions(context.to(plans.dtype), plans, *c.context_slots[:2], c.context_slots[3],
                              features=c.interaction_features)
        return f.reshape(*s.shape[:-1], *k_dims, f.shape[-1])

    def features(self, a: Tensor, interactions: Optional[Tensor] = None) -> Tensor:
        """The action features the Q heads read: `action_features` (standardised with `standardize_actions`),
        followed by the standardised plan-interaction features [..., F] when the critic reads them."""
        c = self.config
        f = action_features(a, self.action_origin, c.velocity_scale, c.accel_scale)
        if c.standardize_actions:
            f = (f - self.action_feature_mean.to(f.dtype)) / self.action_feature_std.to(f.dtype)
        if c.interactions:
            if interactions is None:
                raise ValueError("critic: this critic reads plan interactions: pass their features")
            x = (interactions.to(f.dtype) - self.interaction_mean.to(f.dtype)) / self.interaction_std.to(f.dtype)
            f = torch.cat([f, x], dim=-1)
        return f

    def _inputs(self, s: Tensor, a: Tensor) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
        """(standardised state, action features, raw plan interactions or None) of plans a in the scenes of s."""
        self._check(s, a)
        a = a.to(self.action_origin.dtype)
        inter = self.interactions_of(s, a) if self.config.interactions else None
        return self.normalize_state(s), self.features(a, inter), inter

    def q_both(self, s: Tensor, a: Tensor) -> Tuple[Tensor, Tensor]:
        """(Q1, Q2), each [*S, *K]; the action features are computed once."""
        s, f, _ = self._inputs(s, a)
        return self.q_nets[0](s, f), self.q_nets[1](s, f)

    def q1(self, s: Tensor, a: Tensor) -> Tensor:
        return self.q_both(s, a)[0]

    def q2(self, s: Tensor, a: Tensor) -> Tensor:
        return self.q_both(s, a)[1]

    def subscore_logits(self, s: Tensor, a: Tensor) -> Tensor:
        """Logits [*S, *K, M] of the predicted sub-scores, M = `CriticConfig.subscore_heads` in order."""
        if self.subscores is None:
            raise ValueError("critic: this critic has no sub-score heads (CriticConfig.subscore_heads)")
        s, f, _ = self._inputs(s, a)
        return self.subscores(s, f)

    def q(self, s: Tensor, a: Tensor) -> Tensor:
        """What selection and guidance rank by, [*S, *K]: Q̄ = ½(Q1 + Q2), or with sub-score heads the
        combination `CriticConfig.score` names (module docstring; "pdm" normalises progress over the last axis K of
        the plans, a plan queried without one being a set of its own)."""
        c = self.config
        sn, f, inter = self._inputs(s, a)
        if c.score == "q" or c.score == "multipliers_x_q":
            q_bar = 0.5 * (self.q_nets[0](sn, f) + self.q_nets[1](sn, f))
            if c.score == "q":
                return q_bar
        m = torch.sigmoid(self.subscores(sn, f))
        value = {name: m[..., i] for i, name in enumerate(c.subscore_heads)}
        keep = torch.stack([value[n] for n in MULTIPLIERS if n in value], -1).prod(-1)
        if c.score == "multipliers_x_q":
            return keep * q_bar.clamp_min(0.0)
        progress = inter.unflatten(-1, (-1, len(c.interaction_features)))[
            ..., c.progress_index, c.interaction_features.index("route_progress")].to(f).clamp_min(0.0)
        if c.score == "multipliers_x_progress":
            return keep * progress
        weighted = keep * progress  # PDM: progress over the best of the plans that pass the multipliers
        has_set = a.dim() - 2 > s.dim() - 1  # a K axis after the state's dims (else each plan is its own set)
        best = weighted.amax(-1, keepdim=True) if has_set else weighted
        ep = torch.where(best > c.pdm_progress_threshold, weighted / best.clamp_min(1e-6), torch.ones_like(best))
        w = torch.tensor(c.pdm_weights, dtype=f.dtype, device=f.device)
        terms = torch.stack([ep, *(value[t] for t in WEIGHTED)], -1)
        return keep * (terms * w).sum(-1) / w.sum()

    def v(self, s: Tensor) -> Tensor:
        self._check(s)
        return self.value(self.normalize_state(s))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


# ---------------------------------------------------------------------------------------------------- checkpoint
def save_critic(path: Union[str, Path], critic: Critic, metadata: Optional[Mapping[str, Any]] = None) -> Path:
    """Write the critic with `save_checkpoint(kind="critic")` (weights under "critic", `CriticConfig` as config)."""
    return save_checkpoint(path, {"critic": critic}, critic.config, None, metadata, kind=CRITIC_KIND)


def load_critic(path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> Critic:
    """Load a critic checkpoint strictly (kind, config, every weight), in eval mode on `device`."""
    ckpt = load_checkpoint(path, kind=CRITIC_KIND, state_dicts=("critic",), what="a critic")
    config = ckpt.config_as(CriticConfig, str(path), "critic")
    if config.state_layout_version != STATE_LAYOUT_VERSION:
        raise CheckpointError(f"{path}: the critic reads state layout v{config.state_layout_version}, this "
                              f"rapid-planner builds v{STATE_LAYOUT_VERSION}")
    critic = Critic(config)
    load_state_dict_strict(critic, ckpt.state_dicts["critic"], str(path))
    critic.metadata = dict(ckpt.metadata)  # type: ignore[attr-defined]
    return critic.to(device).eval().requires_grad_(False)


__all__ = ["Critic", "CriticConfig", "QNetwork", "ValueFunction", "SubscoreHeads", "HEAD_SUBSCORES", "MULTIPLIERS", "SCORES", "critic_state", "critic_state_dim",
           "action_features", "save_critic", "load_critic", "NEAREST_AGENTS", "NEAREST_LANES"]
