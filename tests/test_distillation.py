"""Stage 3: the losses against hand computation, the teacher DDIM step, the grid, the EMA target, the anchor range,
critic guidance through the clip, the sCM tangent, a tiny two-mode distillation, and the command's files / resume."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rapid_planner.diffusion import eps_from_x0
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE
from rapid_planner.models.student import ConsistencyStudent, load_student, trigflow_time, vp_time
from rapid_planner.training.distillation import (
    DistillConfig,
    Distiller,
    consistency_grid,
    distance,
    distill,
    future_targets,
    scm_tangent,
)
from rapid_planner.training.trainer import ConfigurationChanged
from student_helpers import (
    LinearCritic,
    TwoModeTeacher,
    perturbed_teacher,
    raw_batch,
    sparse_raw_batch,
    two_mode_pattern,
)

S = DEFAULT_SCHEDULE


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def make(kind="discrete", critic=None, **cfg):
    teacher = perturbed_teacher()
    cfg.setdefault("preconditioning", "boundary")
    student = ConsistencyStudent.from_teacher(teacher, kind, dropout=cfg.pop("dropout", 0.0),
                                              preconditioning=cfg["preconditioning"],
                                              scm_output=cfg.get("scm_output", "x0"))
    cfg.setdefault("init_steps", 0)  # most tests look at the consistency phase; the warm start has its own
    config = DistillConfig(student=kind, device="cpu", warmup_steps=1, **cfg)
    return Distiller(teacher, student, config, critic)


# ---------------------------------------------------------------------------------------------- pieces
def test_distances_match_hand_computation():
    a = torch.tensor([[0.5, -2.0, 0.0], [3.0, 0.1, -0.2]])
    b = torch.zeros_like(a)
    huber = torch.tensor([0.5 * 0.25 + (2.0 - 0.5) + 0.0, (3.0 - 0.5) + 0.5 * 0.01 + 0.5 * 0.04])
    torch.testing.assert_close(distance(a, b, "huber", 1.0), huber)
    torch.testing.assert_close(distance(a, b, "squared"), (a ** 2).sum(1))
    torch.testing.assert_close(distance(a, b, "pseudo_huber", c=0.5), torch.sqrt((a ** 2).sum(1) + 0.25) - 0.5)


def test_grid_is_strictly_monotone_in_log_snr():
    for spacing in ("logSNR", "uniform"):
        ts = consistency_grid(S, 20, 1e-3, 0.98, spacing)
        assert ts.shape == (21,) and ts[0] == 1e-3 and ts[-1] == 0.98
        assert bool((ts[1:] > ts[:-1]).all())
        log_snr = S.log_snr(ts)
        assert bool((log_snr[1:] < log_snr[:-1]).all())
    steps = S.log_snr(consistency_grid(S, 20, 1e-3, 0.98, "logSNR")).diff()
    torch.testing.assert_close(steps, steps.mean().expand(20))  # equal log-SNR steps
    t_steps = consistency_grid(S, 20, 1e-3, 0.98, "uniform").diff()
    torch.testing.assert_close(t_steps, t_steps.mean().expand(20))


def test_future_targets_from_ego_and_neighbour_keys():
    ego = torch.tensor([[[1.0, 2.0, math.pi / 2]] * 4])  # [1, 4, 3]
    nb = torch.zeros(1, 5, 4, 3)
    nb[0, 0, :, 0] = 7.0
    out = future_targets({"ego_future": ego, "neighbor_agents_future": nb}, num_agents=3, future_len=4)
    assert out.shape == (1, 3, 4, 4)
    torch.testing.assert_close(out[0, 0, 0], torch.tensor([1.0, 2.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[0, 1, :, 0], torch.full((4,), 7.0))
    assert bool((out[0, 2] == 0).all())  # an absent neighbour stays exactly zero (no cos = 1 row)
    with pytest.raises(KeyError, match="no future target"):
        future_targets({"lanes": ego}, 3, 4)


# ---------------------------------------------------------------------------------------------- the CD term
class Recorder:
    """Wraps a student: records every call's inputs, returns its outputs."""

    def __init__(self, student):
        self.student, self.calls = student, []

    def __call__(self, x, t, ctx):
        self.calls.append((x.detach().clone(), torch.as_tensor(t).detach().clone()))
        return self.student(x, t, ctx)

    def context(self, encoded):
        return self.student.context(encoded)


