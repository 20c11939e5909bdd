"""IQL (Stage 2): the losses against hand computation, the Polyak update, learning on a contextual bandit and a
chain MDP, and `train_critic` end to end (resume gives the same critic as an uninterrupted run)."""
from __future__ import annotations

import json
import re

import pytest
import torch
import torch.nn as nn

from rapid_planner.models.critic import Critic, CriticConfig, critic_state_dim, load_critic
from rapid_planner.rank_correlation import spearman
from rapid_planner.training.iql import (IQLConfig, ImplicitQLearning, asymmetric_l2_loss, ranking_loss, td_loss,
                                        td_target, train_critic, within_state_loss)
from rapid_planner.training.trainer import ema_update
from rapid_planner.training.replay_buffer import FORMAT_VERSION, SHARD_FORMAT, SOURCES, SUBSCORES
from rapid_planner.atomic_io import atomic_torch_save


@pytest.fixture(autouse=True)
def one_thread():
    """Small networks: one thread is fastest, and the machine is shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------------------------------------- hand checks
def test_asymmetric_l2_loss_matches_hand_computation():
    u = torch.tensor([-2.0, -0.5, 1.0, 3.0])
    # weights |τ − 1{u<0}|: 0.3, 0.3, 0.7, 0.7
    expected = (0.3 * 4.0 + 0.3 * 0.25 + 0.7 * 1.0 + 0.7 * 9.0) / 4
    assert asymmetric_l2_loss(u, 0.7).item() == pytest.approx(expected, rel=1e-6)
    assert asymmetric_l2_loss(u, 0.5).item() == pytest.approx(0.5 * u.square().mean().item(), rel=1e-6)


def test_expectile_minimiser_is_the_expectile():
    """argmin_v E[L2^τ(x − v)] over a constant v: the mean at τ = 0.5, above it at τ = 0.9."""
    x = torch.tensor([0.0, 0.0, 0.0, 1.0])
    grid = torch.linspace(0, 1, 10001)
    for tau, want in ((0.5, 0.25), (0.9, 0.75)):  # τ·(1 − v)·1 = (1 − τ)·3v  =>  v = τ / (3 − 2τ)
        losses = torch.stack([asymmetric_l2_loss(x - v, tau) for v in grid])
        assert grid[losses.argmin()].item() == pytest.approx(want, abs=2e-4)


def test_td_target_and_loss_match_hand_computation():
    r = torch.tensor([1.0, 0.5, 0.0])
    v_next = torch.tensor([2.0, 4.0, 10.0])
    done = torch.tensor([False, False, True])
    y = td_target(r, v_next, done, gamma=0.9)
    torch.testing.assert_close(y, torch.tensor([1.0 + 1.8, 0.5 + 3.6, 0.0]))
    q1 = torch.tensor([2.0, 4.0, 1.0])
    q2 = torch.tensor([3.0, 4.1, -1.0])
    expected = ((0.8 ** 2 + 0.2 ** 2) + (0.1 ** 2 + 0.0) + (1.0 + 1.0)) / 3
    assert td_loss(q1, q2, y).item() == pytest.approx(expected, rel=1e-5)


def test_within_state_loss_ignores_each_states_level():
    y = torch.tensor([[1.0, 2.0, 4.0], [0.0, 0.5, 0.1]])
    level = torch.tensor([[10.0], [-3.0]])  # a per-state offset costs nothing
    assert float(within_state_loss(y + level, y - level, y)) == pytest.approx(0.0, abs=1e-6)
    q = torch.tensor([[4.0, 2.0, 1.0], [0.0, 0.5, 0.1]])  # state 0 ranked backwards
    dq, dy = q[0] - q[0].mean(), y[0] - y[0].mean()
    expected = 2 * float(((dq - dy) ** 2).sum()) / 6  # both heads, mean over the 2 x 3 values
    assert float(within_state_loss(q, q, y)) == pytest.approx(expected)


def test_ranking_loss_matches_hand_computation_and_ignores_scale():
    import math

    y = torch.tensor([[0.0, 0.5, 1.0]])
    q = torch.tensor([[0.2, 0.1, 0.3]])  # pairs (better, worse): (1, 0) wrong, (2, 0), (2, 1) right
    t = 0.1
    pairs = [(1, 0), (2, 0), (2, 1)]
    expected = 2 * sum(math.log1p(math.exp(-(float(q[0, j]) - float(q[0, k])) / t)) for j, k in pairs) / 3
    assert float(ranking_loss(q, q, y, t, 0.01)) == pytest.approx(expected, rel=1e-5)
    # a per-state offset costs nothing, and ties within the margin are not ranked
    assert float(ranking_loss(q + 5.0, q - 2.0, y, t, 0.01)) == pytest.approx(expected, rel=1e-5)
    assert float(ranking_loss(q, q, torch.tensor([[0.0, 0.004, 0.008]]), t, 0.01)) == 0.0
    # weighted by the target differences (0.5, 1.0, 0.5)
    w = [0.5, 1.0, 0.5]
    weighted = 2 * sum(wi * math.log1p(math.exp(-(float(q[0, j]) - float(q[0, k])) / t))
                       for wi, (j, k) in zip(w, pairs)) / sum(w)
    assert float(ranking_loss(q, q, y, t, 0.01, by_difference=True)) == pytest.approx(weighted, rel=1e-5)
    # ranking right by a wide margin costs almost nothing, whatever the targets' spacing
    right = torch.tensor([[0.0, 10.0, 20.0]])
    assert float(ranking_loss(right, right, torch.tensor([[0.0, 0.01, 1.0]]), t, 0.005)) < 1e-6


def test_polyak_update_formula():
    target, source = nn.Linear(2, 2), nn.Linear(2, 2)
    with torch.no_grad():
        target.weight.fill_(1.0)
        target.bias.fill_(-1.0)
        source.weight.fill_(3.0)
        source.bias.fill_(1.0)
    ema_update(target, source, 1.0 - 0.25)  # the Polyak target update with ρ = 0.25
    torch.testing.assert_close(target.weight, torch.full((2, 2), 0.75 * 1.0 + 0.25 * 3.0))
    torch.testing.assert_close(target.bias, torch.full((2,), 0.75 * -1.0 + 0.25 * 1.0))
    torch.testing.assert_close(source.weight, torch.full((2, 2), 3.0))  # the source is untouched


def test_spearman_against_known_values():
    assert spearman(torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([10.0, 20.0, 25.0, 100.0])) == pytest.approx(1.0)
    assert spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, 2.0, 1.0])) == pytest.approx(-1.0)


# ---------------------------------------------------------------------------------------------------- learning
def tiny_critic(state_dim: int, seed: int = 0) -> Critic:
    torch.manual_seed(seed)
    return Critic(CriticConfig(state_dim=state_dim, encoder_hidden_dim=1, future_len=5, hidden_dim=64,
                               action_origin=[0.0, 0.0, 0.0, 0.0]))


def templates(k: int) -> torch.Tensor:
    """k distinct constant 'trajectories' [k, 5, 4]."""
    return torch.stack([torch.full((5, 4), 0.5 * (j - (k - 1) / 2)) for j in range(k)])


def fit(learner: ImplicitQLearning, data: dict, steps: int, batch: int, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    n = len(data["reward"])
    for _ in range(steps):
        idx = torch.randint(n, (batch,), generator=g)
        learner.train_step({k: v[idx] for k, v in data.items()})


@pytest.mark.slow
def test_iql_ranks_actions_of_a_contextual_bandit():
    """One-step problem (done = 1): r(s, a_j) = j/3 when s₀ > 0, else 1 − j/3; Q must rank the actions by reward."""
    g = torch.Generator().manual_seed(0)
    A = templates(4)
    n = 2048
    s = torch.randn(n, 4, generator=g)
    j = torch.randint(4, (n,), generator=g)
    r = torch.where(s[:, 0] > 0, j / 3, 1 - j / 3)
    data = {"state": s, "action": A[j], "reward": r, "next_state": s, "done": torch.ones(n, dtype=torch.bool)}
    learner = ImplicitQLearning(tiny_critic(4), IQLConfig(lr=1e-3, polyak=0.05, gamma=0.9,
                                                              bootstrap_time_limits=False))
    fit(learner, data, steps=400, batch=128)
    critic = learner.frozen_critic()
    s_test = torch.randn(256, 4, generator=g)
    q = critic.q(s_test, A.expand(256, 4, 5, 4))  # [256, 4]
    best = torch.where(s_test[:, 0] > 0, 3, 0)
    assert (q.argmax(1) == best).float().mean() >= 0.95
    r_test = torch.where(s_test[:, :1] > 0, torch.arange(4) / 3, 1 - torch.arange(4) / 3)
    assert spearman(q.flatten(), r_test.flatten()) > 0.8


@pytest.mark.slow
def test_iql_value_converges_to_the_expectile_on_a_chain():
    """Chain s₀ → s₁ → s₂ → s₃ (terminal), both actions in the data at every state, r = 1 for a₁ and 0 for a₀.
    V(s) is the τ-expectile of {Q(s, a₀), Q(s, a₁)} = τ + γ V(s'), so V(s_k) = τ (1 − γ^{4−k}) / (1 − γ)."""
    tau, gamma, n = 0.7, 0.9, 4
    eye = torch.eye(n)
    A = templates(2)
    rows = [(k, a) for k in range(n) for a in range(2)] * 64
    k = torch.tensor([row[0] for row in rows])
    a = torch.tensor([row[1] for row in rows])
    data = {"state": eye[k], "action": A[a], "reward": a.float(), "next_state": eye[torch.clamp(k + 1, max=n - 1)],
            "done": k == n - 1}
    learner = ImplicitQLearning(tiny_critic(n, seed=1), IQLConfig(lr=2e-3, polyak=0.05, gamma=gamma,
                                                                  expectile=tau, bootstrap_time_limits=False))
    fit(learner, data, steps=1200, batch=64)
    v = learner.frozen_critic().v(eye)
    expected = torch.tensor([tau * (1 - gamma ** (n - i)) / (1 - gamma) for i in range(n)])
    torch.testing.assert_close(v, expected, atol=0.08, rtol=0.0)
    assert v[-1].item() > 0.6  # the expectile, not the mean (0.5) over the two actions


@pytest.mark.slow
@pytest.mark.parametrize("weight", [1.0, 0.0])
def test_alternatives_teach_q_to_rank_actions_the_behaviour_never_took(weight):
    """Every state executes action 0 (one behaviour action, as the paper's buffer); its alternatives 1..3 are scored:
    r(s, a_j) = j/3 when s₀ > 0, else 1 − j/3. Only with the alternatives' TD loss can Q rank the actions of a state;
    time limits bootstrap (done = 1 rows are not terminal), which the ranking does not depend on."""
    g = torch.Generator().manual_seed(0)
    A = templates(4)
    n = 2048
    s = torch.randn(n, 4, generator=g)
    r_all = torch.where(s[:, :1] > 0, torch.arange(4) / 3, 1 - torch.arange(4) / 3)  # [n, 4]
    data = {"state": s, "action": A[0].expand(n, 5, 4), "reward": r_all[:, 0], "next_state": s,
            "done": torch.ones(n, dtype=torch.bool), "alt_action": A[1:].expand(n, 3, 5, 4),
            "alt_reward": r_all[:, 1:]}
    learner = ImplicitQLearning(tiny_critic(4), IQLConfig(lr=1e-3, polyak=0.05, gamma=0.5, alternatives_weight=weight))
    fit(learner, data, steps=400, batch=128)
    critic = learner.frozen_critic()
    s_test = torch.randn(256, 4, generator=g)
    q = critic.q(s_test, A.expand(256, 4, 5, 4))
    hit = (q.argmax(1) == torch.where(s_test[:, 0] > 0, 3, 0)).float().mean()
    if weight:
        assert hit >= 0.95
    else:
        assert hit < 0.8  # one action per state: Q of the others is whatever the network extrapolates


@pytest.mark.slow
def test_the_within_state_loss_ranks_small_action_effects_under_a_large_state_level():
    """r = 4 sin(3 s₁) (a level the network must spend its fit on) + 0.5 × (j/3 when s₀ > 0, else 1 − j/3): every
    state scores all four actions (the executed one and three alternatives). The within-state loss fits the action
    effect that the plain regression leaves in its residual (measured: 0.78 vs 0.56 of states ranked right)."""
    g = torch.Generator().manual_seed(0)
    A = templates(4)
    n = 2048
    s = torch.randn(n, 4, generator=g)
    r_all = 4 * torch.sin(3 * s[:, 1:2]) + 0.5 * torch.where(s[:, :1] > 0, torch.arange(4) / 3, 1 - torch.arange(4) / 3)
    data = {"state": s, "action": A[0].expand(n, 5, 4), "reward": r_all[:, 0], "next_state": s,
            "done": torch.ones(n, dtype=torch.bool), "alt_action": A[1:].expand(n, 3, 5, 4),
            "alt_reward": r_all[:, 1:]}
    s_test = torch.randn(512, 4, generator=g)
    hits = {}
    for weight in (0.0, 4.0):
        learner = ImplicitQLearning(tiny_critic(4), IQLConfig(lr=1e-3, polyak=0.05, gamma=0.0,
                                                              within_state_weight=weight))
        fit(learner, data, steps=1000, batch=128)
        q = learner.frozen_critic().q(s_test, A.expand(512, 4, 5, 4))
        hits[weight] = float((q.argmax(1) == torch.where(s_test[:, 0] > 0, 3, 0)).float().mean())
    assert hits[4.0] >= 0.7 and hits[4.0] >= hits[0.0] + 0.15, hits


def test_the_within_state_loss_needs_a_buffer_with_alternatives(tmp_path):
    buf = tmp_path / "buffer"
    write_synthetic_buffer(buf, scenarios=2, per_scenario=10)  # one action per state
    with pytest.raises(RuntimeError, match="need a buffer with scored alternatives"):
        train_critic(IQLConfig(buffer=str(buf), out=str(tmp_path / "c"), steps=2, hidden_dim=16,
                               within_state_weight=1.0), progress=False)


# ---------------------------------------------------------------------------------------------------- end to end
HIDDEN = 8


def write_synthetic_buffer(folder, scenarios: int = 6, per_scenario: int = 40, seed: int = 0,
                           ego_sign: bool = False) -> None:
    """A buffer folder in the on-disk format with a reward that depends on the action (its mean forward offset);
    with `ego_sign` the sign of that dependence is the sign of the stored ego dynamics' first value (vx), which the
    encoder summary does not carry."""
    g = torch.Generator().manual_seed(seed)
    ds = critic_state_dim(HIDDEN)
    shards = []
    for i in range(scenarios):
        n = per_scenario
        state = torch.randn(n, ds, generator=g)
        action = 0.3 * torch.randn(n, 80, 4, generator=g)
        ego = torch.randn(n, 6, generator=g)
        if ego_sign:  # plans offset as a whole; the summary is uninformative (constant), the action's effect is all
            state = torch.zeros_like(state)
            action = 0.3 * torch.randn(n, 1, 1, generator=g) + 0.02 * action
            reward = torch.sigmoid(5 * torch.sign(ego[:, 0]) * action[:, :, 0].mean(1))
        else:
            reward = torch.sigmoid(4 * action[:, :, 0].mean(1) + 0.5 * state[:, 0])
        shard = {"format": SHARD_FORMAT, "format_version": 3, "shard": i,
                 "scenario_tokens": [f"tok{i}"], "state": state.half(), "next_state": torch.roll(state, -1, 0).half(),
                 "action": action, "action_m": torch.zeros(n, 80, 3), "reward": reward,
                 "subscores": torch.zeros(n, len(SUBSCORES)), "done": torch.arange(n) == n - 1,
                 "source": (torch.arange(n) % len(SOURCES)).to(torch.int8), "scenario": torch.zeros(n, dtype=torch.int32),
                 "iteration": torch.arange(n, dtype=torch.int32), "ego_dynamics": ego,
                 "next_ego_dynamics": torch.roll(ego, -1, 0)}
        atomic_torch_save(shard, folder / "shards" / f"shard_{i:05d}.pt")
        shards.append([f"tok{i}"])
    manifest = {"format": "rapid-replay-buffer", "format_version": 1, "config": {}, "shards": shards,
                "state_dim": ds, "encoder_hidden_dim": HIDDEN,
                "state_normalizer_ego": {"mean": [10.0, 0.0, 0.0, 0.0], "std": [20.0, 20.0, 1.0, 1.0]}}
    (folder / "buffer.json").write_text(json.dumps(manifest))


def test_train_critic_writes_a_loadable_critic_and_resumes_exactly(tmp_path):
    buf = tmp_path / "buffer"
    write_synthetic_buffer(buf)
    common = dict(buffer=str(buf), batch_size=64, hidden_dim=32, eval_every=20, save_every=20, log_every=10,
                  held_out_fraction=0.34)
    straight = train_critic(IQLConfig(out=str(tmp_path / "a"), steps=60, **common), progress=False)
    train_critic(IQLConfig(out=str(tmp_path / "b"), steps=40, **common), progress=False)
    resumed = train_critic(IQLConfig(out=str(tmp_path / "b"), steps=60, **common), progress=False)
    assert straight["steps"] == resumed["steps"] == 60
    ca, cb = load_critic(tmp_path / "a" / "critic.pt"), load_critic(tmp_path / "b" / "critic.pt")
    for (name, pa), pb in zip(ca.state_dict().items(), cb.state_dict().values()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=f"parameter {name} differs after resuming")
    assert ca.config.state_dim == critic_state_dim(HIDDEN)
    assert ca.config.action_origin == [-0.5, 0.0, 1.0, 0.0]
    assert ca.metadata["iql_config"]["gamma"] == IQLConfig().gamma
    assert straight["held_out_transitions"] == 2 * 40 and straight["train_transitions"] == 4 * 40
    assert "spearman_q_r" in straight["held_out"]
    assert (tmp_path / "a" / "losses.png").stat().st_size > 0
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert len(metrics["history"]["step"]) == 6 and metrics["history"]["step"][-1] == 60
    # a different configuration in the same folder is refused
    assert metrics["history"] == json.loads((tmp_path / "b" / "metrics.json").read_text())["history"]
    assert metrics["evals"] == json.loads((tmp_path / "b" / "metrics.json").read_text())["evals"]
    with pytest.raises(RuntimeError, match=r"another configuration \(batch_size, gamma differ\)"):
        train_critic(IQLConfig(out=str(tmp_path / "b"), steps=80, gamma=0.5, **{**common, "batch_size": 32}),
                     progress=False)


@pytest.mark.slow
def test_a_critic_with_ego_dynamics_ranks_what_depends_on_them(tmp_path):
    """The reward's dependence on the action flips with the ego's vx, which only the stored ego dynamics carry: the
    critic that reads them ranks held-out actions, the one that does not cannot."""
    buf = tmp_path / "buffer"
    write_synthetic_buffer(buf, scenarios=8, per_scenario=200, ego_sign=True)
    common = dict(buffer=str(buf), batch_size=128, hidden_dim=64, steps=600, eval_every=600, save_every=600,
                  held_out_fraction=0.25, gamma=0.0, lr=1e-3)
    with_ego = train_critic(IQLConfig(out=str(tmp_path / "ego"), ego_dynamics=True, **common), progress=False)
    without = train_critic(IQLConfig(out=str(tmp_path / "plain"), **common), progress=False)
    critic = load_critic(tmp_path / "ego" / "critic.pt")
    assert critic.config.ego_dynamics and critic.config.state_dim == critic_state_dim(HIDDEN) + 6
    assert load_critic(tmp_path / "plain" / "critic.pt").config.state_dim == critic_state_dim(HIDDEN)
    assert with_ego["held_out"]["spearman_q_r"] > 0.5
    assert with_ego["held_out"]["spearman_q_r"] > without["held_out"]["spearman_q_r"] + 0.3


def test_a_buffer_without_ego_dynamics_is_refused_for_a_critic_that_reads_them(tmp_path):
    buf = tmp_path / "buffer"
    write_synthetic_buffer(buf, scenarios=2, per_scenario=10)
    for path in (buf / "shards").glob("*.pt"):  # a shard of format 2: no ego dynamics
        shard = torch.load(path, weights_only=True)
        shard = {k: v for k, v in shard.items() if k not in ("ego_dynamics", "next_ego_dynamics")}
        shard["format_version"] = 2
        atomic_torch_save(shard, path)
    from rapid_planner.training.replay_buffer import load_buffer

    assert load_buffer(buf).ego_dynamics is None
    with pytest.raises(RuntimeError, match=f"{re.escape(str(buf))}: the buffer stores no ego dynamics"):
        train_critic(IQLConfig(buffer=str(buf), out=str(tmp_path / "c"), steps=2, hidden_dim=16, ego_dynamics=True),
                     progress=False)


def test_batch_sampler_draws_alternatives_with_their_rewards():
    """alternatives_per_step m < A: each state's batch row holds m of its own alternatives, each with its reward."""
    from rapid_planner.training.iql import BatchSampler
    from rapid_planner.training.replay_buffer import ReplayBuffer

    n, a = 6, 5
    alt_r = torch.arange(n * a, dtype=torch.float32).reshape(n, a)
    alt_action = alt_r[:, :, None, None].expand(n, a, 3, 4).to(torch.float16)  # action j of state i holds its reward
    buf = ReplayBuffer(state=torch.randn(n, 2), next_state=torch.randn(n, 2), action=torch.zeros(n, 3, 4),
                       reward=torch.zeros(n), done=torch.zeros(n, dtype=torch.bool),
                       source=torch.zeros(n, dtype=torch.int8), scenario=torch.zeros(n, dtype=torch.long),
                       iteration=torch.arange(n, dtype=torch.int32), subscores=torch.zeros(n, 1),
                       alt_action=alt_action, alt_reward=alt_r, alt_kind=torch.zeros(n, a, dtype=torch.int8))
    batch = BatchSampler(buf, "cpu", False, torch.Generator().manual_seed(0), alternatives_per_step=2).sample(64)
    assert batch["alt_action"].shape == (64, 2, 3, 4) and batch["alt_reward"].shape == (64, 2)
    torch.testing.assert_close(batch["alt_action"][:, :, 0, 0], batch["alt_reward"])
    state_of = (batch["alt_reward"] // a).long()  # every drawn alternative belongs to the batch row's own state
    assert bool((state_of[:, 0] == state_of[:, 1]).all())
    full = BatchSampler(buf, "cpu", False, torch.Generator().manual_seed(0), alternatives_per_step=0).sample(8)
    assert full["alt_reward"].shape == (8, a)


def downgrade_shards(folder, key: str, version: int) -> None:
    """Rewrite every shard of a buffer folder as an older format: without `key`, marked `version`."""
    for path in (folder / "shards").glob("*.pt"):
        shard = torch.load(path, weights_only=True)
        shard.pop(key)
        shard["format_version"] = version
        atomic_torch_save(shard, path)


def write_blocked_lane_buffer(folder, scenarios: int = 10, per_scenario: int = 40, seed: int = 0) -> None:
    """A format-5 buffer whose reward needs the scene: per state a stopped car stands at a random distance ahead on
    the ego's lane (in the stored scene context only; the encoder summary is noise), and 9 straight plans of
    random speeds are scored 0 when they reach the car within 8 s and by their speed (progress) otherwise."""
    from tests.test_plan_interactions import AGENTS, LANES, POINTS, STATICS, raw_scene, straight_plan
    from rapid_planner.features.plan_interactions import plan_context

    g = torch.Generator().manual_seed(seed)
    ds = critic_state_dim(HIDDEN)
    mean, std = torch.tensor([10.0, 0.0, 0.0, 0.0]), torch.tensor([20.0, 20.0, 1.0, 1.0])
    shards = []
    for i in range(scenarios):
        n, j = per_scenario, 9
        gap = 10.0 + 50.0 * torch.rand(n, generator=g)  # car centre, m ahead of the rear axle
        speed = 10.0 * torch.rand(n, j, generator=g)
        contexts, actions = [], []
        for row in range(n):
            raw = raw_scene(agents=[(float(gap[row]), 0.0, 0.0, 0.0, 0.0, 4.0, 2.0)],
                            lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)], route=[0])
            contexts.append(plan_context(raw)[0])
            m = torch.stack([straight_plan(float(v)) for v in speed[row]])
            xycs = torch.cat([m[..., :2], torch.cos(m[..., 2:]), torch.sin(m[..., 2:])], -1)
            actions.append((xycs - mean) / std)
        actions = torch.stack(actions)  # [n, 9, 80, 4]
        front = 8.0 * speed + 4.05  # front bumper after 8 s
        reward = torch.where(front >= gap[:, None] - 2.0, torch.zeros_like(speed), speed / 10.0)
        state = torch.randn(n, ds, generator=g)
        ego = torch.zeros(n, 6)
        sub = torch.ones(n, j, len(SUBSCORES))  # sub-scores that make up such a reward: safe = 1, progress in m
        sub[..., SUBSCORES.index("multiplicative")] = (reward > 0).float()
        sub[..., SUBSCORES.index("no_collision")] = (reward > 0).float()  # the blocked plans hit the car
        sub[..., SUBSCORES.index("progress_raw")] = 8.0 * speed
        shard = {"format": SHARD_FORMAT, "format_version": FORMAT_VERSION, "shard": i,
                 "scenario_tokens": [f"tok{i}"], "state": state.half(), "next_state": state.half(),
                 "action": actions[:, 0], "action_m": torch.zeros(n, 80, 3), "reward": reward[:, 0],
                 "subscores": sub[:, 0], "done": torch.ones(n, dtype=torch.bool), "alt_subscores": sub[:, 1:],
                 "source": (torch.arange(n) % len(SOURCES)).to(torch.int8), "scenario": torch.zeros(n, dtype=torch.int32),
                 "iteration": torch.arange(n, dtype=torch.int32), "ego_dynamics": ego, "next_ego_dynamics": ego,
                 "alt_action": actions[:, 1:].half(), "alt_reward": reward[:, 1:],
                 "alt_kind": torch.zeros(n, j - 1, dtype=torch.int8), "context": torch.stack(contexts).half()}
        atomic_torch_save(shard, folder / "shards" / f"shard_{i:05d}.pt")
        shards.append([f"tok{i}"])
    teacher = {"config": {"agent_num": AGENTS, "static_objects_num": STATICS, "lane_num": LANES, "lane_len": POINTS}}
    manifest = {"format": "rapid-replay-buffer", "format_version": FORMAT_VERSION, "config": {}, "shards": shards,
                "state_dim": ds, "encoder_hidden_dim": HIDDEN, "teacher": teacher,
                "state_normalizer_ego": {"mean": mean.tolist(), "std": std.tolist()}}
    (folder / "buffer.json").write_text(json.dumps(manifest))


