"""`DeployConfig.compile_student` / `compile_critic`: the compiled student plans what the eager one plans, the compiled
critic scores what the eager one scores; a failed compilation warns and falls back to the eager part."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM
from rapid_planner.models.critic import Critic, CriticConfig
from rapid_planner.models.student import ConsistencyStudent
from rapid_planner.policy.deploy_config import DeployConfig
from student_helpers import LinearCritic, perturbed_teacher, raw_batch


@pytest.fixture(scope="module")
def parts():
    teacher = perturbed_teacher()
    student = ConsistencyStudent.from_teacher(teacher)
    return teacher, student, LinearCritic(torch.randn(80, 4, generator=torch.Generator().manual_seed(0)))


@pytest.mark.slow  # compiles the tiny student (tens of seconds on a cold compiler cache)
def test_compiled_student_plans_what_the_eager_student_plans(parts):
    teacher, student, critic = parts
    compiled = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=8, compile_student=True))
    if not compiled.student_compiled:
        pytest.skip("torch.compile is not supported here (the policy warned and runs the student eagerly)")
    eager = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=8))
    raw = raw_batch(1)
    for _ in range(2):  # the policy's generator advances alike in both
        a, b = eager.plan(raw), compiled.plan(raw)
        # float32 rounding of fused kernels: plans of ~20 m (x = 10 + 20 a) carry ~1e-6 relative error per op, and
        # the boundary student passes the network's output through at c_out ≈ 1 (EDM halved it), so 5e-5 m
        assert (a.ego_plan - b.ego_plan).abs().max().item() <= 5e-5  # metres / radians
        assert torch.equal(a.index, b.index)
        torch.testing.assert_close(a.candidates, b.candidates, rtol=0, atol=5e-5)


def broken_compile(module, *args, **kwargs):
    """A torch.compile whose compiled function fails on its first call, as without a C++ compiler."""
    def call(*a, **k):
        raise RuntimeError("no C++ compiler found")
    return call


def test_failed_compilation_warns_and_runs_the_student_eagerly(parts, monkeypatch):
    teacher, student, critic = parts
    monkeypatch.setattr(torch, "compile", broken_compile)
    with pytest.warns(RuntimeWarning, match="compile_student.*no C\\+\\+ compiler found.*eagerly"):
        fallback = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4, compile_student=True))
    assert not fallback.student_compiled
    eager = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4))
    raw = raw_batch(1)
    assert torch.equal(fallback.plan(raw).ego_plan, eager.plan(raw).ego_plan)


def scene_critic(teacher) -> Critic:
    """An untrained critic that reads the ego's dynamics and the plan interactions of the tiny teacher's scenes."""
    c = teacher.config
    torch.manual_seed(0)
    config = CriticConfig.for_teacher(c.hidden_dim, teacher.state_normalizer.mean[0, 0].tolist(),
                                      teacher.state_normalizer.std[0, 0].tolist(), hidden_dim=32, interactions=True,
                                      ego_dynamics=True,
                                      context_slots=[c.agent_num, c.static_objects_num, c.lane_num, c.lane_len])
    return Critic(config).eval()


@pytest.mark.slow  # compiles the critic's scoring (tens of seconds on a cold compiler cache)
def test_compiled_critic_scores_what_the_eager_critic_scores(parts):
    teacher, student, _ = parts
    critic = scene_critic(teacher)
    compiled = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=8, compile_critic=True))
    if not compiled.critic_compiled:
        pytest.skip("torch.compile is not supported here (the policy warned and runs the critic eagerly)")
    assert not compiled.student_compiled
    eager = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=8))
    for batch in (1, 2):  # the warm-up's batch, then another (a recompilation)
        raw = raw_batch(batch)
        ego = torch.randn(batch, EGO_DYNAMICS_DIM, generator=torch.Generator().manual_seed(batch))
        a, b = eager.plan(raw, ego_dynamics=ego), compiled.plan(raw, ego_dynamics=ego)
        torch.testing.assert_close(a.candidates, b.candidates, rtol=0, atol=0)  # the student is eager in both
        assert float(a.q.std()) > 0  # the scores rank something
        torch.testing.assert_close(a.q, b.q, rtol=1e-4, atol=1e-5)
        assert torch.equal(a.index, b.index)


def test_failed_critic_compilation_warns_and_runs_the_critic_eagerly(parts, monkeypatch):
    teacher, student, _ = parts
    critic = scene_critic(teacher)
    monkeypatch.setattr(torch, "compile", broken_compile)
    with pytest.warns(RuntimeWarning, match="compile_critic.*no C\\+\\+ compiler found.*eagerly"):
        fallback = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4, compile_critic=True))
    assert not fallback.critic_compiled
    eager = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4))
    raw, ego = raw_batch(1), torch.zeros(1, EGO_DYNAMICS_DIM)
    torch.testing.assert_close(fallback.plan(raw, ego_dynamics=ego).q, eager.plan(raw, ego_dynamics=ego).q,
                               rtol=0, atol=0)