def test_ddim_step_with_the_true_noise_recovers_x_prev():
    d = make()
    batch = raw_batch(4)
    inputs, encoded, a0 = d.prepare(batch)
    # a teacher that predicts the true clean trajectories: its DDIM step must land exactly on α_n a0 + σ_n ε
    d.teacher_x0 = lambda x, t, enc, inp: a0
    d.target = Recorder(d.target)
    g = torch.Generator().manual_seed(5)
    ctx = d.student.context(encoded)
    d.loss_cd(ctx, d.target.context(encoded), encoded, inputs, a0, g)
    g = torch.Generator().manual_seed(5)
    n = torch.randint(20, (4,), generator=g)
    eps = torch.randn(a0.shape, generator=g)
    t_n = d.grid[n]
    expected = S.alpha(t_n)[:, None, None, None].float() * a0 + S.sigma(t_n)[:, None, None, None].float() * eps
    (x_in, t_in), = d.target.calls
    torch.testing.assert_close(x_in, expected[:, :1], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(t_in, t_n.float())


def test_cd_loss_equals_hand_computation():
    d = make()
    batch = raw_batch(3)
    inputs, encoded, a0 = d.prepare(batch)
    ctx, ctx_t = d.student.context(encoded), d.target.context(encoded)
    loss = d.loss_cd(ctx, ctx_t, encoded, inputs, a0, torch.Generator().manual_seed(9))

    g = torch.Generator().manual_seed(9)
    n = torch.randint(20, (3,), generator=g)
    eps = torch.randn(a0.shape, generator=g)
    grid = consistency_grid(S, 20, 1e-3, 0.98)
    t1, t0 = grid[n + 1], grid[n]
    c = lambda v: v[:, None, None, None].float()  # noqa: E731
    x1 = c(S.alpha(t1)) * a0 + c(S.sigma(t1)) * eps
    with torch.no_grad():
        xin = torch.cat([encoded["current_states"][:, :, None], x1], dim=2)
        x0_hat = d.teacher.denoise(xin, t1.float(), encoded, inputs)[:, :, 1:]
        eps_hat = (x1 - c(S.alpha(t1)) * x0_hat) / c(S.sigma(t1))
        x0 = c(S.alpha(t0)) * x0_hat + c(S.sigma(t0)) * eps_hat
        target = d.target(x0[:, :1], t0.float(), ctx_t)
        online = d.student(x1[:, :1], t1.float(), ctx)
        diff = (online - target).abs()
        huber = torch.where(diff < 1.0, 0.5 * diff ** 2, diff - 0.5).flatten(1).sum(1)
    torch.testing.assert_close(loss.detach(), huber.mean(), atol=1e-5, rtol=1e-5)


def test_ema_target_is_eval_mode_without_gradient_and_follows_polyak():
    d = make(dropout=0.3, ema_decay=0.9)
    assert d.target.training is False and d.student.training is True
    assert not any(p.requires_grad for p in d.target.parameters())
    before = [p.detach().clone() for p in d.target.parameters()]
    d.step(raw_batch(3))
    assert all(p.grad is None for p in d.target.parameters())
    assert d.target.training is False
    for old, new, online in zip(before, d.target.parameters(), d.student.parameters()):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * online.detach())
    # eval mode means no dropout: the target is deterministic, the training-mode student is not
    inputs, encoded, a0 = d.prepare(raw_batch(2))
    with torch.no_grad():
        ctx = d.target.context(encoded)
        x = torch.randn(2, 1, 80, 4)
        assert torch.equal(d.target(x, 0.5, ctx), d.target(x, 0.5, ctx))
        ctx_s = d.student.context(encoded)
        assert not torch.equal(d.student(x, 0.5, ctx_s), d.student(x, 0.5, ctx_s))


def test_warm_start_phase_then_consistency_phase():
    d = make(init_steps=2, ema_decay=0.9)
    for _ in range(2):
        out = d.step(raw_batch(3))
        assert {"init", "anchor"} <= set(out) and "cd" not in out and "q_loss" not in out
        for t, s in zip(d.target.parameters(), d.student.parameters()):  # the target copies the student
            assert torch.equal(t, s)
    before = [p.detach().clone() for p in d.target.parameters()]
    out = d.step(raw_batch(3))
    assert "cd" in out and "init" not in out
    for old, new, online in zip(before, d.target.parameters(), d.student.parameters()):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * online.detach())


