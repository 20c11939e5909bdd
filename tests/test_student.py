"""The consistency student: boundary condition, preconditioning, the ego-only DiT against the teacher, sCM time map,
batching of K candidates, checkpoints."""
from __future__ import annotations

import math

import pytest
import torch

from rapid_planner.checkpoint import CheckpointError, save_checkpoint
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE
from rapid_planner.models.student import (
    ConsistencyStudent,
    boundary_coefficients,
    edm_coefficients,
    load_student,
    save_student,
    trigflow_time,
    vp_time,
)
from student_helpers import perturbed_teacher, raw_batch


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    teacher = perturbed_teacher()
    raw = raw_batch(3)
    inputs = teacher.normalize(raw)
    encoded = teacher.encode(inputs)
    return teacher, inputs, encoded


@pytest.mark.parametrize("kind", ["discrete", "scm"])
def test_boundary_condition_is_exact_at_zero(setup, kind):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, kind).eval()
    ctx = student.context(encoded)
    x = torch.randn(3, 5, 80, 4)
    with torch.no_grad():
        assert torch.equal(student(x, 0.0, ctx), x)
        assert torch.equal(student(x, torch.zeros(3), ctx), x)
        near = student(x, 1e-6, ctx)
        far = student(x, 0.5, ctx)
    assert (near - x).abs().max() < 1e-3
    assert (far - x).abs().max() > 0.1  # the network does act away from the boundary


def test_edm_coefficients_at_known_sigma():
    c_skip, c_out, c_in = edm_coefficients(torch.tensor([0.0, 0.5, 1.5]), 0.5)
    torch.testing.assert_close(c_skip, torch.tensor([1.0, 0.5, 0.25 / 2.5]))
    torch.testing.assert_close(c_out, torch.tensor([0.0, 0.25 / math.sqrt(0.5), 0.75 / math.sqrt(2.5)]))
    torch.testing.assert_close(c_in, torch.tensor([2.0, 1.0 / math.sqrt(0.5), 1.0 / math.sqrt(2.5)]))
    # unit-variance network input: c_in² (σ̃² + σ_d²) = 1
    s = torch.tensor([0.3, 2.0])
    _, _, c_in = edm_coefficients(s, 0.5)
    torch.testing.assert_close(c_in ** 2 * (s ** 2 + 0.25), torch.ones(2))


def test_edm_student_preconditioning_uses_sigma_over_alpha(setup):
    teacher, _, _ = setup
    student = ConsistencyStudent.from_teacher(teacher, preconditioning="edm")
    t = torch.tensor([0.1, 0.5, 0.98], dtype=torch.float64)
    inv_alpha, c_skip, c_out, c_in = student.coefficients(t)
    sigma_tilde = DEFAULT_SCHEDULE.sigma(t) / DEFAULT_SCHEDULE.alpha(t)
    torch.testing.assert_close(inv_alpha, 1 / DEFAULT_SCHEDULE.alpha(t))
    torch.testing.assert_close(c_skip, 0.25 / (sigma_tilde ** 2 + 0.25))
    torch.testing.assert_close(c_out, 0.5 * sigma_tilde / torch.sqrt(sigma_tilde ** 2 + 0.25))
    torch.testing.assert_close(c_in, 1 / torch.sqrt(sigma_tilde ** 2 + 0.25))


def test_boundary_coefficients_confine_the_skip_to_the_boundary():
    s = torch.tensor([0.0, 0.05, 0.5], dtype=torch.float64)
    c_skip, c_out, c_in = boundary_coefficients(s, 0.05)
    torch.testing.assert_close(c_skip, torch.tensor([1.0, 0.5, 0.0025 / 0.2525], dtype=torch.float64))
    torch.testing.assert_close(c_out, 1 - c_skip)
    torch.testing.assert_close(c_in, 1 / torch.sqrt(1 + s ** 2))  # α_t: F reads x_t = α_t x̃


def test_edm_discrete_forward_is_the_formula(setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, preconditioning="edm").eval()
    ctx = student.context(encoded)
    x = torch.randn(3, 2, 80, 4)
    t = torch.tensor([0.2, 0.6, 0.9])
    a, s = DEFAULT_SCHEDULE.alpha(t)[:, None, None, None], DEFAULT_SCHEDULE.sigma(t)[:, None, None, None]
    st = s / a
    with torch.no_grad():
        expected = (0.25 / (st ** 2 + 0.25)) * (x / a) + (0.5 * st / (st ** 2 + 0.25).sqrt()) * student.net(
            (x / a) / (st ** 2 + 0.25).sqrt(), t, ctx)
        torch.testing.assert_close(student(x, t, ctx), expected)


