"""Samplers on an analytic case: Gaussian data has a closed-form optimal x0 denoiser and a closed-form PF-ODE flow."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.diffusion import (SAMPLERS, VPSchedule, append_dims, sample_consistency, sample_ddim,
                                     sample_dpmpp_multistep, time_grid)

F64 = torch.float64
S = VPSchedule()
M = torch.tensor([0.7, -0.3, 0.0, 1.5], dtype=F64)  # data mean per dimension
SD = torch.tensor([0.3, 0.5, 0.2, 0.8], dtype=F64)  # data standard deviation per dimension


def gaussian_denoiser(x, t):
    """E[x0 | x_t] for x0 ~ N(M, SD²): M + α SD² / (α² SD² + σ²) (x_t - α M)."""
    a, s = append_dims(S.alpha(t), x.ndim).to(x.dtype), append_dims(S.sigma(t), x.ndim).to(x.dtype)
    m, sd = M.to(x.dtype), SD.to(x.dtype)
    return m + a * sd**2 / (a**2 * sd**2 + s**2) * (x - a * m)


def exact_flow(x, t, t_next):
    """The PF-ODE solution for Gaussian data: the standardised x_t is constant along the flow."""
    a, s, an, sn = S.alpha(t), S.sigma(t), S.alpha(t_next), S.sigma(t_next)
    return an * M + torch.sqrt(an**2 * SD**2 + sn**2) / torch.sqrt(a**2 * SD**2 + s**2) * (x - a * M)


def _x_T(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x0 = M + SD * torch.randn(n, 4, generator=g, dtype=F64)
    return S.add_noise(x0, torch.randn(n, 4, generator=g, dtype=F64), 1.0)


class Recorder:
    """Wraps a denoiser and records the time and input of every call."""

    def __init__(self, fn):
        self.fn, self.t, self.x = fn, [], []

    def __call__(self, x, t):
        assert t.shape == (x.shape[0],) and t.dtype == x.dtype
        self.t.append(t.clone())
        self.x.append(x.clone())
        return self.fn(x, t)


def _errors(order, steps_list, spacing="logSNR"):
    x_T = _x_T()
    ref = exact_flow(x_T, torch.tensor(1.0, dtype=F64), torch.tensor(1e-3, dtype=F64))
    errs = []
    for n in steps_list:
        out = sample_dpmpp_multistep(gaussian_denoiser, x_T, time_grid(S, n, 1.0, 1e-3, spacing), S, order=order,
                                     lower_order_final=False)
        errs.append((out - ref).abs().max().item())
    return errs


def test_dpmpp_order2_converges_at_second_order():
    e20, e40, e80 = _errors(2, [20, 40, 80])
    assert e80 < 1e-2
    assert 3.3 < e20 / e40 < 4.6 and 3.5 < e40 / e80 < 4.5  # error ~ h²: doubling the steps divides it by ~4


def test_dpmpp_order1_converges_at_first_order():
    e20, e40, e80 = _errors(1, [20, 40, 80])
    assert 1.8 < e20 / e40 < 2.2 and 1.85 < e40 / e80 < 2.15  # error ~ h


def test_dpmpp_order2_beats_order1():
    assert _errors(2, [20])[0] < 0.25 * _errors(1, [20])[0]


def test_ddim_equals_dpmpp_order1():
    x_T, ts = _x_T(), time_grid(S, 7, 1.0, 1e-3)
    a = sample_ddim(gaussian_denoiser, x_T, ts, S, denoise_to_zero=True)
    b = sample_dpmpp_multistep(gaussian_denoiser, x_T, ts, S, order=1, denoise_to_zero=True)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["dpmpp_multistep", "ddim"])
@pytest.mark.parametrize("steps", [1, 3, 10])
def test_nfe_times_and_denoise_to_zero(name, steps):
    sampler = SAMPLERS[name]
    ts, x_T = time_grid(S, steps, 1.0, 1e-3), _x_T(8)
    rec = Recorder(gaussian_denoiser)
    x_end = sampler(rec, x_T, ts, S)
    assert len(rec.t) == steps  # the step to ts[N] needs no new call
    torch.testing.assert_close(torch.stack([t[0] for t in rec.t]), ts[:-1], rtol=0, atol=0)
    rec_dtz = Recorder(gaussian_denoiser)
    x0 = sampler(rec_dtz, x_T, ts, S, denoise_to_zero=True)
    assert len(rec_dtz.t) == steps + 1 and rec_dtz.t[-1][0].item() == ts[-1].item()
    # denoise-to-zero = one more x0 prediction at ts[N] of the undenoised result
    torch.testing.assert_close(x0, gaussian_denoiser(x_end, ts[-1].expand(8)), rtol=0, atol=1e-14)


def test_lower_order_final_follows_the_official_rule():
    x_T = _x_T(8)
    for steps, lowers in [(5, True), (10, False)]:  # official: only below 10 steps is the last step first order
        ts = time_grid(S, steps, 1.0, 1e-3)
        on = sample_dpmpp_multistep(gaussian_denoiser, x_T, ts, S, lower_order_final=True)
        off = sample_dpmpp_multistep(gaussian_denoiser, x_T, ts, S, lower_order_final=False)
        assert (not torch.equal(on, off)) == lowers


def test_post_step_after_every_step_and_callback():
    ts, x_T = time_grid(S, 6, 1.0, 1e-3), _x_T(8)
    applied = []

    def post_step(x):
        applied.append(1)
        return torch.cat([torch.full_like(x[:, :1], 0.25), x[:, 1:]], dim=1)

    infos = []
    for name in ["dpmpp_multistep", "ddim"]:
        applied.clear(), infos.clear()
        rec = Recorder(gaussian_denoiser)
        out = SAMPLERS[name](rec, x_T, ts, S, post_step=post_step, callback=infos.append, denoise_to_zero=True)
        assert len(applied) == 7 and len(infos) == 7
        assert bool((out[:, 0] == 0.25).all())
        for x_in in rec.x[1:]:  # every call after the first sees the projected sample
            assert bool((x_in[:, 0] == 0.25).all())
        assert [i["i"] for i in infos] == list(range(7))
        torch.testing.assert_close(torch.stack([i["t"] for i in infos]), ts, rtol=0, atol=0)
        torch.testing.assert_close(infos[-1]["x"], out, rtol=0, atol=0)


@pytest.mark.parametrize("bad", [torch.tensor([1.0]), torch.tensor([0.5, 0.7]), torch.tensor([1.0, 0.5, 0.5]),
                                 torch.tensor([1.0, 0.0]), torch.ones(2, 2)])
def test_bad_time_grids_are_refused(bad):
    for sampler in SAMPLERS.values():
        with pytest.raises(ValueError, match="ts must"):
            sampler(gaussian_denoiser, _x_T(2), bad, S)


def test_order_is_validated():
    with pytest.raises(ValueError, match="order"):
        sample_dpmpp_multistep(gaussian_denoiser, _x_T(2), time_grid(S, 4), S, order=3)


def test_float32_runs_and_agrees_with_float64():
    ts, x_T = time_grid(S, 10, 1.0, 1e-3), _x_T(8)
    out64 = sample_dpmpp_multistep(gaussian_denoiser, x_T, ts, S, denoise_to_zero=True)
    out32 = sample_dpmpp_multistep(gaussian_denoiser, x_T.float(), ts, S, denoise_to_zero=True)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out64, rtol=0, atol=1e-5)


# --- multistep consistency sampling -----------------------------------------------------------------------------

def test_consistency_with_exact_f_returns_it_and_counts_nodes():
    target = torch.randn(5, 3, 7)
    for nfe in [1, 2, 4]:
        ts = torch.linspace(0.98, 1e-3, nfe + 1, dtype=F64)
        rec = Recorder(lambda x, t: target.clone())
        out = sample_consistency(rec, torch.randn(5, 3, 7), ts, S, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(out, target, rtol=0, atol=0)
        assert len(rec.t) == nfe
        torch.testing.assert_close(torch.stack([t[0] for t in rec.t]).double(), ts[:-1].float().double(), rtol=0,
                                   atol=0)


def test_consistency_renoises_the_readout_with_fresh_generator_noise():
    target = torch.randn(4, 6)
    ts = torch.tensor([0.98, 0.6, 0.2, 1e-3], dtype=F64)
    rec = Recorder(lambda x, t: target * (1 + t[:, None]))  # the readout at each node, known in closed form
    x_T = S.sigma(0.98).float() * torch.randn(4, 6)
    sample_consistency(rec, x_T, ts, S, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    torch.testing.assert_close(rec.x[0], x_T, rtol=0, atol=0)
    for i in (1, 2):
        z = torch.randn(4, 6, generator=g)
        prev = target * (1 + rec.t[i - 1][:, None])
        expected = S.alpha(ts[i]).float() * prev + S.sigma(ts[i]).float() * z
        torch.testing.assert_close(rec.x[i], expected, rtol=1e-6, atol=1e-6)


def test_consistency_seeding_clip_and_post_step():
    ts = torch.linspace(0.98, 1e-3, 3, dtype=F64)
    f = lambda x, t: 3.0 * torch.tanh(x)  # noqa: E731 — depends on x, so the noise matters
    x_T = torch.randn(8, 5)
    run = lambda seed, **kw: sample_consistency(f, x_T, ts, S, generator=torch.Generator().manual_seed(seed), **kw)  # noqa: E731
    torch.testing.assert_close(run(1), run(1), rtol=0, atol=0)
    assert not torch.equal(run(1), run(2))
    assert run(1).abs().max() > 1.0 and run(1, clip=1.0).abs().max() <= 1.0
    torch.testing.assert_close(run(1, clip=1.0), run(1).clamp(-1, 1), rtol=0, atol=0)
    calls = []
    post = lambda x0: (calls.append(1), x0 * 0)[1]  # noqa: E731
    assert bool((run(1, post_step=post) == 0).all()) and len(calls) == 2


def test_consistency_recovers_gaussian_data_with_the_exact_flow_map():
    # the exact consistency function of Gaussian data maps x_t along the PF-ODE to t -> 0
    f = lambda x, t: exact_flow(x, t[0], torch.tensor(1e-9, dtype=F64))  # noqa: E731
    x_T = _x_T(20000, seed=1)
    out = sample_consistency(f, x_T, torch.tensor([1.0, 0.5, 1e-3], dtype=F64), S,
                             generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.mean(0), M, rtol=0, atol=0.03)
    torch.testing.assert_close(out.std(0), SD, rtol=0.05, atol=0)


def test_registry_has_one_signature():
    import inspect
    for name, fn in SAMPLERS.items():
        params = list(inspect.signature(fn).parameters.values())
        assert [p.name for p in params[:4]] == ["denoiser", "x", "ts", "schedule"], name
        assert all(p.kind is p.KEYWORD_ONLY for p in params[4:]), name
        assert {"post_step", "callback"} <= {p.name for p in params[4:]}, name
        assert fn.__doc__ and fn.__doc__.strip().splitlines()[0], name
