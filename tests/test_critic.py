"""The critic's state summary (permutation invariance, masking, hand-checked pooling) and the twin-Q / V networks."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.checkpoint import CheckpointError, save_checkpoint
from rapid_planner.models.critic import (NEAREST_AGENTS, NEAREST_LANES, Critic, CriticConfig, action_features,
                                         critic_state, critic_state_dim, load_critic, save_critic)

D = 8
SIZES = {"neighbor": 6, "static": 2, "lane": 5}


def fake_encoded(batch: int = 3, seed: int = 0, masked: dict = None) -> dict:
    """An encoder-output dict with random tokens / positions and the given padded slots per type."""
    g = torch.Generator().manual_seed(seed)
    masked = masked or {"neighbor": [4, 5], "static": [1], "lane": [3]}
    out = {}
    blocks = []
    for t, n in SIZES.items():
        enc = torch.randn(batch, n, D, generator=g)
        mask = torch.zeros(batch, n, dtype=torch.bool)
        mask[:, masked.get(t, [])] = True
        out[f"{t}_encoding"] = enc
        out[f"{t}_mask"] = mask
        out[f"{t}_pos"] = torch.randn(batch, n, 7, generator=g)
        blocks.append(enc + 0.1)  # the fused tokens differ from the per-type ones
    out["encoding"] = torch.cat(blocks, 1)
    out["encoding_mask"] = torch.cat([out[f"{t}_mask"] for t in SIZES], 1)
    out["route_encoding"] = torch.randn(batch, D, generator=g)
    out["current_states"] = torch.randn(batch, 4, 4, generator=g)
    return out


def permute_type(encoded: dict, type_name: str, perm: torch.Tensor) -> dict:
    out = dict(encoded)
    offsets = {}
    start = 0
    for t, n in SIZES.items():
        offsets[t] = (start, start + n)
        start += n
    lo, hi = offsets[type_name]
    fused = encoded["encoding"].clone()
    fused[:, lo:hi] = encoded["encoding"][:, lo:hi][:, perm]
    out["encoding"] = fused
    for key in ("encoding", "mask", "pos"):
        out[f"{type_name}_{key}"] = encoded[f"{type_name}_{key}"][:, perm]
    out["encoding_mask"] = torch.cat([out[f"{t}_mask"] for t in SIZES], 1)
    return out


def test_state_width_and_finite():
    s = critic_state(fake_encoded())
    assert s.shape == (3, critic_state_dim(D))
    assert torch.isfinite(s).all()
    assert critic_state_dim(192) == (6 + NEAREST_AGENTS + NEAREST_LANES + 1) * 192 + 3 + NEAREST_AGENTS + NEAREST_LANES


@pytest.mark.parametrize("type_name", ["neighbor", "static", "lane"])
def test_state_is_permutation_invariant_over_slots(type_name):
    enc = fake_encoded()
    n = SIZES[type_name]
    perm = torch.roll(torch.arange(n), 1)  # a cyclic shift: never the identity for n >= 2
    assert not torch.equal(perm, torch.arange(n))
    torch.testing.assert_close(critic_state(permute_type(enc, type_name, perm)), critic_state(enc))


def test_state_ignores_masked_tokens_but_not_valid_ones():
    enc = fake_encoded()
    base = critic_state(enc)
    changed = dict(enc)
    fused = enc["encoding"].clone()
    fused[:, 4:6] = 1e3  # padded neighbour slots 4, 5
    fused[:, 7] = -1e3  # padded static slot 1
    changed["encoding"] = fused
    pos = enc["neighbor_pos"].clone()
    pos[:, 4:6, :2] = 0.0  # a padded slot placed on the ego must not become "nearest"
    changed["neighbor_pos"] = pos
    torch.testing.assert_close(critic_state(changed), base)
    fused = enc["encoding"].clone()
    fused[:, 0] += 1.0  # a valid neighbour
    changed["encoding"] = fused
    assert not torch.allclose(critic_state(changed), base)


def test_pooled_parts_match_hand_computation():
    enc = fake_encoded(batch=2)
    s = critic_state(enc)
    agents = enc["encoding"][:, :6]
    valid = agents[:, :4]  # slots 4, 5 are padded
    torch.testing.assert_close(s[:, :D], valid.mean(1))
    torch.testing.assert_close(s[:, D:2 * D], valid.amax(1))
    # nearest agent = smallest distance of the token position to the ego's current position
    d = (enc["neighbor_pos"][:, :4, :2] - enc["current_states"][:, :1, :2]).square().sum(-1)
    nearest = agents[torch.arange(2), d.argmin(1)]
    start = 6 * D
    torch.testing.assert_close(s[:, start:start + D], nearest)
    # the route encoding, and the occupied fractions (4/6 agents, 1/2 statics, 4/5 lanes)
    start = (6 + NEAREST_AGENTS + NEAREST_LANES) * D
    torch.testing.assert_close(s[:, start:start + D], enc["route_encoding"])
    torch.testing.assert_close(s[:, start + D:start + D + 3], torch.tensor([[4 / 6, 1 / 2, 4 / 5]] * 2))


def test_empty_type_gives_zeros_and_flags():
    enc = fake_encoded(masked={"neighbor": list(range(6)), "static": [0, 1], "lane": [0, 1, 2]})
    s = critic_state(enc)
    assert torch.isfinite(s).all()
    assert torch.count_nonzero(s[:, :4 * D]) == 0  # agent and static mean / max
    flags = s[:, -(NEAREST_AGENTS + NEAREST_LANES):]
    assert torch.count_nonzero(flags[:, :NEAREST_AGENTS]) == 0
    torch.testing.assert_close(flags[:, NEAREST_AGENTS:], torch.ones(3, NEAREST_LANES))


def test_missing_key_is_a_clear_error():
    enc = fake_encoded()
    del enc["route_encoding"]
    with pytest.raises(KeyError, match="route_encoding"):
        critic_state(enc)


def test_state_of_the_real_teacher_encoder():
    from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
    from rapid_planner.teacher import Teacher

    cfg = DiffusionPlannerConfig.tiny()
    teacher = Teacher.untrained(cfg, seed=0)
    shapes = teacher.model.input_shapes()
    g = torch.Generator().manual_seed(0)
    raw = {k: torch.randn(2, *v, generator=g) for k, v in shapes.items()}
    raw["lanes_has_speed_limit"] = raw["lanes_has_speed_limit"] > 0
    raw["neighbor_agents_past"][:, -2:] = 0.0  # two empty agent slots
    s = critic_state(teacher.encode(teacher.normalize(raw)))
    assert s.shape == (2, critic_state_dim(cfg.hidden_dim))
    assert torch.isfinite(s).all()


# ---------------------------------------------------------------------------------------------------- networks
def small_config(**kw) -> CriticConfig:
    return CriticConfig(**{"state_dim": critic_state_dim(D), "encoder_hidden_dim": D, "hidden_dim": 32, **kw})


def test_action_features_hand_computed():
    a = torch.tensor([[[1.0, 0.0, 1.0, 0.0], [3.0, 1.0, 1.0, 0.0], [6.0, 1.0, 0.0, 1.0]]])  # [1, 3, 4]
    origin = torch.tensor([0.0, 0.0, 1.0, 0.0])
    f = action_features(a, origin, velocity_scale=10.0, accel_scale=100.0).reshape(1, 3, 12)
    torch.testing.assert_close(f[0, :, :4], a[0])
    torch.testing.assert_close(f[0, :, 4:8], 10.0 * torch.tensor([[1.0, 0, 0, 0], [2, 1, 0, 0], [3, 0, -1, 1]]))
    torch.testing.assert_close(f[0, :, 8:], 100.0 * torch.tensor([[0.0, 0, 0, 0], [1, 1, 0, 0], [1, -1, -1, 1]]))


def test_q_broadcasts_over_candidates_and_averages_the_twins():
    torch.manual_seed(0)
    critic = Critic(small_config()).eval()
    s = critic_state(fake_encoded(batch=2))
    a = torch.randn(2, 5, 80, 4)
    q = critic.q(s, a)
    assert q.shape == (2, 5)
    torch.testing.assert_close(q, 0.5 * (critic.q1(s, a) + critic.q2(s, a)))
    assert not torch.allclose(critic.q1(s, a), critic.q2(s, a))  # independent heads
    one = torch.stack([critic.q(s, a[:, k]) for k in range(5)], 1)  # [B] per candidate
    torch.testing.assert_close(q, one, rtol=1e-5, atol=1e-6)
    assert critic.v(s).shape == (2,)
    assert critic.q(s[0], a[0]).shape == (5,)  # unbatched state, K candidates
    with pytest.raises(ValueError, match="actions must be"):
        critic.q(s, torch.randn(2, 5, 79, 4))
    with pytest.raises(ValueError, match="state has width"):
        critic.q(s[:, 1:], a)


def test_state_input_appends_the_ego_dynamics_the_critic_reads():
    torch.manual_seed(0)
    encoded = fake_encoded(batch=2)
    plain = Critic(small_config()).eval()
    torch.testing.assert_close(plain.state_input(encoded), critic_state(encoded), rtol=0, atol=0)
    config = CriticConfig.for_teacher(D, hidden_dim=32, ego_dynamics=True)
    assert config.state_dim == critic_state_dim(D) + 6
    critic = Critic(config).eval()
    ego = torch.tensor([[10.0, 0, 0.5, 0, 0, 0], [0.0, 0, -2.0, 0, 0, 0.1]])
    s = critic.state_input(encoded, ego)
    torch.testing.assert_close(s, torch.cat([critic_state(encoded), ego], -1), rtol=0, atol=0)
    a = torch.randn(2, 3, 80, 4)
    moving = critic.q(s, a)
    standing = critic.q(critic.state_input(encoded, torch.zeros(2, 6)), a)
    assert not torch.allclose(moving, standing)  # Q reads them
    with pytest.raises(ValueError, match="reads the ego's dynamics"):
        critic.state_input(encoded)
    with pytest.raises(ValueError, match=r"ego_dynamics must be \[2, 6\]"):
        critic.state_input(encoded, torch.zeros(2, 5))
    with pytest.raises(ValueError, match="state has width .* the ego dynamics"):
        critic.q(critic_state(encoded), a)


def test_state_bottleneck_and_state_dropout_limit_what_q_reads_of_the_state(tmp_path):
    torch.manual_seed(0)
    s = critic_state(fake_encoded(batch=2))
    a = torch.randn(2, 3, 80, 4)
    narrow = Critic(small_config(state_embed_dim=4))
    assert all(q.state_embed[0].out_features == 4 and q.head[0].in_features == 4 + 32 for q in narrow.q_nets)
    dropped = Critic(small_config(state_dropout=0.5))
    dropped.train()
    assert not torch.allclose(dropped.q(s, a), dropped.q(s, a))  # the state features are dropped in training
    dropped.eval()
    torch.testing.assert_close(dropped.q(s, a), dropped.q(s, a), rtol=0, atol=0)  # and kept at selection time
    loaded = load_critic(save_critic(tmp_path / "narrow.pt", narrow.eval()))
    assert loaded.config.state_embed_dim == 4
    torch.testing.assert_close(loaded.q(s, a), narrow.q(s, a), rtol=0, atol=0)
    with pytest.raises(ValueError, match="state_dropout"):
        small_config(state_dropout=1.0)


def test_save_load_round_trip_is_exact_and_strict(tmp_path):
    torch.manual_seed(1)
    critic = Critic(small_config()).eval()
    path = save_critic(tmp_path / "critic.pt", critic, {"note": "test"})
    loaded = load_critic(path)
    s = critic_state(fake_encoded(batch=2))
    a = torch.randn(2, 3, 80, 4)
    torch.testing.assert_close(loaded.q(s, a), critic.q(s, a), rtol=0, atol=0)
    torch.testing.assert_close(loaded.v(s), critic.v(s), rtol=0, atol=0)
    assert loaded.metadata["note"] == "test"
    assert not any(p.requires_grad for p in loaded.parameters())
    # another kind, or weights of another size, are refused
    save_checkpoint(tmp_path / "other.pt", {"critic": critic}, critic.config, kind="student")
    with pytest.raises(CheckpointError, match="not a critic"):
        load_critic(tmp_path / "other.pt")
    bigger = Critic(small_config(hidden_dim=48))
    save_checkpoint(tmp_path / "bad.pt", {"critic": bigger}, critic.config, kind="critic")
    with pytest.raises(CheckpointError, match="mis-shaped"):
        load_critic(tmp_path / "bad.pt")


def test_a_critic_with_plan_interactions_reads_the_scene_context(tmp_path):
    from tests.test_plan_interactions import AGENTS, LANES, POINTS, STATICS, raw_scene, straight_plan
    from rapid_planner.features.plan_interactions import context_dim, plan_context

    torch.manual_seed(0)
    config = CriticConfig.for_teacher(D, hidden_dim=32, interactions=True,
                                      context_slots=[AGENTS, STATICS, LANES, POINTS])
    assert config.context_dim == context_dim(AGENTS, STATICS, LANES, POINTS) and config.interaction_dim == 96
    critic = Critic(config).eval()
    encoded = fake_encoded(batch=1)
    clear = raw_scene(lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)], route=[0])
    blocked = raw_scene(agents=[(12.0, 0.0, 0.0, 0.0, 0.0, 4.0, 2.0)], lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)],
                        route=[0])
    s_clear, s_blocked = critic.state_input(encoded, raw=clear), critic.state_input(encoded, raw=blocked)
    torch.testing.assert_close(s_clear, torch.cat([critic_state(encoded), plan_context(clear)], -1), rtol=0, atol=0)
    metres = torch.stack([straight_plan(5.0), straight_plan(0.5)])  # [2, 80, 3]
    xycs = torch.cat([metres[..., :2], torch.cos(metres[..., 2:]), torch.sin(metres[..., 2:])], -1)
    a = ((xycs - torch.tensor(config.action_mean)) / torch.tensor(config.action_std))[None]  # [1, 2, 80, 4]
    torch.testing.assert_close(critic.plans_in_metres(a)[0], metres, atol=1e-5, rtol=0)
    f = critic.interactions_of(s_blocked, a)
    assert f.shape == (1, 2, 96)
    assert float(f[0, 0].reshape(16, 6)[:, 0].min()) < 0 < float(f[0, 1].reshape(16, 6)[:, 0].min())
    # the same plans and encoder state, another scene: Q differs only through the context
    assert not torch.allclose(critic.q(s_clear, a), critic.q(s_blocked, a))
    torch.testing.assert_close(critic.v(s_clear), critic.v(s_blocked), rtol=0, atol=0)  # V never reads it
    with pytest.raises(ValueError, match="reads plan interactions"):
        critic.state_input(encoded)
    with pytest.raises(ValueError, match="scene context"):
        critic.q(critic_state(encoded), a)
    loaded = load_critic(save_critic(tmp_path / "inter.pt", critic))
    torch.testing.assert_close(loaded.q(s_blocked, a), critic.q(s_blocked, a), rtol=0, atol=0)


def test_subscore_heads_give_what_the_critic_ranks_by(tmp_path):
    """With sub-score heads `q` is Π m̂ (multipliers) times Q̄ or the route progress, or the scorer's formula, as
    `CriticConfig.score` says; the heads read the ego's dynamics, pass gradients to the plans (guidance) and survive a
    save / load exactly."""
    import dataclasses

    from tests.test_plan_interactions import AGENTS, LANES, POINTS, STATICS, raw_scene, straight_plan

    torch.manual_seed(0)
    names = ["agent_clearance", "route_margin", "route_progress", "route_box_margin"]
    heads = ["no_collision", "drivable_area", "ttc", "comfort", "lane_following", "proximity"]
    config = CriticConfig.for_teacher(D, hidden_dim=32, interactions=True, interaction_features=names,
                                      ego_dynamics=True, context_slots=[AGENTS, STATICS, LANES, POINTS],
                                      subscore_heads=heads, score="multipliers_x_q", subscore_hidden_dim=16)
    critic = Critic(config).eval()
    raw = raw_scene(agents=[(12.0, 0.0, 0.0, 0.0, 0.0, 4.0, 2.0)], lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)],
                    route=[0])
    ego = torch.tensor([[5.0, 0, 0, 0, 0, 0]])
    s = critic.state_input(fake_encoded(batch=1), ego, raw)
    metres = torch.stack([straight_plan(v) for v in (0.5, 3.0, 6.0)])
    xycs = torch.cat([metres[..., :2], torch.cos(metres[..., 2:]), torch.sin(metres[..., 2:])], -1)
    a = ((xycs - torch.tensor(config.action_mean)) / torch.tensor(config.action_std))[None]  # [1, 3, 80, 4]
    m = torch.sigmoid(critic.subscore_logits(s, a))
    assert m.shape == (1, 3, 6)
    keep = m[..., 0] * m[..., 1]  # the multiplier heads only
    q_bar = 0.5 * sum(critic.q_both(s, a))
    torch.testing.assert_close(critic.q(s, a), keep * q_bar.clamp_min(0.0))
    progress = critic.interactions_of(s, a).reshape(1, 3, 16, 4)[..., 7, 2]  # the 4 s sample, route progress
    assert bool((progress[0, 1:] > progress[0, :-1]).all())  # faster plans get further
    critic.config = dataclasses.replace(config, score="multipliers_x_progress")
    torch.testing.assert_close(critic.q(s, a), keep * progress.clamp_min(0.0))
    critic.config = dataclasses.replace(config, score="pdm")
    ep = keep * progress / (keep * progress).max()  # progress over the best of the set, as the scorer has it
    by_hand = keep * (2 * ep + 5 * m[..., 2] + 5 * m[..., 3] + 1 * m[..., 4] + 5 * m[..., 5]) / 18
    torch.testing.assert_close(critic.q(s, a), by_hand)
    alone = torch.stack([critic.q(s, a[:, j]) for j in range(3)], -1)  # no K axis: each plan is its own set
    torch.testing.assert_close(alone, keep * (2 * (progress > 0.1) + 5 * m[..., 2] + 5 * m[..., 3] + m[..., 4]
                                              + 5 * m[..., 5]) / 18)
    critic.config = dataclasses.replace(config, score="q")
    torch.testing.assert_close(critic.q(s, a), q_bar)
    critic.config = config
    other = critic.state_input(fake_encoded(batch=1), torch.tensor([[0.0, 0, -3.0, 0, 0, 0.2]]), raw)
    assert not torch.allclose(critic.subscore_logits(other, a), critic.subscore_logits(s, a))  # they read the ego
    plans = a.clone().requires_grad_(True)
    critic.q(s, plans).sum().backward()
    assert torch.isfinite(plans.grad).all() and float(plans.grad.abs().sum()) > 0
    loaded = load_critic(save_critic(tmp_path / "heads.pt", critic))
    assert loaded.config.subscore_heads == heads
    torch.testing.assert_close(loaded.q(s, a), critic.q(s, a), rtol=0, atol=0)
    plain = Critic(small_config()).eval()
    with pytest.raises(ValueError, match="no sub-score heads"):
        plain.subscore_logits(critic_state(fake_encoded(batch=1)), a)
    for bad, match in (({"subscore_heads": ["progress"]}, "must name distinct sub-scores"),
                       ({"subscore_heads": ["no_collision"]}, "set interactions"),
                       ({"score": "multipliers_x_q"}, "name them"),
                       ({"score": "banana"}, "score must be one of")):
        with pytest.raises(ValueError, match=match):
            small_config(**bad)
    with pytest.raises(ValueError, match="reads the route_progress"):
        dataclasses.replace(config, interaction_features=["agent_clearance"], score="multipliers_x_progress")
    with pytest.raises(ValueError, match="not a sampled time"):
        dataclasses.replace(config, progress_time=9.0, score="multipliers_x_progress")
    with pytest.raises(ValueError, match=r"lacks \['ttc'"):
        dataclasses.replace(config, subscore_heads=["no_collision"], score="pdm")


def test_a_lane_multiplier_head_joins_the_product_of_the_multipliers():
    """"centerline" ([LANE], on in a buffer of the run-time selection's scorer) is a multiplier head: the score
    multiplies by its m̂ beside the others."""
    from tests.test_plan_interactions import AGENTS, LANES, POINTS, STATICS, raw_scene, straight_plan

    torch.manual_seed(0)
    config = CriticConfig.for_teacher(D, hidden_dim=32, interactions=True, interaction_features=["route_progress"],
                                      context_slots=[AGENTS, STATICS, LANES, POINTS],
                                      subscore_heads=["no_collision", "centerline"], score="multipliers_x_progress",
                                      subscore_hidden_dim=16)
    critic = Critic(config).eval()
    raw = raw_scene(lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)], route=[0])
    s = critic.state_input(fake_encoded(batch=1), None, raw)
    metres = torch.stack([straight_plan(v) for v in (1.0, 4.0)])
    xycs = torch.cat([metres[..., :2], torch.cos(metres[..., 2:]), torch.sin(metres[..., 2:])], -1)
    a = ((xycs - torch.tensor(config.action_mean)) / torch.tensor(config.action_std))[None]
    m = torch.sigmoid(critic.subscore_logits(s, a))
    progress = critic.interactions_of(s, a).reshape(1, 2, 16, 1)[..., 7, 0]
    torch.testing.assert_close(critic.q(s, a), m[..., 0] * m[..., 1] * progress.clamp_min(0.0))
