"""Deployment (paper Alg. 2): one encoder call and one batched student call per NFE step, selection rules, seeding,
de-normalisation, loading from checkpoints."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.deploy import RAPiDPolicy

from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.models.critic import Critic, CriticConfig, save_critic
from rapid_planner.models.student import ConsistencyStudent, save_student
from student_helpers import LinearCritic, perturbed_teacher, raw_batch, sparse_raw_batch


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def parts():
    teacher = perturbed_teacher()
    student = ConsistencyStudent.from_teacher(teacher)
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))
    return teacher, student, LinearCritic(w)


def policy(parts, **cfg):
    teacher, student, critic = parts
    return RAPiDPolicy(teacher, student, critic, DeployConfig(**cfg))


class Counter:
    def __init__(self):
        self.calls = []


def test_one_encoder_call_and_one_batched_student_call_per_step(parts, monkeypatch):
    teacher, student, _ = parts
    encoder_calls, student_calls = Counter(), Counter()
    enc_forward = type(teacher.model.scene_encoder).forward
    stu_forward = type(student).forward

    def counted_encoder(self, *a, **k):
        encoder_calls.calls.append(1)
        return enc_forward(self, *a, **k)

    def counted_student(self, x, t, ctx):
        student_calls.calls.append((tuple(x.shape), torch.as_tensor(t).clone()))
        return stu_forward(self, x, t, ctx)

    monkeypatch.setattr(type(teacher.model.scene_encoder), "forward", counted_encoder)
    monkeypatch.setattr(type(student), "forward", counted_student)
    for nfe in (1, 2, 4):
        encoder_calls.calls.clear()
        student_calls.calls.clear()
        pol = policy(parts, num_candidates=16, nfe=nfe)
        out = pol.plan(raw_batch(3))
        assert len(encoder_calls.calls) == 1
        assert [s for s, _ in student_calls.calls] == [(3, 16, 80, 4)] * nfe
        times = torch.stack([t[0] for _, t in student_calls.calls]).double()
        expected = torch.linspace(0.98, 1e-3, nfe + 1, dtype=torch.float64)[:nfe]
        torch.testing.assert_close(times, expected, atol=1e-6, rtol=0)
        assert out.candidates.shape == (3, 16, 80, 4) and out.ego_plan.shape == (3, 80, 3)
        assert float(out.candidates.abs().max()) <= pol.config.clip


def test_the_plan_output_carries_the_encoding_the_teacher_can_plan_from(parts, monkeypatch):
    teacher, _, _ = parts
    raw = raw_batch(2)
    out = policy(parts, num_candidates=4).plan(raw)
    noise = teacher.noise(2, torch.Generator().manual_seed(3))
    own = teacher.plan(raw, noise=noise)  # encodes for itself
    calls = Counter()
    enc_forward = type(teacher.model.scene_encoder).forward
    monkeypatch.setattr(type(teacher.model.scene_encoder), "forward",
                        lambda self, *a, **k: calls.calls.append(1) or enc_forward(self, *a, **k))
    reused = teacher.plan(raw, noise=noise, encoded=out.encoded)
    assert calls.calls == [] and torch.equal(reused, own)


def test_critic_selection_picks_the_argmax(parts):
    out = policy(parts, num_candidates=8).plan(raw_batch(2))
    _, _, critic = parts
    assert out.q.shape == (2, 8)
    torch.testing.assert_close(out.q, critic.q(torch.zeros(2, 1), out.candidates))
    assert torch.equal(out.index, out.q.argmax(-1))
    best = out.candidates[torch.arange(2), out.index]
    torch.testing.assert_close(out.ego_plan, policy(parts).to_ego_plan(best))
    assert set(out.timings) == {"normalize", "encoder", "sampler", "critic", "total"}
    assert all(v >= 0 for v in out.timings.values())


def test_random_and_none_selection(parts):
    out = policy(parts, num_candidates=8, selection="random").plan(sparse_raw_batch(4))
    assert out.q is None and out.index.shape == (4,) and bool(((out.index >= 0) & (out.index < 8)).all())
    indices = {tuple(policy(parts, num_candidates=8, selection="random", seed=s).plan(sparse_raw_batch(4)).index.tolist())
               for s in range(6)}
    assert len(indices) > 1  # the pick depends on the seed
    single = policy(parts, num_candidates=8, selection="none").plan(sparse_raw_batch(2))
    assert single.candidates.shape == (2, 1, 80, 4) and single.q is None and single.index.tolist() == [0, 0]
    teacher, student, _ = parts
    with pytest.raises(ValueError, match="needs a critic"):
        RAPiDPolicy(teacher, student, None, DeployConfig())
    RAPiDPolicy(teacher, student, None, DeployConfig(selection="random"))  # no critic needed


def test_same_seed_same_plan(parts):
    raw = sparse_raw_batch(2)
    a = policy(parts, seed=3).plan(raw)
    b = policy(parts, seed=3).plan(raw)
    c = policy(parts, seed=4).plan(raw)
    assert torch.equal(a.ego_plan, b.ego_plan) and torch.equal(a.candidates, b.candidates)
    assert not torch.equal(a.candidates, c.candidates)
    p = policy(parts, seed=3)
    first = p.plan(raw).candidates
    assert not torch.equal(first, p.plan(raw).candidates)  # fresh noise every step
    p.reset()
    assert torch.equal(first, p.plan(raw).candidates)  # replayed after reset


def test_ego_plan_is_metres_and_radians(parts):
    p = policy(parts)
    x = torch.tensor([[[0.0, 0.5, 0.0, 1.0]]])  # normalised: x = 10 m, y = 10 m, heading = +90°
    torch.testing.assert_close(p.to_ego_plan(x), torch.tensor([[[10.0, 10.0, torch.pi / 2]]]))


def test_plan_rejects_bad_input(parts):
    raw = raw_batch(1)
    raw["lanes"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="lanes"):
        policy(parts).plan(raw)
    raw = raw_batch(1)
    del raw["route_lanes"]
    with pytest.raises(ValueError, match="route_lanes"):
        policy(parts).plan(raw)


def test_from_checkpoints(parts, tmp_path):
    teacher, student, _ = parts
    tpath = teacher.save(tmp_path / "teacher.pt")
    spath = save_student(tmp_path / "student.pt", student)
    critic = Critic(CriticConfig.for_teacher(teacher.config.hidden_dim, hidden_dim=16))
    cpath = save_critic(tmp_path / "critic.pt", critic)
    p = RAPiDPolicy.from_checkpoints(teacher=tpath, student=spath, critic=cpath, num_candidates=4, seed=1)
    out = p.plan(raw_batch(2))
    assert out.q.shape == (2, 4) and torch.equal(out.index, out.q.argmax(-1))
    direct = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4, seed=1)).plan(raw_batch(2))
    torch.testing.assert_close(out.ego_plan, direct.ego_plan)


def test_scm_student_deploys_through_the_same_sampler(parts):
    teacher, _, critic = parts
    scm = ConsistencyStudent.from_teacher(teacher, "scm")
    out = RAPiDPolicy(teacher, scm, critic, DeployConfig(num_candidates=4)).plan(raw_batch(2))
    assert out.candidates.shape == (2, 4, 80, 4) and bool(torch.isfinite(out.ego_plan).all())
    assert torch.equal(out.index, out.q.argmax(-1))


def test_bench_rapid_reports_every_stage_and_sweep():
    from rapid_planner.benchmarks.rapid import run

    lines = []
    result = run("tiny", repeats=1, warmup=0, threads=1, nfe_sweep=(1, 2), k_sweep=(1, 4), print_fn=lines.append)
    assert set(result["teacher"]) == {"features", "normalize", "encoder", "sampler", "total", "step"}
    assert {"features", "normalize", "encoder", "sampler", "critic", "total", "step", "wall"} <= set(result["rapid"])
    assert set(result["nfe_sampler_ms"]) == {1, 2} and set(result["k_sweep_ms"]) == {1, 4}
    for who in ("teacher", "rapid"):  # the complete step is feature building plus the model stages
        assert result[who]["step"] == result[who]["features"] + result[who]["total"] and result[who]["features"] > 0
    assert result["ratio_step"] == result["teacher"]["step"] / result["rapid"]["step"]
    assert result["ratio_model"] == result["teacher"]["total"] / result["rapid"]["total"]
    assert any("teacher / RAPiD" in line for line in lines) and "1 threads" in lines[0]


class ZeroNet(torch.nn.Module):
    """A network term of 0: the student's output is its skip path alone, f = s(t) x_t."""

    def forward(self, x, t, ctx):
        return torch.zeros_like(x)