def test_plan_interactions_let_the_critic_rank_the_actions_of_unseen_states(tmp_path):
    """Which plan is best depends on where the car ahead stands, which only the scene context says: the critic
    that reads plan interactions ranks the actions of held-out states; the one that does not cannot."""
    buf = tmp_path / "buffer"
    write_blocked_lane_buffer(buf)
    common = dict(buffer=str(buf), batch_size=64, hidden_dim=64, steps=1000, eval_every=1000, save_every=1000,
                  held_out_fraction=0.3, gamma=0.0, lr=1e-3, within_state_weight=1.0)
    with_inter = train_critic(IQLConfig(out=str(tmp_path / "inter"), interactions=True, **common), progress=False)
    without = train_critic(IQLConfig(out=str(tmp_path / "plain"), **common), progress=False)
    critic = load_critic(tmp_path / "inter" / "critic.pt")
    assert critic.config.interactions and critic.config.context_slots == [4, 2, 3, 20]
    rho_with = with_inter["held_out"]["within_state_spearman_median"]
    rho_without = without["held_out"]["within_state_spearman_median"]
    assert rho_with > 0.7, (rho_with, rho_without)
    assert rho_with > rho_without + 0.2, (rho_with, rho_without)
    # with the route progress among the interactions and the rewards aggregated per state it ranks them as well
    names = ["agent_clearance", "route_margin", "route_progress", "route_box_margin"]
    routed = train_critic(IQLConfig(out=str(tmp_path / "routed"), interactions=True, interaction_features=names,
                                    progress_per_state=True, **common), progress=False)
    critic = load_critic(tmp_path / "routed" / "critic.pt")
    assert critic.config.interaction_features == names and critic.config.interaction_dim == 4 * 16
    assert routed["held_out"]["within_state_spearman_median"] > 0.7, routed["held_out"]
    ranked = train_critic(IQLConfig(out=str(tmp_path / "ranked"), interactions=True, progress_per_state=True,
                                    **{**common, "ranking_weight": 1.0}), progress=False)
    assert ranked["held_out"]["within_state_spearman_median"] > 0.7, ranked["held_out"]
    with pytest.raises(ValueError, match="needs interactions"):
        IQLConfig(interaction_features=["route_progress"])
    # a buffer without the scene context is refused with the reason
    downgrade_shards(buf, "context", 3)
    with pytest.raises(RuntimeError, match="stores no scene context|does not store"):
        train_critic(IQLConfig(out=str(tmp_path / "c"), interactions=True, **{**common, "steps": 2}), progress=False)