def test_warm_start_reads_grid_nodes_and_regresses_onto_the_teacher_denoiser():
    d = make(init_steps=10_000, anchor_t_max=0.05, w_dsm=0.0, lr=1e-3, preconditioning="edm")
    batch = raw_batch(8)
    inputs, encoded, a0 = d.prepare(batch)
    seen = []
    original = d.teacher_x0
    d.teacher_x0 = lambda x, t, e, i: (seen.append(t.double()), original(x, t, e, i))[1]
    ctx = d.student.context(encoded)
    d.loss_init(ctx, encoded, inputs, a0, torch.Generator().manual_seed(0))
    grid = d.grid.float()
    nodes = ((seen[0][:, None] - grid[None, 1:].double()).abs() < 1e-6).any(1)
    assert bool(nodes.all()), "warm-start times must be grid nodes t_1..t_N"
    d.teacher_x0 = original

    def gap():  # the student's distance to the teacher's ego x0 prediction on fixed noise, all grid nodes
        d.student.eval()
        with torch.no_grad():
            c = d.student.context(encoded)
            g = torch.Generator().manual_seed(1)
            total = 0.0
            for t in grid[1:]:
                x = d.schedule.add_noise(a0, torch.randn(a0.shape, generator=g), t.double().expand(a0.shape[0]))
                total += float(d._d(d.student(x[:, :1], t, c), d.teacher_x0(x, t.expand(a0.shape[0]), encoded,
                                                                             inputs)[:, :1]).mean())
        d.student.train()
        return total / (len(grid) - 1)

    start = gap()
    for _ in range(60):
        d.step(batch)
    assert gap() < 0.75 * start


def test_noise_floors_are_the_copied_noise_and_vanish_with_the_boundary_skip():
    """floors: d((c(t_online) - c(t_target)) ε, 0), c = c_skip σ̃; the boundary student's are a small fraction of the
    paper's EDM student's on the same draws, and a student whose network were exact would sit on them."""
    batch = raw_batch(8)
    out = {}
    for pre in ("edm", "boundary"):
        d = make(preconditioning=pre)
        inputs, encoded, a0 = d.prepare(batch)
        ctx = d.student.context(encoded)
        floors = {}
        d.loss_cd(ctx, d.target.context(encoded), encoded, inputs, a0, torch.Generator().manual_seed(3), floors)
        d.loss_anchor(ctx, a0[:, :1], torch.Generator().manual_seed(4), floors)
        out[pre] = {k: float(v) for k, v in floors.items()}
        # by hand for the anchor: same draws as loss_anchor
        g = torch.Generator().manual_seed(4)
        u = torch.rand(8, generator=g, dtype=torch.float64)
        t_d = d.config.t_eps + (d.config.anchor_t_max - d.config.t_eps) * u
        eps = torch.randn(a0[:, :1].shape, generator=g)
        c = (d.student.coefficients(t_d)[1] * d.schedule.sigma(t_d) / d.schedule.alpha(t_d)).float()
        expected = d._d(c[:, None, None, None] * eps, torch.zeros_like(eps)).mean()
        assert abs(out[pre]["anchor"] - float(expected)) < 1e-5 * max(1.0, float(expected))
    assert out["edm"]["anchor"] > 0.5 and out["edm"]["cd"] > 0.01
    assert out["boundary"]["anchor"] < 0.2 * out["edm"]["anchor"]
    assert out["boundary"]["cd"] < 0.2 * out["edm"]["cd"]


def test_anchor_samples_only_low_noise_and_regresses_to_data(monkeypatch):
    d = make(anchor_t_max=0.05)
    inputs, encoded, a0 = d.prepare(raw_batch(4))
    d.student = Recorder(d.student)
    ctx = d.student.context(encoded)
    for seed in range(20):
        d.loss_anchor(ctx, a0[:, :1], torch.Generator().manual_seed(seed))
    times = torch.cat([t for _, t in d.student.calls])
    assert times.numel() == 80
    assert float(times.min()) >= 1e-3 - 1e-9 and float(times.max()) <= 0.05 + 1e-7
    assert float(times.max()) > 0.04 and float(times.min()) < 0.01  # it does spread over the range


# ---------------------------------------------------------------------------------------------- critic guidance
def _guidance_setup(bias: float):
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))
    d = make(critic=LinearCritic(w), w_cd=0.0, w_dsm=0.0, w_q=1.0, lr=1e-3, grad_clip=0.0)
    with torch.no_grad():  # shift the student's output: far outside the clip when |bias| is large
        d.student.net.final_layer.proj[-1].bias.add_(bias)
    return d, w