@pytest.mark.parametrize("parameterization", ["discrete", "scm"])
def test_skip_noise_cancel_removes_exactly_the_renoise_copied_by_the_skip_path(parts, parameterization):
    teacher, _, _ = parts
    student = ConsistencyStudent.from_teacher(teacher, parameterization).eval()
    x = torch.randn(2, 3, 80, 4, generator=torch.Generator().manual_seed(1))
    t = torch.tensor(0.49)
    ctx = student.context(teacher.encode(teacher.normalize(raw_batch(2))))
    net_term = student(x, t, ctx) - student.skip_weight(t) * x  # the output minus s(t) x_t ...
    student.net.forward = ZeroNet().forward
    torch.testing.assert_close(student(x, t, ctx), student.skip_weight(t) * x)  # ... s(t) is the skip weight
    assert net_term.abs().max() > 0
    # With the network term 0, NFE 2 from the same start x_T: "keep" returns s(t)(α_t a + σ_t z) and depends on the
    # re-noise z; "cancel" returns s(t) α_t a whatever z is.
    from rapid_planner.diffusion import sample_consistency

    ts = DeployConfig(nfe=2).time_grid()
    sched = student.schedule
    renoise = [torch.randn(x.shape, generator=torch.Generator().manual_seed(s)) for s in (2, 3)]
    run = lambda z, skip: sample_consistency(student.denoiser(ctx), x, ts, sched,  # noqa: E731
                                             noise_sampler=lambda x0: z, skip=skip)
    keep = [run(z, None) for z in renoise]
    cancel = [run(z, student.skip_weight) for z in renoise]
    assert (keep[0] - keep[1]).abs().max() > 1e-3
    a = student.skip_weight(ts[0]) * x
    torch.testing.assert_close(cancel[0], student.skip_weight(ts[1]) * sched.alpha(ts[1]).float() * a)
    torch.testing.assert_close(cancel[0], cancel[1])
    with pytest.raises(ValueError, match="skip_noise"):
        DeployConfig(skip_noise="drop")