def test_boundary_discrete_forward_is_the_formula(setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, skip_sigma=0.05).eval()
    assert student.preconditioning == "boundary"
    ctx = student.context(encoded)
    x = torch.randn(3, 2, 80, 4)
    t = torch.tensor([0.002, 0.6, 0.9])
    a, s = DEFAULT_SCHEDULE.alpha(t)[:, None, None, None], DEFAULT_SCHEDULE.sigma(t)[:, None, None, None]
    c_skip = 0.0025 / ((s / a) ** 2 + 0.0025)
    with torch.no_grad():
        expected = c_skip * (x / a) + (1 - c_skip) * student.net(x, t, ctx)
        torch.testing.assert_close(student(x, t, ctx), expected, atol=1e-6, rtol=1e-5)


def test_boundary_student_starts_as_the_teachers_ego_denoiser():
    """Away from t_ε a teacher-initialised boundary student is the teacher's x0 prediction (every neighbour slot
    absent, so the teacher's ego output is the ego-only network), and copies almost none of x_t's per-pose noise."""
    teacher = perturbed_teacher(seed=3)
    raw = raw_batch(2, seed=3)
    raw["neighbor_agents_past"][:, : teacher.config.predicted_neighbor_num] = 0.0
    inputs = teacher.normalize(raw)
    encoded = teacher.encode(inputs)
    x = torch.randn(2, teacher.config.num_decoded_agents, 81, 4)
    x[:, :, 0] = encoded["current_states"]
    t = torch.tensor([0.5, 0.9])
    boundary = ConsistencyStudent.from_teacher(teacher).eval()
    edm = ConsistencyStudent.from_teacher(teacher, preconditioning="edm").eval()
    with torch.no_grad():
        ref = teacher.denoise(x, t, encoded, inputs)[:, 0, 1:]
        out = boundary(x[:, :1, 1:], t, boundary.context(encoded))[:, 0]
        out_edm = edm(x[:, :1, 1:], t, edm.context(encoded))[:, 0]
    assert (out - ref).abs().max() < 0.05 * (out_edm - ref).abs().max()
    low = torch.tensor(0.05)  # σ̃ ≈ 0.22: where the paper's skip still copies most of the noise
    assert float(boundary.copied_noise(low)) < 0.1 * float(edm.copied_noise(low))


def test_legacy_student_checkpoints_load_as_edm(tmp_path, setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, preconditioning="edm").eval()
    config = student.config.to_dict()
    del config["preconditioning"], config["skip_sigma"]  # a checkpoint written before the field existed
    path = save_checkpoint(tmp_path / "old.pt", {"student": student}, config, None, {}, kind="student")
    loaded = load_student(path)
    assert loaded.preconditioning == "edm"
    x = torch.randn(3, 2, 80, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 0.5, loaded.context(encoded)), student(x, 0.5, student.context(encoded)))


def test_ego_only_network_equals_teacher_dit_without_neighbours():
    teacher = perturbed_teacher(seed=3)
    raw = raw_batch(2, seed=3)
    raw["neighbor_agents_past"][:, : teacher.config.predicted_neighbor_num] = 0.0  # no predicted neighbour present
    inputs = teacher.normalize(raw)
    encoded = teacher.encode(inputs)
    assert bool(encoded["neighbor_current_mask"].all())
    student = ConsistencyStudent.from_teacher(teacher).eval()
    x = torch.randn(2, teacher.config.num_decoded_agents, 81, 4)
    x[:, :, 0] = encoded["current_states"]
    t = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        ref = teacher.denoise(x, t, encoded, inputs)[:, 0, 1:]
        out = student.net(x[:, :1, 1:], t, student.context(encoded))[:, 0]
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_k_candidates_in_one_batch_equal_separate_calls(setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher).eval()
    ctx = student.context(encoded)
    x = torch.randn(3, 4, 80, 4)
    with torch.no_grad():
        batched = student(x, 0.7, ctx)
        single = torch.cat([student(x[:, k:k + 1], 0.7, ctx) for k in range(4)], dim=1)
        per_candidate_t = student(x, torch.full((3, 4), 0.7), ctx)
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(batched, per_candidate_t, atol=1e-5, rtol=1e-5)