def test_guidance_gradient_is_zero_outside_the_clip():
    d, _ = _guidance_setup(bias=1e4)
    inputs, encoded, _ = d.prepare(raw_batch(2))
    ctx = d.student.context(encoded)
    readout = d.one_step_readout(ctx, (2, 1, 80, 4), torch.Generator().manual_seed(0))
    assert bool((readout.abs() == d.config.readout_clip).all())
    loss, _ = d.loss_q(ctx, encoded, (2, 1, 80, 4), torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in d.student.parameters() if p.grad is not None]
    assert grads and all(float(g.abs().max()) == 0.0 for g in grads)


def test_guidance_points_up_the_critic_inside_the_clip():
    d, w = _guidance_setup(bias=0.0)
    batch = raw_batch(2)

    def q_of_readout():
        inputs, encoded, _ = d.prepare(batch)
        with torch.no_grad():
            a = d.one_step_readout(d.student.context(encoded), (2, 1, 80, 4), torch.Generator().manual_seed(3))
        assert float(a.abs().max()) < d.config.readout_clip  # inside the clip
        return float((a * w).sum())

    before = q_of_readout()
    for _ in range(3):
        d.step(batch)
    assert q_of_readout() > before
    assert d.q_scale.value is not None and float(d.q_scale.value) > 0


def test_two_step_guidance_scores_the_deployed_readout_and_climbs_it():
    """guidance_readout="two_step": L_Q reads the NFE = 2 sample (readout at T, re-noise at t_1, readout, the skip
    copy cancelled), computed here by hand on the same draws, and its gradient raises Q̄ of that sample."""
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))
    d = make(critic=LinearCritic(w), w_cd=0.0, w_dsm=0.0, w_q=1.0, lr=1e-3, grad_clip=0.0,
             guidance_readout="two_step")
    batch = raw_batch(2)
    inputs, encoded, _ = d.prepare(batch)
    ctx = d.student.context(encoded)
    with torch.no_grad():
        a = d.two_step_readout(ctx, (2, 1, 80, 4), torch.Generator().manual_seed(3))
        g = torch.Generator().manual_seed(3)
        z1 = torch.randn(2, 1, 80, 4, generator=g)
        t = torch.linspace(0.98, 1e-3, 3, dtype=torch.float64)
        x0 = d.student(S.sigma(t[0]).float() * z1, t[0].float(), ctx)
        z2 = torch.randn(2, 1, 80, 4, generator=g)
        x0 = d.student(S.alpha(t[1]).float() * x0 + S.sigma(t[1]).float() * z2, t[1].float(), ctx)
        x0 = x0 - (d.student.skip_weight(t[1]) * S.sigma(t[1])).float() * z2
    torch.testing.assert_close(a, x0.clamp(-10.0, 10.0), atol=1e-5, rtol=1e-5)

    def q_of_readout():
        inputs, encoded, _ = d.prepare(batch)
        with torch.no_grad():
            return float((d.two_step_readout(d.student.context(encoded), (2, 1, 80, 4),
                                              torch.Generator().manual_seed(3)) * w).sum())

    before = q_of_readout()
    for _ in range(3):
        d.step(batch)
    assert q_of_readout() > before


# ---------------------------------------------------------------------------------------------- sCM
@pytest.mark.parametrize("output", ["x0", "velocity"])
def test_scm_tangent_equals_finite_differences(output):
    teacher = perturbed_teacher(scale=0.2)
    student = ConsistencyStudent.from_teacher(teacher, "scm", dropout=0.0, scm_output=output).double().eval()
    raw = raw_batch(2)
    encoded = teacher.encode(teacher.normalize(raw))
    encoded = {k: v.double() if v.is_floating_point() else v for k, v in encoded.items()}
    ctx = student.context(encoded)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 1, 80, 4, generator=g, dtype=torch.float64)
    v = torch.randn(2, 1, 80, 4, generator=g, dtype=torch.float64)
    t = torch.tensor([0.4, 1.1], dtype=torch.float64)
    f, tangent = scm_tangent(student, x, t, v, ctx)
    h = 1e-4
    with torch.no_grad():
        fd = (student.trigflow(x + h * v, t + h, ctx) - student.trigflow(x - h * v, t - h, ctx)) / (2 * h)
        torch.testing.assert_close(f, student.trigflow(x, t, ctx))
    assert float(tangent.abs().max()) > 1e-2
    torch.testing.assert_close(tangent, fd, atol=2e-4 * float(fd.abs().max()), rtol=1e-3)


