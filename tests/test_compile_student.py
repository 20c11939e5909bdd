"""`DeployConfig.compile_student`: the compiled student plans what the eager one plans; a failed compilation warns and
falls back to the eager student."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.deploy import RAPiDPolicy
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


def test_failed_compilation_warns_and_runs_the_student_eagerly(parts, monkeypatch):
    teacher, student, critic = parts

    def broken_compile(module, *args, **kwargs):
        def call(*a, **k):
            raise RuntimeError("no C++ compiler found")
        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    with pytest.warns(RuntimeWarning, match="compile_student.*no C\\+\\+ compiler found.*eagerly"):
        fallback = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4, compile_student=True))
    assert not fallback.student_compiled
    eager = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=4))
    raw = raw_batch(1)
    assert torch.equal(fallback.plan(raw).ego_plan, eager.plan(raw).ego_plan)
