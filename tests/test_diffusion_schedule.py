"""The VP schedule's identities and inverses, the time grids and the DDIM step."""
from __future__ import annotations

import pytest
import torch

from rapid_planner.diffusion import VPSchedule, ddim_step, eps_from_x0, time_grid, x0_from_eps

F64 = torch.float64
S = VPSchedule()


def _times(n=200, lo=1e-4, hi=1.0):
    return torch.linspace(lo, hi, n, dtype=F64)


def test_log_alpha_is_the_integral_of_half_beta():
    t = _times()
    # d/dt log α_t = -½ β(t), β(t) = β0 + t (β1 - β0), and log α_0 = 0.
    t.requires_grad_(True)
    (grad,) = torch.autograd.grad(S.log_alpha(t).sum(), t)
    beta = S.beta_0 + t.detach() * (S.beta_1 - S.beta_0)
    torch.testing.assert_close(grad, -0.5 * beta, rtol=1e-12, atol=1e-12)
    assert S.log_alpha(0.0).item() == 0.0


def test_alpha_sigma_variance_preserving():
    t = _times()
    torch.testing.assert_close(S.alpha(t) ** 2 + S.sigma(t) ** 2, torch.ones_like(t), rtol=0, atol=1e-14)
    torch.testing.assert_close(S.log_sigma(t), torch.log(S.sigma(t)), rtol=1e-12, atol=1e-12)


def test_log_snr_is_twice_lambda_and_strictly_decreasing():
    t = _times()
    lam, log_snr = S.lambda_(t), S.log_snr(t)
    torch.testing.assert_close(log_snr, 2 * lam, rtol=0, atol=0)
    torch.testing.assert_close(log_snr, torch.log(S.alpha(t) ** 2 / S.sigma(t) ** 2), rtol=1e-10, atol=1e-10)
    assert bool((log_snr[1:] < log_snr[:-1]).all())


def test_inverses_round_trip():
    t = _times(lo=1e-5)
    torch.testing.assert_close(S.t_from_lambda(S.lambda_(t)), t, rtol=1e-10, atol=0)
    torch.testing.assert_close(S.t_from_log_snr(S.log_snr(t)), t, rtol=1e-10, atol=0)
    torch.testing.assert_close(S.t_from_log_alpha(S.log_alpha(t)), t, rtol=1e-12, atol=0)


def test_small_t_is_accurate_in_float32():
    t = torch.tensor([1e-5, 1e-4, 1e-3], dtype=F64)
    for fn in (S.sigma, S.lambda_):
        torch.testing.assert_close(fn(t.float()).double(), fn(t), rtol=2e-6, atol=0)


def test_broadcasting_dtype_and_numbers():
    t = torch.rand(3, 1, dtype=torch.float32)
    assert S.sigma(t).shape == (3, 1) and S.sigma(t).dtype == torch.float32
    assert S.alpha(0.5).dtype == F64
    x0 = torch.randn(3, 5, 2)
    noise = torch.randn(3, 5, 2)
    tb = torch.tensor([0.1, 0.5, 0.9])
    xt = S.add_noise(x0, noise, tb)
    for b in range(3):
        torch.testing.assert_close(xt[b], S.alpha(tb[b]) * x0[b] + S.sigma(tb[b]) * noise[b])


def test_bad_schedule_is_refused():
    with pytest.raises(ValueError, match="beta_0"):
        VPSchedule(beta_0=20.0, beta_1=0.1)


@pytest.mark.parametrize("spacing", ["logSNR", "uniform", "quadratic"])
def test_time_grid_endpoints_and_monotone(spacing):
    ts = time_grid(S, 20, 0.98, 1e-3, spacing)
    assert ts.shape == (21,) and ts.dtype == F64
    assert ts[0].item() == 0.98 and ts[-1].item() == 1e-3
    assert bool((ts[1:] < ts[:-1]).all())
    log_snr = S.log_snr(ts)
    assert bool((log_snr[1:] > log_snr[:-1]).all())  # strictly monotone in log-SNR


def test_time_grid_spacings_are_what_they_say():
    d_lam = torch.diff(S.log_snr(time_grid(S, 10, 1.0, 1e-3, "logSNR")))
    torch.testing.assert_close(d_lam, d_lam.mean().expand(10), rtol=1e-9, atol=0)
    d_t = torch.diff(time_grid(S, 10, 1.0, 1e-3, "uniform"))
    torch.testing.assert_close(d_t, d_t.mean().expand(10), rtol=1e-9, atol=0)
    d_sqrt = torch.diff(time_grid(S, 10, 1.0, 1e-3, "quadratic").sqrt())
    torch.testing.assert_close(d_sqrt, d_sqrt.mean().expand(10), rtol=1e-9, atol=0)


@pytest.mark.parametrize("kwargs", [dict(num_steps=0), dict(t_start=1e-3, t_end=0.5), dict(t_end=0.0),
                                    dict(t_start=1.5), dict(spacing="karras")])
def test_time_grid_bad_arguments(kwargs):
    args = dict(num_steps=4, t_start=1.0, t_end=1e-3, spacing="logSNR") | kwargs
    with pytest.raises(ValueError):
        time_grid(S, **args)


@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (torch.float32, 2e-6)])
def test_ddim_step_with_true_noise_is_exact(dtype, tol):
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(6, 11, 8, generator=g).to(dtype)
    eps = torch.randn(6, 11, 8, generator=g).to(dtype)
    t = torch.rand(6, generator=g, dtype=F64) * 0.9 + 0.05  # one time per sample
    t_next = t * torch.rand(6, generator=g, dtype=F64)
    x_t = S.add_noise(x0, eps, t)
    torch.testing.assert_close(eps_from_x0(x_t, x0, t, S), eps, rtol=0, atol=tol * 10)
    torch.testing.assert_close(x0_from_eps(x_t, eps, t, S), x0, rtol=0, atol=tol * 100)
    torch.testing.assert_close(ddim_step(x_t, x0, t, t_next, S), S.add_noise(x0, eps, t_next), rtol=0, atol=tol)
    # scalar times too
    x_s = S.add_noise(x0, eps, 0.7)
    torch.testing.assert_close(ddim_step(x_s, x0, 0.7, 0.2, S), S.add_noise(x0, eps, 0.2), rtol=0, atol=tol)
