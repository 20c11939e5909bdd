"""Samplers for x0-parameterised denoisers on the VP schedule, all with one signature (k-diffusion style):

    sample_<name>(denoiser, x, ts, schedule, *, post_step=None, callback=None, **opts) -> x

- `denoiser(x, t) -> x0 prediction`, t a tensor [B] (x.shape[0]) in x's dtype;
- `x` the start sample at time ts[0];
- `ts` a 1-D strictly decreasing tensor of times (from `time_grid`); its coefficients are computed once, in float64,
  on ts's device, and nothing in the loop waits on the host;
- `post_step(x) -> x` a projection applied after every step (e.g. the teacher's current-state reset);
- `callback(info)` called once per denoiser call with {"i", "t" (the call's time), "t_next", "x", "denoised"}; "x" is
  the sample after the step (for consistency sampling: the input the student read), "denoised" the call's output.
"""
from __future__ import annotations

from typing import Callable, Dict, List, Optional

import torch
from torch import Tensor

from rapid_planner.diffusion.schedule import VPSchedule

Denoiser = Callable[[Tensor, Tensor], Tensor]
PostStep = Optional[Callable[[Tensor], Tensor]]
Callback = Optional[Callable[[Dict[str, object]], None]]

LOWER_ORDER_FINAL_BELOW = 10
"""As in the official DPM-Solver, `lower_order_final` only lowers the last step's order when there are < 10 steps."""


def check_time_grid(ts: Tensor) -> None:
    """Raise a clear error unless ts is a 1-D tensor of >= 2 strictly decreasing, positive times."""
    if not isinstance(ts, Tensor) or ts.ndim != 1 or ts.numel() < 2:
        raise ValueError(f"ts must be a 1-D tensor of at least 2 times, got {getattr(ts, 'shape', type(ts))}")
    if not bool(((ts[1:] - ts[:-1]) < 0).all() & (ts[-1] > 0)):  # one host sync, before the loop
        raise ValueError(f"ts must be strictly decreasing and positive, got {ts.tolist()}")


def _model_time(t: Tensor, x: Tensor) -> Tensor:
    return t.to(x.dtype).expand(x.shape[0])


def _ode_steps(denoiser: Denoiser, x: Tensor, ts: Tensor, step: Callable[[int, Tensor, Tensor], Tensor],
               post_step: PostStep, callback: Callback, denoise_to_zero: bool) -> Tensor:
    """The loop the ODE samplers share: for i < N, d_i = denoiser(x_i, t_i), x_{i+1} = step(i, x_i, d_i), then
    `post_step` and `callback`; with `denoise_to_zero`, one more call at ts[N], whose x0 prediction is returned."""
    n = ts.numel() - 1
    t_model = ts.to(x.dtype)
    for i in range(n):
        d = denoiser(x, _model_time(t_model[i], x))
        x = step(i, x, d)
        if post_step is not None:
            x = post_step(x)
        if callback is not None:
            callback({"i": i, "t": ts[i], "t_next": ts[i + 1], "x": x, "denoised": d})
    if denoise_to_zero:
        x = denoiser(x, _model_time(t_model[n], x))
        if post_step is not None:
            x = post_step(x)
        if callback is not None:
            callback({"i": n, "t": ts[n], "t_next": torch.zeros_like(ts[n]), "x": x, "denoised": x})
    return x


def sample_dpmpp_multistep(
    denoiser: Denoiser,
    x: Tensor,
    ts: Tensor,
    schedule: VPSchedule,
    *,
    post_step: PostStep = None,
    callback: Callback = None,
    order: int = 2,
    lower_order_final: bool = True,
    denoise_to_zero: bool = False,
) -> Tensor:
    """DPM-Solver++ multistep (Lu et al. 2022, Alg. 2 "DPM-Solver++(2M)"; order 1 is DDIM), data prediction.

    With N = len(ts) - 1 steps, the denoiser runs at ts[0..N-1] (the step to ts[N] reuses earlier evaluations) and,
    with `denoise_to_zero`, once more at ts[N], whose x0 prediction is returned: N (+1) calls. Step i from t_i to
    t_{i+1}, h_i = λ_{i+1} - λ_i, d_i = denoiser(x_i, t_i):

        order 1:  x_{i+1} = (σ_{i+1}/σ_i) x_i - α_{i+1} (e^{-h_i} - 1) d_i                       (Eq. (5))
        order 2:  same with d_i replaced by d_i + (d_i - d_{i-1}) / (2 r_i),  r_i = h_{i-1}/h_i     (Alg. 2)

    The first step is first order (no history yet); with `lower_order_final` and N < 10 the last one is too.
    """
    if order not in (1, 2):
        raise ValueError(f"sample_dpmpp_multistep supports order 1 or 2, got {order}")
    check_time_grid(ts)
    n = ts.numel() - 1
    t64 = ts.to(torch.float64)
    lam, alpha, sigma = schedule.lambda_(t64), schedule.alpha(t64), schedule.sigma(t64)
    h = lam[1:] - lam[:-1]
    c_x = (sigma[1:] / sigma[:-1]).to(x.dtype)  # [N] weight of x_i
    c_d = (-alpha[1:] * torch.expm1(-h)).to(x.dtype)  # [N] weight of the (extrapolated) x0 prediction
    w = torch.zeros_like(h)
    w[1:] = h[1:] / (2.0 * h[:-1])  # 1 / (2 r_i)
    w = w.to(x.dtype)
    first_order = [i == 0 or order == 1 or (lower_order_final and n < LOWER_ORDER_FINAL_BELOW and i == n - 1)
                   for i in range(n)]
    d_prev: List[Tensor] = []  # d_{i-1}

    def step(i: int, x: Tensor, d: Tensor) -> Tensor:
        d_eff = d if first_order[i] else d + w[i] * (d - d_prev[0])
        d_prev[:] = [d]
        return c_x[i] * x + c_d[i] * d_eff

    return _ode_steps(denoiser, x, ts, step, post_step, callback, denoise_to_zero)


