"""`rapid train-critic` (Stage 2, paper III-E and Alg. 1 "Critic Training (IQL)"): Implicit Q-Learning on the buffer.

Per step, on a batch (s, a, r, s', done) of the replay buffer:

    L_V(ζ) = E[ L2^τ( Q_φ⁻(s, a) − V_ζ(s) ) ],  L2^τ(u) = |τ − 1{u < 0}| u²       (expectile regression, Alg. 1)
    y      = r + γ (1 − done) V_ζ(s')                                              (after the V step, as in Alg. 1)
    L_Q(φ) = E[ Σ_{i=1,2} ( y − Q_φ,i(s, a) )² ]
    φ⁻    ← (1 − ρ) φ⁻ + ρ φ                                                       (Polyak, ρ = 0.005)

Q_φ⁻ is the mean of the twin target heads (`v_target="mean"`, the paper's Q̄); `"min"` gives CORL / IQL's
pessimistic target. The frozen critic written at the end holds the twin *target* heads (the paper guides and selects
with Q̄ of the target critics) and V.

Discount. One transition per 0.1 s and a reward that already scores the whole 8 s plan: r_k and r_{k+1} judge
almost the same future, so a long horizon mostly re-counts it, and Q(s, a) = r(s, a) + γ E[V(s') | s, a] where the
action changes s' only through the 0.1 s it is executed. With γ = 0.99 the action-dependent part r is ~1 % of Q
(≈ r / (1 − γ) = 100) and the bootstrapping noise of V(s') swamps the ranking the critic is for; γ = 0.9 (a horizon
of ~10 steps = 1 s) keeps r at ~10 % of Q while the value still sees where the executed step leads. We default to
0.9; `--gamma 0.99` is the offline-RL reference and `--gamma 0` a pure reward regressor (a contextual bandit).

Many actions per state (a buffer with alternatives, `BufferConfig.teacher_samples` etc.; issue 18). Every alternative
a_j of a state is regressed too, towards y_j = r_j + γ V(s') with the executed action's s' (0.1 s later the 8 s plans
of one state have barely begun to differ), weighted by `alternatives_weight` and averaged over the A alternatives;
V stays the expectile of Q over the executed (behaviour) actions, as in IQL. Time limits: no scenario ends in a
terminal state (a collision does not stop a nuPlan simulation), so with `bootstrap_time_limits` the last step of a
rollout bootstraps V(s') (s' = s stored there) instead of ending the return.

Within-state loss (`within_state_weight`; ours, issue 18). Deployment only compares the K candidates of one state,
but L_Q spends most of its fit on what differs between states (the level of r). Over the executed action and the
alternatives drawn for a state (a_0 … a_A, targets y_j) the within-state loss regresses the centred values,

    L_W(φ) = E_s[ Σ_{i=1,2} mean_j ( (Q_φ,i(s, a_j) − mean_k Q_φ,i(s, a_k)) − (y_j − mean_k y_k) )² ],

which is zero for any Q that ranks and spaces the actions of each state as y does, whatever its level; it is added
to L_Q with this weight (0: the paper's loss only).
Ranking loss (`ranking_weight`; ours, issue 18). What deployment needs of Q is the order of a state's actions, and
most of a state's pairs differ by a little (two safe plans, one a few metres longer) while a few differ by a lot (a
collision), so a squared error spends its fit on the few. The pairwise logistic loss (RankNet) weighs every ordered
pair alike: over the same actions, for each pair with y_j − y_k > `ranking_margin`,
    L_R(φ) = Σ_{i=1,2} mean_{(j, k)} log(1 + exp(−(Q_φ,i(s, a_j) − Q_φ,i(s, a_k)) / `ranking_temperature`)),
added to L_Q with this weight; with `ranking_by_difference` each pair is weighted by y_j − y_k, so that a pair
of a safe plan and a collision counts more than two safe plans a metre apart. The measured effect is in
`results/critic/README.md`.

Ego dynamics (`ego_dynamics`; issue 18). The encoder summary carries no ego speed (see `models.critic`); with this
option s and s' are the summary followed by the ego's dynamics the buffer stores (`ReplayBuffer.with_ego_dynamics`),
the state `Critic.state_input` builds at run time.

Plan interactions (`interactions`; issue 18). The Q heads also read `features.plan_interactions` of each action with
its state's scene (the buffer's format-4 context). They are computed once for every stored action before training
(`buffer_interactions`), so a step costs what it did without them.

Sub-score heads (`subscore_heads`; issue 18). Each named scorer sub-score gets a state-free head predicting its
value m̂ = σ(logit) (`models.critic.SubscoreHeads`), trained in the same step with its own optimiser by a binary
cross-entropy on the sub-scores the buffer stores of the executed action and of the alternatives drawn (a buffer of
format 5), L_M = mean over plans and heads of BCE(logit_m, m) (soft targets for the graded ones); `score` then says
how Q̄ and the heads combine into what the critic ranks by. The held-out evaluation reports, per head, the AUC with
which m̂ separates the plans the scorer marks down (m < 1) and its mean absolute error.

Batches are drawn with replacement, 50/50 from the two sources when the buffer has both (`balance_sources`), from
the training scenarios; whole scenarios (`held_out_fraction`) are held out to measure the ranking quality:
Spearman's ρ between Q̄(s, a) and r on held-out transitions. The loop, snapshots, resume and data parallelism are
`trainer.Trainer`'s: training resumes from `OUT/train_state.pt` (written atomically every `save_every` steps; a changed
configuration is refused); `OUT/losses.png` plots the curves, `OUT/metrics.json` the numbers.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Union

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from rapid_planner.atomic_io import atomic_write_json
from rapid_planner.checkpoint import load_state_dict_strict
from rapid_planner.features.diffusion_planner_features import FeatureConfig
from rapid_planner.figures import pyplot, save_figure
from rapid_planner.models.critic import Critic, CriticConfig, save_critic
from rapid_planner.rank_correlation import roc_auc, spearman
from rapid_planner.training.replay_buffer import SOURCES, SUBSCORES, ReplayBuffer, ReplayBufferError, load_buffer
from rapid_planner.training.iql_config import RESUMABLE_FIELDS, IQLConfig
from rapid_planner.training.trainer import Distributed, Stage, Trainer, ema_update

TRAIN_STATE_FILE = "train_state.pt"
CRITIC_FILE = "critic.pt"


# ---------------------------------------------------------------------------------------------------- the losses
def asymmetric_l2_loss(u: Tensor, tau: float) -> Tensor:
    """Expectile loss E[ |τ − 1{u < 0}| u² ] (IQL Eq. 2; L2^τ of Alg. 1)."""
    return torch.mean(torch.abs(tau - (u < 0).to(u.dtype)) * u.square())


def td_target(reward: Tensor, next_v: Tensor, done: Tensor, gamma: float) -> Tensor:
    """y = r + γ (1 − done) V(s')."""
    return reward + gamma * (1.0 - done.to(reward.dtype)) * next_v


def td_loss(q1: Tensor, q2: Tensor, y: Tensor) -> Tensor:
    """L_Q = E[ Σ_i (y − Q_i)² ] (Alg. 1: the sum over the twin heads, the mean over the batch)."""
    return torch.mean((y - q1).square() + (y - q2).square())


def ranking_loss(q1: Tensor, q2: Tensor, y: Tensor, temperature: float, margin: float,
                 by_difference: bool = False) -> Tensor:
    """L_R over [B, J] values of J actions per state (the module docstring): Σ_i of the mean, over the ordered
    pairs (j, k) of one state with y_j − y_k > `margin`, of log(1 + exp(−(Q_i(s, a_j) − Q_i(s, a_k)) / T));
    `by_difference`: a weighted mean, each pair weighted by y_j − y_k."""
    dy = y[:, :, None] - y[:, None, :]
    better = (dy > margin).to(q1.dtype)  # [B, J, J]
    if by_difference:
        better = better * dy
    pairs = better.sum().clamp_min(1e-6)
    return sum((nn.functional.softplus(-(q[:, :, None] - q[:, None, :]) / temperature) * better).sum() / pairs
               for q in (q1, q2))


def within_state_loss(q1: Tensor, q2: Tensor, y: Tensor) -> Tensor:
    """L_W over [B, J] values of J actions per state (the module docstring): Σ_i mean_{s,j} of the squared error of
    the state-centred values."""
    dy = y - y.mean(-1, keepdim=True)
    return sum(torch.mean(((q - q.mean(-1, keepdim=True)) - dy).square()) for q in (q1, q2))


# ---------------------------------------------------------------------------------------------------- the learner
class ImplicitQLearning:
    """V, twin Q, target twin Q and their optimisers; `train_step(batch)` is one step of Alg. 1 Stage 2 (gradients
    averaged over the processes of a data-parallel run, `dist`)."""

    def __init__(self, critic: Critic, config: IQLConfig, dist: Optional[Distributed] = None):
        self.config = config
        self.dist = dist or Distributed()
        self.critic = critic
        self.target_q = copy.deepcopy(critic.q_nets).requires_grad_(False)
        self.q_optimizer = torch.optim.Adam(critic.q_nets.parameters(), lr=config.lr)
        self.v_optimizer = torch.optim.Adam(critic.value.parameters(), lr=config.lr)
        self.m_optimizer = (torch.optim.Adam(critic.subscores.parameters(), lr=config.lr)
                            if critic.subscores is not None else None)
        self.step = 0

    def target_q_value(self, s: Tensor, f: Tensor) -> Tensor:
        """Q_φ⁻(s, a): mean (or min) of the target heads, on the action features f of a."""
        q1, q2 = self.target_q[0](s, f), self.target_q[1](s, f)
        return 0.5 * (q1 + q2) if self.config.v_target == "mean" else torch.minimum(q1, q2)

    def _reduce_and_clip(self, params: Iterable[nn.Parameter]) -> None:
        params = list(params)
        self.dist.average_gradients(params)
        if self.config.grad_clip is not None:
            nn.utils.clip_grad_norm_(params, self.config.grad_clip)

    def _update_v(self, s: Tensor, f: Tensor, log: Dict[str, float]) -> Tensor:
        """Expectile regression of V(s) towards the target Q (L_V); s standardised, f the action features."""
        with torch.no_grad():
            target = self.target_q_value(s, f)
        v = self.critic.value(s)
        adv = target - v
        v_loss = asymmetric_l2_loss(adv, self.config.expectile)
        self.v_optimizer.zero_grad(set_to_none=True)
        v_loss.backward()
        self._reduce_and_clip(self.critic.value.parameters())
        self.v_optimizer.step()
        log["v_loss"] = float(v_loss.detach())
        log["v_mean"] = float(v.detach().mean())
        return adv.detach()

    def _update_q(self, s: Tensor, f: Tensor, r: Tensor, s_next: Tensor, done: Tensor,
                  log: Dict[str, float], fa: Optional[Tensor] = None, alt_r: Optional[Tensor] = None) -> None:
        """TD regression of both heads towards y = r + γ (1 − done) V(s') (L_Q); s, s' standardised, f the action
        features. With alternatives (their features fa [B, A, F], alt_r [B, A]) their TD loss, towards
        r_j + γ (1 − done) V(s'), is added."""
        c = self.config
        if c.bootstrap_time_limits:
            done = torch.zeros_like(done)
        with torch.no_grad():
            next_v = self.critic.value(s_next)
            y = td_target(r * c.reward_scale, next_v, done, c.gamma)
        q1, q2 = self.critic.q_nets[0](s, f), self.critic.q_nets[1](s, f)
        q_loss = td_loss(q1, q2, y)
        if fa is not None and fa.shape[1] and (c.alternatives_weight > 0 or c.within_state_weight > 0
                                               or c.ranking_weight > 0):
            y_alt = td_target(alt_r * c.reward_scale, next_v[:, None], done[:, None], c.gamma)
            qa1, qa2 = self.critic.q_nets[0](s, fa), self.critic.q_nets[1](s, fa)
            alt_loss = td_loss(qa1, qa2, y_alt)
            log["q_alt_loss"] = float(alt_loss.detach())
            q_loss = q_loss + c.alternatives_weight * alt_loss
            every = (torch.cat([q1[:, None], qa1], 1), torch.cat([q2[:, None], qa2], 1),
                     torch.cat([y[:, None], y_alt], 1))
            if c.within_state_weight > 0:
                w_loss = within_state_loss(*every)
                log["q_within_loss"] = float(w_loss.detach())
                q_loss = q_loss + c.within_state_weight * w_loss
            if c.ranking_weight > 0:
                r_loss = ranking_loss(*every, c.ranking_temperature, c.ranking_margin, c.ranking_by_difference)
                log["q_ranking_loss"] = float(r_loss.detach())
                q_loss = q_loss + c.ranking_weight * r_loss
        self.q_optimizer.zero_grad(set_to_none=True)
        q_loss.backward()
        self._reduce_and_clip(self.critic.q_nets.parameters())
        self.q_optimizer.step()
        log["q_loss"] = float(q_loss.detach())
        log["q_mean"] = float((0.5 * (q1 + q2)).detach().mean())

    def _update_subscores(self, s: Tensor, f: Tensor, fa: Optional[Tensor], batch: Mapping[str, Tensor],
                          log: Dict[str, float]) -> None:
        """BCE of the sub-score heads on the sub-scores of the executed action and the drawn alternatives (L_M)."""
        heads = self.critic.subscores
        cols = [SUBSCORES.index(m) for m in self.critic.config.subscore_heads]
        logits, target = [heads(s, f)], [batch["subscores"][:, cols]]
        if fa is not None and "alt_subscores" in batch:
            logits.append(heads(s, fa).flatten(0, 1))
            target.append(batch["alt_subscores"][..., cols].flatten(0, 1))
        loss = nn.functional.binary_cross_entropy_with_logits(torch.cat(logits),
                                                              torch.cat(target).to(s.dtype).clamp(0.0, 1.0))
        self.m_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._reduce_and_clip(heads.parameters())
        self.m_optimizer.step()
        log["subscore_loss"] = float(loss.detach())

    def _update_target(self) -> None:
        """φ⁻ ← (1 − ρ) φ⁻ + ρ φ."""
        ema_update(self.target_q, self.critic.q_nets, 1.0 - self.config.polyak)

    def train_step(self, batch: Mapping[str, Tensor]) -> Dict[str, float]:
        """One IQL step on a batch {state, action, reward, next_state, done} (float32 on the critic's device)."""
        self.critic.train()
        log: Dict[str, float] = {}
        s, s_next = self.critic.normalize_state(batch["state"]), self.critic.normalize_state(batch["next_state"])
        f = self.critic.features(batch["action"].to(s.dtype), batch.get("interaction"))
        self._update_v(s, f, log)
        fa = (self.critic.features(batch["alt_action"].to(s.dtype), batch.get("alt_interaction"))
              if "alt_action" in batch else None)
        alt_r = batch["alt_reward"].to(s.dtype) if "alt_reward" in batch else None
        self._update_q(s, f, batch["reward"].to(s.dtype), s_next, batch["done"], log, fa, alt_r)
        if self.m_optimizer is not None:
            self._update_subscores(s, f, fa, batch, log)
        self._update_target()
        self.step += 1
        return log

    def frozen_critic(self) -> Critic:
        """The critic to deploy: target twin heads + V, eval mode, no gradients."""
        frozen = copy.deepcopy(self.critic)
        frozen.q_nets.load_state_dict(self.target_q.state_dict())
        return frozen.eval().requires_grad_(False)

    def state_dict(self) -> Dict[str, Any]:
        return {"critic": self.critic.state_dict(), "target_q": self.target_q.state_dict(),
                "q_optimizer": self.q_optimizer.state_dict(), "v_optimizer": self.v_optimizer.state_dict(),
                "step": self.step,
                **({"m_optimizer": self.m_optimizer.state_dict()} if self.m_optimizer is not None else {})}

    def load_state_dict(self, d: Mapping[str, Any], source: str) -> None:
        load_state_dict_strict(self.critic, d["critic"], f"{source} (critic)")
        load_state_dict_strict(self.target_q, d["target_q"], f"{source} (target_q)")
        self.q_optimizer.load_state_dict(d["q_optimizer"])
        self.v_optimizer.load_state_dict(d["v_optimizer"])
        if self.m_optimizer is not None:
            self.m_optimizer.load_state_dict(d["m_optimizer"])
        self.step = int(d["step"])


# ---------------------------------------------------------------------------------------------------- data
class BatchSampler:
    """Batches with replacement from a buffer on a device, optionally 50/50 over sources; seeded."""

    def __init__(self, buffer: ReplayBuffer, device: Union[str, torch.device], balance_sources: bool,
                 generator: torch.Generator, alternatives_per_step: int = 0,
                 interactions: Optional[Mapping[str, Tensor]] = None, subscores: bool = False):
        """`interactions`: the plan-interaction features of the buffer's actions ({"interaction": [N, F],
        "alt_interaction": [N, A, F]}, `buffer_interactions`), drawn with their actions; `subscores`: draw the
        actions' sub-scores too (for the sub-score heads)."""
        self.device = torch.device(device)
        self.alternatives_per_step = int(alternatives_per_step)
        self.data = {"state": buffer.state, "next_state": buffer.next_state, "action": buffer.action,
                     "reward": buffer.reward, "done": buffer.done}
        if buffer.alt_reward.shape[1]:
            self.data.update(alt_action=buffer.alt_action, alt_reward=buffer.alt_reward)
        if subscores:
            self.data["subscores"] = buffer.subscores
            if "alt_action" in self.data and buffer.alt_subscores is not None:
                self.data["alt_subscores"] = buffer.alt_subscores
        if interactions is not None:
            self.data["interaction"] = interactions["interaction"]
            if "alt_action" in self.data:
                self.data["alt_interaction"] = interactions["alt_interaction"]
        self.data = {k: v.to(self.device) for k, v in self.data.items()}
        self.generator = generator
        groups = [torch.nonzero(buffer.source == i).flatten() for i in range(len(SOURCES))]
        groups = [g for g in groups if len(g)]
        self.groups = groups if balance_sources and len(groups) > 1 else [torch.arange(len(buffer))]

    def sample(self, batch_size: int, dist: Optional[Distributed] = None) -> Dict[str, Tensor]:
        """A batch of `batch_size` (with `dist`: this process's share of it; every process draws the same one)."""
        sizes = [batch_size // len(self.groups)] * len(self.groups)
        sizes[0] += batch_size - sum(sizes)
        idx = torch.cat([g[torch.randint(len(g), (n,), generator=self.generator)] for g, n in zip(self.groups, sizes)])
        if dist is not None:
            idx = dist.share(idx)
        idx = idx.to(self.device)
        out = {k: v[idx] for k, v in self.data.items()}
        a = out["alt_reward"].shape[1] if "alt_reward" in out else 0
        if a and 0 < self.alternatives_per_step < a:  # an unbiased draw of the mean alternative loss
            pick = torch.randint(a, (len(idx), self.alternatives_per_step), generator=self.generator).to(self.device)
            out["alt_action"] = out["alt_action"].gather(
                1, pick[:, :, None, None].expand(-1, -1, *out["alt_action"].shape[2:]))
            out["alt_reward"] = out["alt_reward"].gather(1, pick)
            for key in ("alt_interaction", "alt_subscores"):
                if key in out:
                    out[key] = out[key].gather(1, pick[:, :, None].expand(-1, -1, out[key].shape[-1]))
        for k in ("state", "next_state", "action", "reward", "alt_action", "alt_reward", "interaction",
                  "alt_interaction", "subscores", "alt_subscores"):
            if k in out:
                out[k] = out[k].float()
        return out


def buffer_states(critic: Critic, buffer: ReplayBuffer, rows: Union[slice, Tensor]) -> Tensor:
    """The states of `rows` as the critic's q reads them: s, followed by the scene context when it reads plan
    interactions (a buffer without one is refused)."""
    s = buffer.state[rows]
    if not critic.config.interactions:
        return s
    if buffer.context is None:
        raise ReplayBufferError("the critic reads plan interactions, but the buffer stores no scene context (shard "
                                "format < 4); rebuild it with `rapid build-buffer`")
    return torch.cat([s.float(), buffer.context[rows].float()], dim=-1)


@torch.no_grad()
def buffer_interactions(critic: Critic, buffer: ReplayBuffer, chunk: int = 16, progress: bool = False
                        ) -> Dict[str, Tensor]:
    """The raw plan-interaction features of every stored action, {"interaction": [N, F], "alt_interaction":
    [N, A, F]} (float16), in chunks of states."""
    from tqdm import tqdm

    inter, alt = [], []
    for i in tqdm(range(0, len(buffer), chunk), disable=not progress, desc="plan interactions", unit="chunk"):
        s = buffer_states(critic, buffer, slice(i, i + chunk)).float()
        a = torch.cat([buffer.action[i:i + chunk, None].float(), buffer.alt_action[i:i + chunk].float()], 1)
        f = critic.interactions_of(s, a).to(torch.float16)
        inter.append(f[:, 0])
        alt.append(f[:, 1:])
    return {"interaction": torch.cat(inter), "alt_interaction": torch.cat(alt)}


@torch.no_grad()
def evaluate(critic: Critic, buffer: ReplayBuffer, device: Union[str, torch.device], chunk: int = 4096) -> Dict[str, float]:
    """Ranking quality on `buffer`: Spearman ρ(Q̄, r) overall and per source, and mean |Q̄ − r|-free stats."""
    critic.eval()
    qs = []
    for i in range(0, len(buffer), chunk):
        s = buffer_states(critic, buffer, slice(i, i + chunk)).to(device).float()
        a = buffer.action[i:i + chunk].to(device).float()
        qs.append(critic.q(s, a).cpu())
    q = torch.cat(qs) if qs else torch.zeros(0)
    out = {"spearman_q_r": spearman(q, buffer.reward), "q_mean": float(q.mean()) if len(q) else float("nan"),
           "transitions": len(buffer)}
    for i, name in enumerate(SOURCES):
        m = buffer.source == i
        if int(m.sum()) > 1:
            out[f"spearman_q_r_{name}"] = spearman(q[m], buffer.reward[m])
    if buffer.alt_reward.shape[1]:
        out.update(within_state_ranking(critic, buffer, device, chunk=max(1, chunk // 32)))
    if critic.subscores is not None:
        out.update(subscore_fit(critic, buffer, device, chunk=max(1, chunk // 32)))
    return out


@torch.no_grad()
def subscore_fit(critic: Critic, buffer: ReplayBuffer, device: Union[str, torch.device], chunk: int = 128
                 ) -> Dict[str, float]:
    """Per sub-score head, over every stored action of `buffer` (the alternatives' too when it stores their
    sub-scores): the ROC AUC with which low m̂ finds the plans the scorer marks down (m < 1) and the mean |m̂ − m|."""
    names = critic.config.subscore_heads
    cols = [SUBSCORES.index(m) for m in names]
    predicted, actual = [], []
    alts = buffer.alt_subscores is not None and buffer.alt_reward.shape[1] > 0
    for i in range(0, len(buffer), chunk):
        s = buffer_states(critic, buffer, slice(i, i + chunk)).to(device).float()
        a, sub = buffer.action[i:i + chunk, None], buffer.subscores[i:i + chunk, None]
        if alts:
            a = torch.cat([a, buffer.alt_action[i:i + chunk]], 1)
            sub = torch.cat([sub, buffer.alt_subscores[i:i + chunk]], 1)
        predicted.append(torch.sigmoid(critic.subscore_logits(s, a.to(device).float())).flatten(0, 1).cpu())
        actual.append(sub.flatten(0, 1)[:, cols].float())
    x, y = torch.cat(predicted), torch.cat(actual)
    out = {}
    for j, m in enumerate(names):
        out[f"subscore_auc_{m}"] = roc_auc(-x[:, j], y[:, j] < 1)
        out[f"subscore_mae_{m}"] = float((x[:, j] - y[:, j]).abs().mean())
    return out


@torch.no_grad()
def within_state_ranking(critic: Critic, buffer: ReplayBuffer, device: Union[str, torch.device],
                         chunk: int = 128, spread_min: float = 0.02) -> Dict[str, float]:
    """Per state, Spearman(Q̄, r) over its executed action and its alternatives: the median over the states whose
    rewards spread (std ≥ `spread_min`), and the mean reward regret of the critic's argmax over that set."""
    rho, regret = [], []
    for i in range(0, len(buffer), chunk):
        s = buffer_states(critic, buffer, slice(i, i + chunk)).to(device).float()
        a = torch.cat([buffer.action[i:i + chunk, None], buffer.alt_action[i:i + chunk]], 1).to(device).float()
        r = torch.cat([buffer.reward[i:i + chunk, None], buffer.alt_reward[i:i + chunk]], 1)
        q = critic.q(s, a).cpu()
        for qi, ri in zip(q, r):
            regret.append(float(ri.max() - ri[int(qi.argmax())]))
            if float(ri.std(unbiased=False)) >= spread_min:
                rho.append(spearman(qi, ri))
    rho_ok = [x for x in rho if np.isfinite(x)]
    return {"within_state_spearman_median": float(np.median(rho_ok)) if rho_ok else float("nan"),
            "within_state_states": len(rho_ok), "within_state_regret": float(np.mean(regret)) if regret else float("nan")}


# ---------------------------------------------------------------------------------------------------- training
def critic_config_for(buffer: ReplayBuffer, config: IQLConfig) -> CriticConfig:
    """The critic matching the buffer's teacher (state width, ego normaliser) with the config's sizes."""
    m = buffer.manifest
    norm = m.get("state_normalizer_ego") or {"mean": [10.0, 0.0, 0.0, 0.0], "std": [20.0, 20.0, 1.0, 1.0]}
    hidden = int(m.get("encoder_hidden_dim", 0))
    sizes = dict(hidden_dim=config.hidden_dim, num_layers=config.num_layers, dropout=config.dropout,
                 ego_dynamics=bool(config.ego_dynamics), state_embed_dim=int(config.state_embed_dim),
                 state_dropout=float(config.state_dropout), interactions=bool(config.interactions),
                 subscore_heads=list(config.subscore_heads), score=config.score,
                 **({"interaction_features": list(config.interaction_features)}
                    if config.interaction_features else {}))
    if config.interactions:
        if buffer.context is None:
            raise ReplayBufferError(f"{config.buffer}: --interactions needs the scene context of every state, which "
                                    f"this buffer does not store (shard format < 4); rebuild it with "
                                    f"`rapid build-buffer`")
        fc = FeatureConfig.from_model_config((m.get("teacher") or {}).get("config") or {})
        sizes["context_slots"] = [fc.agent_num, fc.static_objects_num, fc.lane_num, fc.lane_len]
    cfg = CriticConfig.for_teacher(hidden, norm["mean"], norm["std"], **sizes) if hidden else \
        CriticConfig(state_dim=int(buffer.state.shape[1]), **sizes)
    cfg.standardize_actions = bool(config.standardize_actions)
    if cfg.interactions and cfg.context_dim != buffer.context.shape[1]:
        raise ReplayBufferError(f"{config.buffer}: the scene context has width {buffer.context.shape[1]}, the "
                                f"teacher's feature sizes {cfg.context_slots} give {cfg.context_dim}")
    if cfg.state_dim != buffer.state.shape[1]:
        raise ReplayBufferError(f"{config.buffer}: states have width {buffer.state.shape[1]}, the teacher's encoder "
                                f"(D={hidden}) gives {cfg.state_dim}")
    return cfg


class CriticStage(Stage):
    """IQL as a `trainer.Stage`: batches from the sampler, held-out evaluations every `eval_every` steps."""

    name = "train-critic"
    HISTORY_KEYS = ("v_loss", "q_loss", "q_mean", "v_mean")  # (+ "q_alt_loss" with alternatives)

    def __init__(self, learner: ImplicitQLearning, sampler: BatchSampler, held_buf: ReplayBuffer, config: IQLConfig,
                 dist: Distributed):
        self.learner, self.sampler, self.held_buf, self.config, self.dist = learner, sampler, held_buf, config, dist
        self.device = sampler.device
        self.evals: List[Dict[str, float]] = []

    def batch(self, step: int) -> Dict[str, Tensor]:
        return self.sampler.sample(self.config.batch_size, self.dist)

    def train_step(self, batch: Mapping[str, Tensor]) -> Dict[str, float]:
        return self.learner.train_step(batch)

    def postfix(self, means: Mapping[str, float]) -> Dict[str, str]:
        return {"q_loss": f"{means['q_loss']:.4f}", "v_loss": f"{means['v_loss']:.4f}"}

    def run_eval(self) -> None:
        if len(self.held_buf) and self.dist.main:
            self.evals.append({"step": self.learner.step,
                               **evaluate(self.learner.frozen_critic(), self.held_buf, self.device)})

    def after_step(self, step: int, trainer: Trainer) -> None:
        if self.config.eval_every and step % self.config.eval_every == 0:
            self.run_eval()

    def finish(self, trainer: Trainer) -> None:
        if not self.evals or self.evals[-1]["step"] != self.learner.step:
            self.run_eval()
            trainer.save()

    def state_dict(self) -> Dict[str, Any]:
        return {"learner": self.learner.state_dict(), "generator": self.sampler.generator.get_state(),
                "evals": self.evals}

    def load_state_dict(self, state: Mapping[str, Any], source: str) -> None:
        self.learner.load_state_dict(state["learner"], source)
        self.sampler.generator.set_state(state["generator"])
        self.evals = list(state["evals"])

    def history(self, points: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
        return None  # the curve goes into metrics.json at the end

    def curves(self, points: List[Dict[str, Any]]) -> Dict[str, List[float]]:
        keys = [*self.HISTORY_KEYS, *(["subscore_loss"] if points and "subscore_loss" in points[0] else [])]
        return {"step": [p["step"] for p in points], **{k: [p[k] for p in points] for k in keys}}

    def plot(self, points: List[Dict[str, Any]]) -> None:
        plot_losses(self.curves(points), self.evals, Path(self.config.out) / "losses.png")


def train_critic(config: IQLConfig, progress: bool = True, buffer: Optional[ReplayBuffer] = None) -> Dict[str, Any]:
    """Train (or resume) the IQL critic; writes critic.pt, losses.png and metrics.json to `config.out`."""
    out = Path(config.out)
    dist = Distributed.from_env(config.device)
    device = dist.device(config.device)
    buffer = buffer if buffer is not None else load_buffer(config.buffer)
    if config.ego_dynamics:  # s = critic_state ‖ ego dynamics, as `Critic.state_input` builds it at run time
        buffer = buffer.with_ego_dynamics(config.buffer)
    if config.progress_per_state:  # rewards as a candidate set of the state is scored (diagnose, PDM selection)
        buffer = buffer.with_progress_per_state(config.buffer)
    if (config.within_state_weight > 0 or config.ranking_weight > 0) and not buffer.alt_reward.shape[1]:
        raise ReplayBufferError(f"{config.buffer}: the within-state and ranking losses need a buffer "
                                f"with scored alternatives per state; this one stores one action per state "
                                f"(build it with teacher_samples / perturbations)")
    if config.subscore_heads and buffer.alt_reward.shape[1] and buffer.alt_subscores is None:
        raise ReplayBufferError(f"{config.buffer}: the sub-score heads learn from every action's sub-scores; this "
                                f"buffer stores none for its alternatives (shard format < 5); rebuild it with "
                                f"`rapid build-buffer`")
    train_buf, held_buf = buffer.split_by_scenario(config.held_out_fraction, config.seed)
    torch.manual_seed(config.seed)
    critic = Critic(critic_config_for(buffer, config))
    critic.set_state_statistics(train_buf.state[::max(1, len(train_buf) // 50_000)])
    interactions = buffer_interactions(critic, train_buf, progress=progress) if critic.config.interactions else None
    if critic.config.standardize_actions or interactions is not None:
        every = torch.cat([train_buf.action, train_buf.alt_action.flatten(0, 1).float()])
        stride = max(1, len(every) // 50_000)
        inter = None if interactions is None else torch.cat(
            [interactions["interaction"], interactions["alt_interaction"].flatten(0, 1)])[::stride].float()
        critic.set_action_statistics(every[::stride], inter)
    critic = critic.to(device)
    learner = ImplicitQLearning(critic, config, dist)
    sampler = BatchSampler(train_buf, device, config.balance_sources, torch.Generator().manual_seed(config.seed),
                           config.alternatives_per_step, interactions, subscores=bool(config.subscore_heads))
    stage = CriticStage(learner, sampler, held_buf, config, dist)
    trainer = Trainer(stage, out, total_steps=config.steps, config=dataclasses.asdict(config),
                      resumable=RESUMABLE_FIELDS, snapshot_file=TRAIN_STATE_FILE, log_every=config.log_every,
                      save_every=config.save_every, progress=progress, device=device, dist=dist,
                      restart_hint="delete it")
    trainer.resume()
    t0, start = time.perf_counter(), learner.step
    trainer.run()
    seconds = time.perf_counter() - t0
    frozen = learner.frozen_critic()
    if not dist.main:
        return {"steps": learner.step}
    history, evals = stage.curves(trainer.points), stage.evals
    final_eval = evals[-1] if evals else {}
    train_eval = evaluate(frozen, train_buf.subset(torch.arange(len(train_buf)) % max(1, len(train_buf) // 20000) == 0),
                          device)
    metrics = {"steps": learner.step, "steps_per_s": (learner.step - start) / seconds if seconds > 0 and
               learner.step > start else None, "held_out": final_eval, "train": train_eval,
               "train_transitions": len(train_buf), "held_out_transitions": len(held_buf),
               "critic_parameters": frozen.num_parameters()}
    meta = {"stage": "iql", "iql_config": dataclasses.asdict(config), "buffer_teacher": buffer.manifest.get("teacher"),
            "buffer_config": buffer.manifest.get("config"), "metrics": _json_safe(metrics)}
    save_critic(out / CRITIC_FILE, frozen.cpu(), meta)
    atomic_write_json(out / "metrics.json", _json_safe({**metrics, "history": history, "evals": evals}))
    return metrics


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def plot_losses(history: Mapping[str, List[float]], evals: List[Mapping[str, float]], path: Union[str, Path]) -> Path:
    """V and Q losses, mean Q̄ / V and the held-out Spearman ρ over training steps."""
    fig, axes = pyplot().subplots(1, 3, figsize=(13, 3.6))
    steps = history.get("step", [])
    axes[0].plot(steps, history.get("v_loss", []), label="L_V (expectile)")
    axes[0].plot(steps, history.get("q_loss", []), label="L_Q (TD, both heads)")
    if history.get("subscore_loss"):
        axes[0].plot(steps, history["subscore_loss"], label="L_M (sub-score heads, BCE)")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].legend()
    axes[1].plot(steps, history.get("q_mean", []), label="mean Q̄(s, a)")
    axes[1].plot(steps, history.get("v_mean", []), label="mean V(s)")
    axes[1].set_xlabel("step")
    axes[1].legend()
    if evals:
        axes[2].plot([e["step"] for e in evals], [e.get("spearman_q_r", float("nan")) for e in evals], "o-",
                     label="held-out Spearman(Q̄, r)")
        for name in SOURCES:
            key = f"spearman_q_r_{name}"
            if any(key in e for e in evals):
                axes[2].plot([e["step"] for e in evals], [e.get(key, float("nan")) for e in evals], ".--",
                             label=name)
        if any("within_state_spearman_median" in e for e in evals):
            axes[2].plot([e["step"] for e in evals], [e.get("within_state_spearman_median", float("nan"))
                                                      for e in evals], "s-", label="within-state median")
        for key in sorted({k for e in evals for k in e if k.startswith("subscore_auc_")}):
            axes[2].plot([e["step"] for e in evals], [e.get(key, float("nan")) for e in evals], "^:",
                         label=f"held-out AUC, {key[len('subscore_auc_'):]}")
        axes[2].legend(fontsize=7, ncol=2)
    axes[2].set_xlabel("step")
    axes[2].set_title("ranking quality")
    return save_figure(fig, path, dpi=100)


__all__ = ["IQLConfig", "ImplicitQLearning", "CriticStage", "asymmetric_l2_loss", "td_target", "td_loss", "spearman",
           "evaluate", "train_critic", "BatchSampler", "plot_losses", "subscore_fit"]
