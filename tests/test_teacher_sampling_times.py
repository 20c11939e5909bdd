"""The official teacher sampling procedure: x_T layout, the 11 denoiser-call times and the current-state reset,
checked against the DiffusionPlanner fixture (the real-network comparison is tests/test_teacher_sampling_fixture.py)."""
from __future__ import annotations

import pytest
import torch

from conftest import DP_FIXTURES, require_path
from rapid_planner.diffusion import VPSchedule, sample_teacher_x0, teacher_x_T, time_grid
from rapid_planner.diffusion.teacher_sampling import official_logsnr_grid


def _reference(name):
    return torch.load(require_path(DP_FIXTURES / name / "reference.pt"), weights_only=True)


class Recorder:
    """A stand-in denoiser (any smooth map) that records the time and input of every call."""

    def __init__(self):
        self.t, self.x = [], []

    def __call__(self, x, t):
        assert t.shape == (x.shape[0],) and t.dtype == x.dtype and x.ndim == 3
        self.t.append(t.clone())
        self.x.append(x.clone())
        return 0.8 * torch.tanh(x) + 0.1 * t[:, None, None]


CASES = [("default", "outputs"), ("default", "outputs_edge"), ("tiny", "outputs")]


@pytest.mark.parametrize("name,which", CASES)
def test_x_T_matches_fixture_exactly(name, which):
    out = _reference(name)[which]
    x_T = teacher_x_T(out["current_states"], out["sampling_noise_randn"])
    assert x_T.shape == out["sampling_xT"].shape
    assert torch.equal(x_T, out["sampling_xT"])


@pytest.mark.parametrize("name,which", CASES)
def test_denoiser_calls_at_fixture_times(name, which):
    ref = _reference(name)
    out = ref[which]
    cs, noise = out["current_states"], out["sampling_noise_randn"]
    rec, infos = Recorder(), []
    x0 = sample_teacher_x0(rec, cs, noise, callback=infos.append)
    nfe_t = out["nfe_t"].double()
    assert len(rec.t) == int(out["nfe"]) == nfe_t.numel() == 11
    for t, t_ref in zip(rec.t, nfe_t):
        assert (t.double() - t_ref).abs().max().item() <= 1e-6
    assert (torch.stack([i["t"] for i in infos]).double() - nfe_t).abs().max().item() <= 1e-6
    # the exact log-SNR grid differs from the official float32 one by > 1e-6: the official grid is reproduced
    assert (time_grid(VPSchedule(), 10, 1.0, 1e-3) - nfe_t).abs().max().item() > 1e-6
    assert (official_logsnr_grid(VPSchedule(), 10, 1.0, 1e-3) - ref["dpm_solver_timesteps"].double())[:-1] \
        .abs().max().item() <= 1e-6
    assert torch.equal(rec.x[0], out["sampling_xT"])  # the first call reads x_T itself
    B, P, F = noise.shape[:3]
    assert x0.shape == (B, P, F + 1, 4) and x0.dtype == torch.float32
    # the current-state slot is reset after every step: every later call and the output carry the current states
    for x in rec.x[1:] + [x0]:
        assert torch.equal(x.reshape(B, P, F + 1, 4)[:, :, 0], cs)


def test_steps_order_spacing_are_honoured():
    ref = _reference("tiny")["outputs"]
    cs, noise = ref["current_states"], ref["sampling_noise_randn"]
    s = VPSchedule()
    for steps, spacing in [(4, "uniform"), (6, "quadratic"), (5, "logSNR")]:
        rec = Recorder()
        sample_teacher_x0(rec, cs, noise, steps=steps, spacing=spacing, t_end=2e-3)
        ts = torch.stack([t[0] for t in rec.t]).double()
        assert len(rec.t) == steps + 1 and ts[0].item() == 1.0 and abs(ts[-1].item() - 2e-3) < 1e-9
        if spacing != "logSNR":
            torch.testing.assert_close(ts, time_grid(s, steps, 1.0, 2e-3, spacing).float().double())
    rec1, rec2 = Recorder(), Recorder()
    a = sample_teacher_x0(rec1, cs, noise, order=1)
    b = sample_teacher_x0(rec2, cs, noise, order=2)
    assert len(rec1.t) == len(rec2.t) == 11 and not torch.equal(a, b)


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="current_states"):
        sample_teacher_x0(Recorder(), torch.zeros(2, 3, 5), torch.zeros(2, 3, 80, 4))
    with pytest.raises(ValueError, match="noise"):
        sample_teacher_x0(Recorder(), torch.zeros(2, 3, 4), torch.zeros(2, 4, 80, 4))