def sample_ddim(
    denoiser: Denoiser,
    x: Tensor,
    ts: Tensor,
    schedule: VPSchedule,
    *,
    post_step: PostStep = None,
    callback: Callback = None,
    denoise_to_zero: bool = False,
) -> Tensor:
    """DDIM, deterministic (Song et al. 2021, Eq. (12), η = 0): x_{i+1} = α_{i+1} d_i + σ_{i+1} (x_i - α_i d_i)/σ_i."""
    check_time_grid(ts)
    t64 = ts.to(torch.float64)
    alpha, sigma = schedule.alpha(t64).to(x.dtype), schedule.sigma(t64).to(x.dtype)

    def step(i: int, x: Tensor, d: Tensor) -> Tensor:
        eps = (x - alpha[i] * d) / sigma[i]
        return alpha[i + 1] * d + sigma[i + 1] * eps

    return _ode_steps(denoiser, x, ts, step, post_step, callback, denoise_to_zero)


def sample_consistency(
    denoiser: Denoiser,
    x: Tensor,
    ts: Tensor,
    schedule: VPSchedule,
    *,
    post_step: PostStep = None,
    callback: Callback = None,
    generator: Optional[torch.Generator] = None,
    noise_sampler: Optional[Callable[[Tensor], Tensor]] = None,
    clip: Optional[float] = None,
    skip: Optional[Callable[[Tensor], Tensor]] = None,
) -> Tensor:
    """Multistep consistency sampling (Song et al. 2023, Alg. 1; RAPiD Alg. 2): readout at ts[0], re-noise, readout.

    `denoiser` is the student f(x, t) -> x0. x0 = f(x, ts[0]); then for each interior node t = ts[1..N-1]:
    x = α_t x0 + σ_t z with fresh z ~ N(0, I) (from `noise_sampler(x0)` or `generator`), x0 = f(x, t). ts[N] is the
    floor of the grid and is never evaluated, so NFE = len(ts) - 1. `post_step` is applied to every readout,
    `clip` (if given) clamps the final readout to [-clip, clip].

    `skip(t)` (optional) is the weight s(t) of the sample in the student's output, f = s(t) x_t + (network term). The
    skip path then copies s(t) σ_t z of the re-noise into the readout, noise the network must cancel; with `skip`
    given, that known copy is subtracted: x0 = f(x, t) - s(t) σ_t z (see `DeployConfig.skip_noise`).
    """
    check_time_grid(ts)
    n = ts.numel() - 1
    t64 = ts.to(torch.float64)
    alpha, sigma = schedule.alpha(t64).to(x.dtype), schedule.sigma(t64).to(x.dtype)
    copied = None if skip is None else (skip(t64) * schedule.sigma(t64)).to(x.dtype)  # s(t_i) σ_i, once, float64
    t_model = ts.to(x.dtype)
    x0 = x
    for i in range(n):
        if i > 0:
            z = noise_sampler(x0) if noise_sampler is not None else torch.randn(
                x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
            x = alpha[i] * x0 + sigma[i] * z
        x0 = denoiser(x, _model_time(t_model[i], x))
        if copied is not None and i > 0:
            x0 = x0 - copied[i] * z
        if post_step is not None:
            x0 = post_step(x0)
        if callback is not None:
            callback({"i": i, "t": ts[i], "t_next": ts[i + 1], "x": x, "denoised": x0})
    if clip is not None:
        x0 = x0.clamp(-clip, clip)
    return x0


SAMPLERS: Dict[str, Callable[..., Tensor]] = {
    "dpmpp_multistep": sample_dpmpp_multistep,
    "ddim": sample_ddim,
    "consistency": sample_consistency,
}
"""Every sampler by name; all share the signature of this module's docstring."""