@pytest.mark.parametrize("output", ["x0", "velocity"])
def test_scm_losses_use_the_time_map_and_velocity_anchor(output):
    d = make("scm", scm_output=output)
    inputs, encoded, a0 = d.prepare(raw_batch(3))
    ctx = d.student.context(encoded)
    l_scm, l_diff, g_norm = d.loss_scm(ctx, encoded, inputs, a0, torch.Generator().manual_seed(1))
    assert l_scm.requires_grad and l_diff.requires_grad
    # the normalised tangent bounds the sCM term: ||g / (||g|| + c)||² < 1 per sample
    assert 0.0 < float(l_scm) < 1.0 and float(g_norm) > 0
    # the velocity anchor equals || F - (cos t z - sin t a0) ||² with the same draws
    g = torch.Generator().manual_seed(1)
    lo, hi = trigflow_time(torch.tensor([1e-3, 0.98], dtype=torch.float64))
    t = torch.atan(torch.exp(-1.0 + 1.4 * torch.randn(3, generator=g, dtype=torch.float64))).clamp(lo, hi)
    z = torch.randn(a0.shape, generator=g)
    c, s = torch.cos(t).float()[:, None, None, None], torch.sin(t).float()[:, None, None, None]
    with torch.no_grad():
        F_ = d.student.trigflow_velocity((c * a0 + s * z)[:, :1], t.float(), ctx)
        per_sample = (F_ - (c * z - s * a0)[:, :1]).square().flatten(1).sum(1)
        w = torch.ones(3) if output == "velocity" else torch.sin(t).float() ** 2  # x0: measured on f = D_θ
        expected = (w * per_sample).mean()
    torch.testing.assert_close(l_diff.detach(), expected, atol=1e-4, rtol=1e-4)
    if output == "x0":  # (σ_d sin t)² ||F - v||² = ||f - a0||²
        with torch.no_grad():
            f = d.student.trigflow((c * a0 + s * z)[:, :1], t.float(), ctx)
        torch.testing.assert_close(l_diff.detach(), (f - a0[:, :1]).square().flatten(1).sum(1).mean(),
                                   atol=1e-3, rtol=1e-3)
    assert torch.allclose(S.alpha(vp_time(t)), torch.cos(t))


def test_scm_tangent_warmup_starts_at_the_teachers_velocity():
    """r = 0 (first step of the warm-up): g = cos² t (v_t - σ_d F_θ⁻), the pull toward the teacher's velocity v_t
    (checked by hand on the same draws); r rises linearly to 1 and then g = cos t df_θ/dt."""
    d = make("scm", scm_warmup_steps=10)
    assert d.tangent_warmup() == 0.0
    inputs, encoded, a0 = d.prepare(raw_batch(3))
    ctx = d.student.context(encoded)
    _, _, g0 = d.loss_scm(ctx, encoded, inputs, a0, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    lo, hi = trigflow_time(torch.tensor([1e-3, 0.98], dtype=torch.float64))
    t = torch.atan(torch.exp(-1.0 + 1.4 * torch.randn(3, generator=g, dtype=torch.float64))).clamp(lo, hi)
    z = torch.randn(a0.shape, generator=g)
    c, s_ = torch.cos(t).float()[:, None, None, None], torch.sin(t).float()[:, None, None, None]
    x_t = c * a0 + s_ * z
    with torch.no_grad():
        tau = vp_time(t)
        x0_hat = d.teacher_x0(x_t, tau.float(), encoded, inputs)
        v_t = (c * eps_from_x0(x_t, x0_hat, tau, S) - s_ * x0_hat)[:, :1]
        F_ = d.student.trigflow_velocity(x_t[:, :1], t.float(), ctx)
        expected = (c * c * (v_t - F_)).flatten(1).norm(dim=1).mean()
    torch.testing.assert_close(g0, expected, atol=1e-4, rtol=1e-3)
    d.step_count = 5
    assert d.tangent_warmup() == 0.5
    d.step_count = 10
    assert d.tangent_warmup() == 1.0
    _, _, g1 = d.loss_scm(ctx, encoded, inputs, a0, torch.Generator().manual_seed(1))
    assert abs(float(g1) - float(g0)) > 1e-3  # the full tangent is another vector


@pytest.mark.parametrize("kind", ["discrete", "scm"])
def test_training_step_is_finite_with_critic(kind):
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))
    d = make(kind, critic=LinearCritic(w))
    out = d.step(raw_batch(3))
    assert all(torch.isfinite(v).all() for v in out.values())
    assert "q_loss" in out and d.step_count == 1