def test_skip_noise_option_reaches_the_sampler(parts):
    raw = raw_batch(2)
    keep = policy(parts, nfe=2, seed=0, skip_noise="keep").plan(raw).candidates
    cancel = policy(parts, nfe=2, seed=0, skip_noise="cancel").plan(raw).candidates
    assert DeployConfig().skip_noise == "cancel"
    torch.testing.assert_close(policy(parts, nfe=2, seed=0).plan(raw).candidates, cancel)
    one = policy(parts, nfe=1, seed=0).plan(raw).candidates
    assert (keep - cancel).abs().max() > 1e-4  # the interior readout changed ...
    torch.testing.assert_close(policy(parts, nfe=1, seed=0, skip_noise="cancel").plan(raw).candidates, one)  # NFE 1 not


def test_a_critic_with_plan_interactions_selects_from_the_raw_scene(parts, tmp_path):
    """The deployed step hands the critic the raw inputs: Q of the K candidates is the critic's on the state with
    the scene context of those inputs appended (moving an agent changes that context)."""
    from rapid_planner.features.diffusion_planner_features import FeatureConfig

    teacher, student, _ = parts
    fc = FeatureConfig.from_model_config(teacher.config)
    torch.manual_seed(0)
    critic = Critic(CriticConfig.for_teacher(teacher.config.hidden_dim, hidden_dim=16, interactions=True,
                                             context_slots=[fc.agent_num, fc.static_objects_num, fc.lane_num,
                                                            fc.lane_len])).eval()
    p = RAPiDPolicy.from_checkpoints(teacher=teacher.save(tmp_path / "teacher.pt"),
                                     student=save_student(tmp_path / "student.pt", student),
                                     critic=save_critic(tmp_path / "critic.pt", critic), num_candidates=4, seed=1)
    raw = raw_batch(2)
    out = p.plan(raw, generator=torch.Generator().manual_seed(3))
    s = p.critic.state_input(out.encoded, raw=raw)
    torch.testing.assert_close(out.q, p.critic.q(s, out.candidates))
    moved = {k: v.clone() for k, v in raw.items()}
    moved["neighbor_agents_past"][:, 0, -1, :2] += 3.0
    again = p.plan(moved, generator=torch.Generator().manual_seed(3))
    s_moved = p.critic.state_input(again.encoded, raw=moved)
    assert not torch.equal(s_moved[:, critic.config.state_dim:], s[:, critic.config.state_dim:])
    torch.testing.assert_close(again.q, p.critic.q(s_moved, again.candidates))