def test_scm_teacher_time_map():
    t = torch.linspace(0.01, 1.55, 50, dtype=torch.float64)
    tau = vp_time(t)
    torch.testing.assert_close(DEFAULT_SCHEDULE.alpha(tau), torch.cos(t))
    torch.testing.assert_close(DEFAULT_SCHEDULE.sigma(tau), torch.sin(t))
    torch.testing.assert_close(trigflow_time(tau), t)
    # method.md's closed form of the positive root
    a, b = 0.25 * (20.0 - 0.1), 0.5 * 0.1
    L = torch.log(torch.cos(t))
    torch.testing.assert_close(tau, (-b + torch.sqrt(b * b - 4 * a * L)) / (2 * a))


def test_scm_forward_is_trigflow(setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, "scm", scm_output="velocity").eval()
    ctx = student.context(encoded)
    x = torch.randn(3, 2, 80, 4)
    t_vp = torch.tensor([0.2, 0.5, 0.9])
    t = trigflow_time(t_vp)
    with torch.no_grad():
        F_ = student.net(x, vp_time(t), ctx)
        expected = torch.cos(t)[:, None, None, None] * x - torch.sin(t)[:, None, None, None] * F_
        torch.testing.assert_close(student(x, t_vp, ctx), expected, atol=1e-5, rtol=1e-5)


def test_scm_x0_student_is_the_discrete_one_in_trigflow_time(setup):
    """scm_output="x0": f_θ(x_t, t) is the boundary x0 predictor at VP time φ(t), its velocity is the implied one,
    and f = cos t x - sin t F holds (the TrigFlow form)."""
    teacher, _, encoded = setup
    scm = ConsistencyStudent.from_teacher(teacher, "scm").eval()
    discrete = ConsistencyStudent.from_teacher(teacher).eval()
    assert scm.scm_output == "x0" and not scm.outputs_velocity
    x = torch.randn(3, 2, 80, 4)
    t_vp = torch.tensor([0.05, 0.5, 0.9])
    t = trigflow_time(t_vp)
    c, s_ = torch.cos(t)[:, None, None, None], torch.sin(t)[:, None, None, None]
    with torch.no_grad():
        ctx = scm.context(encoded)
        f = scm.trigflow(x, t, ctx)
        torch.testing.assert_close(f, discrete(x, t_vp, discrete.context(encoded)), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(scm(x, t_vp, ctx), f, atol=1e-5, rtol=1e-5)
        F_ = scm.trigflow_velocity(x, t, ctx)
        torch.testing.assert_close(c * x - s_ * F_, f, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(scm.copied_noise(t_vp), discrete.copied_noise(t_vp))
    # the paper's velocity output copies cos t · sin t ε: f = cos t x_t - sin t F, x_t = cos t a0 + sin t ε
    velocity = ConsistencyStudent.from_teacher(teacher, "scm", scm_output="velocity")
    torch.testing.assert_close(velocity.copied_noise(t_vp), torch.cos(t) * torch.sin(t))
    with pytest.raises(ValueError, match="sigma_data"):
        ConsistencyStudent.from_teacher(teacher, "scm", sigma_data=0.5)


def test_scm_x0_student_starts_at_the_teacher_velocity_student_does_not():
    """The teacher-initialised x0 sCM student's implied velocity is the teacher's PF-ODE velocity
    (cos t x_t - â0) / sin t; the paper's velocity output reads the teacher's x0 as a velocity and points backwards."""
    teacher = perturbed_teacher(seed=3)
    raw = raw_batch(2, seed=3)
    raw["neighbor_agents_past"][:, : teacher.config.predicted_neighbor_num] = 0.0
    inputs = teacher.normalize(raw)
    encoded = teacher.encode(inputs)
    a0 = torch.randn(2, teacher.config.num_decoded_agents, 80, 4) * 0.5
    a0[..., 0] += 1.0  # plans that move forward
    z = torch.randn_like(a0)
    t = torch.tensor([0.6, 1.0], dtype=torch.float64)
    tau = vp_time(t).float()
    c, s_ = torch.cos(t).float()[:, None, None, None], torch.sin(t).float()[:, None, None, None]
    x_t = c * a0 + s_ * z
    x = torch.cat([encoded["current_states"][:, :, None], x_t], 2)
    x0_student = ConsistencyStudent.from_teacher(teacher, "scm").eval()
    velocity_student = ConsistencyStudent.from_teacher(teacher, "scm", scm_output="velocity").eval()
    with torch.no_grad():
        x0_hat = teacher.denoise(x, tau, encoded, inputs)[:, :1, 1:]
        v_teacher = (c * x_t[:, :1] - x0_hat) / s_
        v_x0 = x0_student.trigflow_velocity(x_t[:, :1], t.float(), x0_student.context(encoded))
        v_vel = velocity_student.trigflow_velocity(x_t[:, :1], t.float(), velocity_student.context(encoded))
    err_x0 = float((v_x0 - v_teacher).abs().max())
    err_vel = float((v_vel - v_teacher).abs().max())
    assert err_x0 < 0.05 * err_vel, (err_x0, err_vel)


def test_legacy_scm_checkpoints_load_with_velocity_output(tmp_path, setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, "scm", scm_output="velocity").eval()
    config = student.config.to_dict()
    del config["scm_output"]
    path = save_checkpoint(tmp_path / "old.pt", {"student": student}, config, None, {}, kind="student")
    loaded = load_student(path)
    assert loaded.outputs_velocity
    x = torch.randn(3, 2, 80, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 0.5, loaded.context(encoded)), student(x, 0.5, student.context(encoded)))


def test_student_checkpoint_round_trip(setup, tmp_path):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher).eval()
    path = save_student(tmp_path / "s.pt", student, {"teacher": "tiny"})
    loaded = load_student(path)
    assert loaded.metadata["teacher"] == "tiny"
    x = torch.randn(3, 2, 80, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 0.5, loaded.context(encoded)), student(x, 0.5, student.context(encoded)))
    save_checkpoint(tmp_path / "other.pt", student, student.config.to_dict(), kind="critic")
    with pytest.raises(CheckpointError, match="not a consistency student"):
        load_student(tmp_path / "other.pt")


