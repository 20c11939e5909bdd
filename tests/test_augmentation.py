"""State-perturbation augmentation: identity when off, exact refit of simple motion, frame change undone."""
from __future__ import annotations

import math

import torch

from rapid_planner.training.augmentation import StatePerturbationConfig, perturb_state, refit_ego_future

B, F, P = 6, 80, 3


def _batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, F + 1) * 0.1
    speed = 5.0 + 3.0 * torch.rand(B, 1, generator=g)
    curv = 0.02 * (torch.rand(B, 1, generator=g) - 0.5)
    heading = speed * t * curv
    ego = torch.stack([torch.cumsum(speed * 0.1 * torch.cos(heading), 1),
                       torch.cumsum(speed * 0.1 * torch.sin(heading), 1), torch.cos(heading), torch.sin(heading)], -1)
    neighbours = torch.randn(B, P - 1, F, 4, generator=g) * 10
    valid = torch.ones(B, P, F, dtype=torch.bool)
    valid[:, 2, 40:] = False
    neighbours[:, 1, 40:] = 0
    future = torch.cat([ego[:, None], neighbours], 1)
    agents = torch.randn(B, 4, 21, 11, generator=g)
    agents[:, 3] = 0  # an empty slot
    lanes = torch.randn(B, 5, 20, 12, generator=g) * 20
    lanes[:, 4] = 0
    dyn = torch.cat([speed, torch.zeros(B, 1), 0.1 * torch.randn(B, 2, generator=g), torch.zeros(B, 1),
                     speed * curv], -1)
    return {"ego_current_state": torch.tensor([0.0, 0, 1, 0, 0, 0, 0, 0, 0, 0]).repeat(B, 1),
            "neighbor_agents_past": agents, "static_objects": torch.randn(B, 2, 10, generator=g),
            "lanes": lanes, "route_lanes": lanes[:, :2].clone(), "ego_dynamics": dyn, "future": future,
            "future_valid": valid}


def test_probability_zero_is_the_identity():
    batch = _batch()
    out = perturb_state(batch, StatePerturbationConfig(probability=0.0))
    assert not out["augmented"].any()
    for key, value in batch.items():
        assert torch.equal(out[key], value), key


def test_slow_samples_are_never_perturbed():
    batch = _batch()
    batch["ego_dynamics"][:, 0] = 1.9
    assert not perturb_state(batch, StatePerturbationConfig(probability=1.0))["augmented"].any()


def test_refit_of_constant_speed_straight_motion_is_exact():
    v = 7.0
    t = torch.arange(1, F + 1, dtype=torch.float64) * 0.1
    future = torch.stack([v * t, torch.zeros_like(t), torch.zeros_like(t)], -1)[None]
    state = torch.tensor([[0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    refit = refit_ego_future(future, state, StatePerturbationConfig())
    torch.testing.assert_close(refit, future, atol=1e-9, rtol=0)


def test_refit_starts_at_the_perturbed_state_and_rejoins_the_expert():
    cfg = StatePerturbationConfig()
    batch = _batch(1)
    ego = batch["future"][:, 0].double()
    future = torch.cat([ego[..., :2], torch.atan2(ego[..., 3], ego[..., 2])[..., None]], -1)
    state = torch.zeros(B, 9, dtype=torch.float64)
    state[:, 1] = 0.6  # 0.6 m to the left
    state[:, 3] = batch["ego_dynamics"][:, 0].double()
    refit = refit_ego_future(future, state, cfg)
    assert torch.equal(refit[:, 20:], future[:, 20:])
    # first step: about one step of travel from the perturbed position; the lateral offset shrinks towards step 21
    step = torch.linalg.vector_norm(refit[:, 0, :2] - state[:, :2], dim=-1)
    torch.testing.assert_close(step, state[:, 3] * 0.1, atol=0.05, rtol=0.05)
    lateral = (refit[:, :20, 1] - future[:, :20, 1]).abs()
    assert torch.all(lateral[:, -1] < lateral[:, 0]) and torch.all(lateral[:, 0] < 0.6)
    speeds = torch.linalg.vector_norm(torch.diff(refit[:, :21, :2], dim=1), dim=-1) / 0.1
    assert torch.all((speeds - state[:, 3:4]).abs() < 1.0)  # no jumps


def _to_old_frame(xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Points in the perturbed frame (pose = x, y, heading in the old frame) back to the old frame."""
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    shape = (-1,) + (1,) * (xy.dim() - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y + pose[:, 0].reshape(shape), s * x + c * y + pose[:, 1].reshape(shape)], -1)


def test_perturbed_samples_move_into_the_perturbed_frame():
    batch = _batch(2)
    out = perturb_state(batch, StatePerturbationConfig(probability=1.0), torch.Generator().manual_seed(3))
    assert out["augmented"].all()
    pose = out["perturbation"][:, :3]
    assert pose[:, 1].abs().max() <= 0.75 and pose[:, 2].abs().max() <= 0.35 and pose[:, 1].abs().max() > 0
    # the scene is the same scene seen from the perturbed pose
    lanes_back = _to_old_frame(out["lanes"][:, :4, :, :2], pose)
    torch.testing.assert_close(lanes_back, batch["lanes"][:, :4, :, :2], atol=1e-4, rtol=0)
    agents_back = _to_old_frame(out["neighbor_agents_past"][:, :3, :, :2], pose)
    torch.testing.assert_close(agents_back, batch["neighbor_agents_past"][:, :3, :, :2], atol=1e-4, rtol=0)
    heading_back = torch.atan2(out["lanes"][:, :4, :, 3], out["lanes"][:, :4, :, 2]) + pose[:, 2, None, None]
    heading_old = torch.atan2(batch["lanes"][:, :4, :, 3], batch["lanes"][:, :4, :, 2])
    torch.testing.assert_close(torch.remainder(heading_back - heading_old + math.pi, 2 * math.pi) - math.pi,
                               torch.zeros_like(heading_old), atol=1e-4, rtol=0)
    # padding and unobserved steps stay exactly zero; traffic-light one-hots are untouched
    assert torch.all(out["lanes"][:, 4] == 0) and torch.all(out["neighbor_agents_past"][:, 3] == 0)
    assert torch.all(out["future"][:, 2, 40:] == 0)
    assert torch.equal(out["lanes"][..., 8:], batch["lanes"][..., 8:])
    # the ego future after the refit window is the expert's, seen from the perturbed pose
    ego_back = _to_old_frame(out["future"][:, 0, 20:, :2], pose)
    torch.testing.assert_close(ego_back, batch["future"][:, 0, 20:, :2], atol=1e-4, rtol=0)
    # unit headings, and the inputs the planner reads stay those of an ego at the origin
    torch.testing.assert_close(torch.linalg.vector_norm(out["future"][:, 0, :, 2:], dim=-1), torch.ones(B, F))
    assert torch.equal(out["ego_current_state"], batch["ego_current_state"])
