"""Structured plan perturbations (`geometry.plan_perturbations`): each changes a plan in the one way its name says."""
from __future__ import annotations

import numpy as np
import pytest

from rapid_planner.geometry.plan_perturbations import (PERTURBATIONS, arc_lengths, braked, lateral_offset,
                                                        speed_scaled, structured_perturbations)

DT = 0.1


def _curve(speed=10.0, curvature=0.02, n=80):
    """A constant-speed arc from the origin, heading 0 at t = 0."""
    s = speed * DT * np.arange(1, n + 1)
    psi = curvature * s
    x = np.sin(psi) / curvature
    y = (1 - np.cos(psi)) / curvature
    return np.stack([x, y, psi], -1)


def test_lateral_offset_shifts_along_the_normal_after_the_ramp():
    plan = _curve()
    out = lateral_offset(plan, 1.5)
    d = out[:, :2] - plan[:, :2]
    normal = np.stack([-np.sin(plan[:, 2]), np.cos(plan[:, 2])], -1)
    np.testing.assert_allclose((d * normal).sum(-1)[30:], 1.5, atol=1e-9)  # reached after 3 s
    assert abs((d * normal).sum(-1)[0]) < 0.01  # starts at the ego
    np.testing.assert_allclose(out[40:, 2], plan[40:, 2], atol=0.01)  # a parallel path keeps its heading


def test_speed_scaling_scales_arc_length_on_the_same_path():
    plan = _curve()
    for c in (0.5, 1.2):
        out = speed_scaled(plan, c)
        np.testing.assert_allclose(arc_lengths(out), c * arc_lengths(plan), rtol=1e-3)
    # slower: every pose lies on the original path (distance to the nearest original pose < one step)
    slow = speed_scaled(plan, 0.5)
    dist = np.min(np.linalg.norm(slow[:, None, :2] - plan[None, :, :2], axis=-1), axis=1)
    assert dist.max() < 10.0 * DT


def test_stop_and_late_brake_come_to_rest():
    plan = _curve(speed=12.0)
    stop = braked(plan, 0.0, 3.0)
    s = arc_lengths(stop)
    v = np.diff(np.concatenate([[0.0], s])) / DT
    assert v[0] == pytest.approx(12.0 - 0.5 * 3.0 * DT, abs=0.2) and v[-1] == pytest.approx(0.0, abs=1e-6)
    assert s[-1] == pytest.approx(12.0 ** 2 / (2 * 3.0), rel=0.02)
    late = braked(plan, 2.0, 6.0)
    np.testing.assert_allclose(late[:20], plan[:20], atol=1e-6)  # unchanged before the brake
    assert arc_lengths(late)[-1] == pytest.approx(arc_lengths(plan)[19] + 12.0 ** 2 / 12.0, rel=0.02)


def test_every_perturbation_of_a_standing_plan_is_finite():
    plans, names = structured_perturbations(np.zeros((80, 3)))
    assert names == list(PERTURBATIONS) and plans.shape == (len(PERTURBATIONS), 80, 3)
    assert np.isfinite(plans).all()
    plans, _ = structured_perturbations(_curve())
    assert len({tuple(p[-1, :2].round(3)) for p in plans}) == len(PERTURBATIONS)  # all different