def test_context_requires_teacher_encoder_outputs(setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher)
    with pytest.raises(KeyError, match="route_encoding"):
        student.context({"encoding": encoded["encoding"], "current_states": encoded["current_states"]})


# ---------------------------------------------------------------------------------------------- the spline head
@pytest.mark.parametrize("kind", ["discrete", "scm"])
def test_spline_head_outputs_lie_in_the_spline_span_and_keep_the_boundary(setup, kind):
    """With output_basis = M the network term of f_θ is a cubic spline with M control points; the skip term is not
    projected, so f_θ(x, 0) = x still holds exactly."""
    from rapid_planner.geometry.spline_basis import spline_projection

    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, kind, output_basis=12).eval()
    ctx = student.context(encoded)
    x = torch.randn(3, 4, 80, 4)
    P = torch.from_numpy(spline_projection(80, 12)).float()
    t = torch.tensor([0.3, 0.6, 0.9])
    with torch.no_grad():
        assert torch.equal(student(x, 0.0, ctx), x)
        skip = student.skip_weight(t)[:, None, None, None] * x
        network_term = student(x, t, ctx) - skip
        free = ConsistencyStudent.from_teacher(teacher, kind).eval()
        unprojected = free(x, t, free.context(encoded)) - free.skip_weight(t)[:, None, None, None] * x
    torch.testing.assert_close(torch.matmul(P, network_term), network_term, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(network_term, torch.matmul(P, unprojected), atol=1e-5, rtol=1e-4)
    assert (unprojected - torch.matmul(P, unprojected)).abs().max() > 1e-3  # the projection did something


def test_spline_head_round_trips_and_legacy_students_decode_every_pose(tmp_path, setup):
    teacher, _, encoded = setup
    student = ConsistencyStudent.from_teacher(teacher, output_basis=16).eval()
    path = save_student(tmp_path / "s.pt", student)
    loaded = load_student(path)
    assert loaded.config.output_basis == 16 and loaded.output_projection.shape == (80, 80)
    x = torch.randn(3, 2, 80, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 0.5, loaded.context(encoded)), student(x, 0.5, student.context(encoded)))
    config = student.config.to_dict()
    del config["output_basis"]  # a checkpoint written before the field existed
    old = load_student(save_checkpoint(tmp_path / "old.pt", {"student": student}, config, None, {}, kind="student"))
    assert old.config.output_basis == 0 and old.output_projection.numel() == 0


def test_spline_head_configuration_is_checked(setup):
    teacher, _, _ = setup
    with pytest.raises(ValueError, match="velocity sCM student"):
        ConsistencyStudent.from_teacher(teacher, "scm", scm_output="velocity", output_basis=16)
    with pytest.raises(ValueError, match="output_basis must be"):
        ConsistencyStudent.from_teacher(teacher, output_basis=2)