def test_subscore_heads_learn_the_scorers_verdict_and_rank_unseen_states(tmp_path):
    """A state-free head learns which plans reach the car (no_collision < 1) from the stored sub-scores: on held-out
    states it separates them (AUC) and, times the route progress, ranks each state's plans; a buffer without the
    alternatives' sub-scores is refused with the reason; training with heads resumes exactly."""
    buf = tmp_path / "buffer"
    write_blocked_lane_buffer(buf)
    names = ["agent_clearance", "route_margin", "route_progress", "route_box_margin"]
    common = dict(buffer=str(buf), batch_size=64, hidden_dim=32, steps=600, eval_every=600, save_every=300,
                  held_out_fraction=0.3, gamma=0.0, lr=1e-3, interactions=True, interaction_features=names,
                  subscore_heads=["no_collision"], score="multipliers_x_progress")
    metrics = train_critic(IQLConfig(out=str(tmp_path / "heads"), **common), progress=False)
    held = metrics["held_out"]
    assert held["subscore_auc_no_collision"] > 0.95 and held["subscore_mae_no_collision"] < 0.1, held
    assert held["within_state_spearman_median"] > 0.8, held
    critic = load_critic(tmp_path / "heads" / "critic.pt")
    assert critic.config.score == "multipliers_x_progress" and critic.subscores is not None
    history = json.loads((tmp_path / "heads" / "metrics.json").read_text())["history"]
    assert history["subscore_loss"][-1] < 0.5 * history["subscore_loss"][0]
    # resume: 300 steps, then on to 600, gives the same heads as one run
    train_critic(IQLConfig(out=str(tmp_path / "resumed"), **{**common, "steps": 300}), progress=False)
    train_critic(IQLConfig(out=str(tmp_path / "resumed"), **common), progress=False)
    resumed = load_critic(tmp_path / "resumed" / "critic.pt")
    for (name, pa), pb in zip(critic.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=f"parameter {name} differs after resuming")
    with pytest.raises(ValueError, match="need interactions"):
        IQLConfig(subscore_heads=["no_collision"])
    with pytest.raises(ValueError, match="name them"):
        IQLConfig(interactions=True, score="multipliers_x_q")
    downgrade_shards(buf, "alt_subscores", 4)
    with pytest.raises(RuntimeError, match="stores none for its alternatives"):
        train_critic(IQLConfig(out=str(tmp_path / "old"), **{**common, "steps": 2}), progress=False)