# ---------------------------------------------------------------------------------------------- a tiny problem
@pytest.mark.slow
def test_two_mode_distillation_approaches_the_teacher():
    """Exact two-mode teacher, future_len 8: distillation brings the student's 1-step readout towards the teacher's
    PF-ODE solution and its 2-step samples onto the two modes (both covered)."""
    from rapid_planner.diffusion import sample_consistency, sample_ddim, time_grid

    torch.manual_seed(0)
    m = two_mode_pattern(8)
    teacher = TwoModeTeacher(m)
    student = ConsistencyStudent.from_teacher(teacher, dropout=0.0)
    cfg = DistillConfig(device="cpu", lr=3e-3, warmup_steps=10, ema_decay=0.95, w_q=0.0, batch_size=32,
                        init_steps=0)
    d = Distiller(teacher, student, cfg)
    scenes = raw_batch(32, seed=1, config=teacher.config)
    inputs, encoded = d.prepare({**scenes, "target": torch.zeros(32, 4, 8, 4)})[:2]
    d.prepare = lambda batch: (inputs, encoded, teacher.state_normalizer.normalize(batch["target"]))

    eval_encoded = {k: v[:2] for k, v in encoded.items()}
    z = torch.randn(2, 64, 8, 4, generator=torch.Generator().manual_seed(11))
    x_T = S.sigma(torch.tensor(0.98, dtype=torch.float64)).float() * z
    den = lambda x, t: teacher.posterior_mean(x.reshape(-1, 8, 4), t.repeat_interleave(64)).reshape(x.shape)  # noqa
    ode = sample_ddim(den, x_T, time_grid(S, 40, 0.98, 1e-3), S, denoise_to_zero=True)

    def evaluate():
        student.eval()
        ctx = student.context(eval_encoded)
        with torch.no_grad():
            one_step_err = (student(x_T, 0.98, ctx) - ode).pow(2).mean().sqrt()
            ts = torch.linspace(0.98, 1e-3, 3, dtype=torch.float64)
            x = sample_consistency(student.denoiser(ctx), x_T, ts, S, generator=torch.Generator().manual_seed(5),
                                   clip=1.0)
            readout = student(x_T, 0.98, ctx).clamp(-1.0, 1.0)

        def nearest_mode(y):
            dist = torch.stack([(y - m).pow(2).mean((-1, -2)).sqrt(), (y + m).pow(2).mean((-1, -2)).sqrt()])
            return dist.min(0).values.mean(), dist

        near, dist = nearest_mode(x)
        return (float(one_step_err), float(near), float((dist[0] < dist[1]).float().mean()),
                float(nearest_mode(readout)[0]))

    err0, near0, _, _ = evaluate()
    g = torch.Generator().manual_seed(0)
    for _ in range(400):
        a = teacher.samples(32, g)
        joint = torch.zeros(32, 4, 8, 4)
        joint[:, 0] = a
        d.step({"target": teacher.state_normalizer.inverse(joint)})
    err1, near1, plus, near_readout = evaluate()
    assert err1 < 0.8 * err0, (err0, err1)
    assert near1 < 0.6 * near0, (near0, near1)
    assert 0.15 < plus < 0.85, plus  # both modes
    # the 1-step readout regresses towards the average of the modes, so the 2-step samples sit closer to a mode.
    # The averaging is real but weak on this toy (the readout already lands near a mode), hence only the order is
    # asserted.
    assert near1 < near_readout, (near1, near_readout)

    # critic best-of-K picks the rewarded mode (+m); a random pick does not prefer it
    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.policy.deploy_config import DeployConfig

    scenes8 = {k: v[:8] for k, v in scenes.items()}
    best = RAPiDPolicy(teacher, student, LinearCritic(m), DeployConfig(num_candidates=32, seed=1)).plan(scenes8)
    chosen = best.candidates[torch.arange(8), best.index]
    assert bool(((chosen - m).pow(2).sum((-1, -2)) < (chosen + m).pow(2).sum((-1, -2))).all())
    rand = RAPiDPolicy(teacher, student, None, DeployConfig(num_candidates=32, seed=1, selection="random"))
    picked = rand.plan(scenes8)
    picked = picked.candidates[torch.arange(8), picked.index]
    assert not bool(((picked - m).pow(2).sum((-1, -2)) < (picked + m).pow(2).sum((-1, -2))).all())


# ---------------------------------------------------------------------------------------------- the command
@pytest.mark.slow
def test_distill_writes_files_and_resumes_exactly(tmp_path):
    teacher = perturbed_teacher()
    data = []
    for i in range(6):
        b = sparse_raw_batch(1, seed=i)
        data.append({k: v[0] for k, v in b.items()})
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))

    def run(out, steps, resume=True, **changes):
        cfg = DistillConfig(out=str(out), steps=steps, batch_size=2, log_every=2, save_every=2, device="cpu",
                            progress=False, warmup_steps=1, teacher="tiny-teacher", init_steps=3, **changes)
        return distill(cfg, dataset=data, teacher=teacher, critic=LinearCritic(w), resume=resume)

    straight = run(tmp_path / "a", 4)
    run(tmp_path / "b", 2)
    with pytest.raises(ConfigurationChanged, match=r"\(grid, w_q differ\)"):  # not a silent continuation
        run(tmp_path / "b", 4, w_q=0.5, grid="uniform")
    resumed = run(tmp_path / "b", 4)
    history = json.loads((tmp_path / "a" / "history.json").read_text())
    assert history == json.loads((tmp_path / "b" / "history.json").read_text())  # the same curve
    assert history["steps"] == [2, 4] and set(history) >= {"init", "cd", "q_loss"}
    # every column is aligned with the steps: steps 1-2 are all warm start (no consistency term), 3-4 are logged at 4
    assert history["init"][0] is not None and history["init"][1] is not None
    assert history["cd"][0] is None and history["cd"][1] is not None
    for name in ("last.pt", "loss_curves.png", "history.json", "student.pt"):
        assert (tmp_path / "a" / name).exists(), name
    s1, s2 = load_student(straight), load_student(resumed)
    assert s1.metadata["teacher"] == "tiny-teacher" and s1.metadata["steps"] == 4
    for (k, p1), p2 in zip(s1.state_dict().items(), s2.state_dict().values()):
        torch.testing.assert_close(p1, p2, msg=k)
    assert not all(torch.equal(p, q) for p, q in zip(s1.parameters(), ConsistencyStudent.from_teacher(teacher).parameters()))


@pytest.mark.parametrize("kind", ["discrete", "scm"])
def test_distill_with_the_spline_head_trains_and_ships_a_spline_student(tmp_path, kind):
    teacher = perturbed_teacher()
    data = [{k: v[0] for k, v in sparse_raw_batch(1, seed=i).items()} for i in range(4)]
    w = torch.randn(80, 4, generator=torch.Generator().manual_seed(0))
    cfg = DistillConfig(out=str(tmp_path), steps=3, batch_size=2, log_every=1, save_every=3, device="cpu",
                        progress=False, warmup_steps=1, teacher="tiny-teacher", init_steps=1, student=kind,
                        output_basis=12, scm_warmup_steps=1)
    student = load_student(distill(cfg, dataset=data, teacher=teacher, critic=LinearCritic(w)))
    assert student.config.output_basis == 12
    history = json.loads((tmp_path / "history.json").read_text())
    assert all(np.isfinite(v) for v in history["loss"] if v is not None)
    ctx = student.context(teacher.encode(teacher.normalize(sparse_raw_batch(2, seed=9))))
    x = torch.randn(2, 3, 80, 4)
    with torch.no_grad():
        term = student(x, 0.7, ctx) - student.skip_weight(torch.tensor(0.7)) * x
    torch.testing.assert_close(student.smooth(term), term, atol=1e-5, rtol=1e-4)


def test_the_spline_head_is_the_default_of_every_x0_student():
    assert DistillConfig().student_output_basis == 16
    assert DistillConfig(student="scm").student_output_basis == 16
    assert DistillConfig(student="scm", scm_output="velocity").student_output_basis == 0  # no x0 to smooth
    assert DistillConfig(output_basis=0).student_output_basis == 0  # the paper's free poses, as a switch
    with pytest.raises(ValueError, match="output_basis"):
        DistillConfig(output_basis=-1)
