"""Full official sampling through the Teacher API against the fixture: 11 DiT calls at the official times, x0,
the de-normalised prediction and the ego plan, for the batch and the edge batch (no neighbours / static / route)."""
from __future__ import annotations

import pytest
import torch

from conftest import DP_FIXTURES, require_path
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.config import PRESETS, DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
from rapid_planner.teacher import Teacher

pytest.importorskip("rapid_planner.diffusion.teacher_sampling", reason="the diffusion package is not there yet")


@pytest.fixture(scope="module", params=["tiny", "default"])
def case(request):
    ref = torch.load(require_path(DP_FIXTURES / request.param / "reference.pt"), weights_only=True)
    config = PRESETS[request.param]()
    model = DiffusionPlanner(config)
    model.load_state_dict(ref["state_dict"], strict=True)
    teacher = Teacher(model, ObservationNormalizer.default(), StateNormalizer.default(config.predicted_neighbor_num))
    return teacher, ref


@pytest.mark.parametrize("suffix", ["", "_edge"])
def test_full_sampling_matches_fixture(case, suffix):
    teacher, ref = case
    out, raw = ref["outputs" + suffix], ref["inputs_raw" + suffix]
    calls = []
    result = teacher.sample(teacher.normalize(raw), noise=out["sampling_noise_randn"],
                            callback=lambda info: calls.append(info["t"].reshape(-1)[0].item()))
    assert len(calls) == out["nfe"] == 11
    assert (torch.tensor(calls) - out["nfe_t"]).abs().max() <= 1e-6
    assert (result["x0"] - out["sampling_x0_normalized"]).abs().max() <= 2e-5
    assert (result["prediction"] - out["prediction"]).abs().max() <= 5e-4
    plan = teacher.plan(raw, noise=out["sampling_noise_randn"])
    assert plan.shape == (raw["ego_current_state"].shape[0], 80, 3)
    assert (plan[0] - out["planner_xyh_b0"]).abs().max() <= 5e-4


def test_seeded_generator_draws_the_official_noise(case):
    """The fixture's x_T noise is the first randn after manual_seed(7), as the official planner draws it."""
    teacher, ref = case
    out = ref["outputs"]
    noise = teacher.noise(out["sampling_noise_randn"].shape[0], torch.Generator().manual_seed(7))
    assert torch.equal(noise, out["sampling_noise_randn"])
    result = teacher.sample(teacher.normalize(ref["inputs_raw"]), generator=torch.Generator().manual_seed(7))
    assert (result["prediction"] - out["prediction"]).abs().max() <= 5e-4


def test_untrained_teacher_samples_the_current_state_and_zero_future():
    """An untrained DiT predicts x0 = 0, so sampling returns the current states in slot 0 and zeros after it."""
    teacher = Teacher.untrained(DiffusionPlannerConfig.tiny(), seed=0)
    c = teacher.config
    raw = {
        "ego_current_state": torch.tensor([[0.0, 0, 1, 0, 3, 0, 0, 0, 0, 0]]),
        "neighbor_agents_past": torch.randn(1, c.agent_num, c.time_len, 11),
        "static_objects": torch.zeros(1, c.static_objects_num, 10),
        "lanes": torch.randn(1, c.lane_num, c.lane_len, 12),
        "lanes_speed_limit": torch.full((1, c.lane_num, 1), 10.0),
        "lanes_has_speed_limit": torch.ones(1, c.lane_num, 1, dtype=torch.bool),
        "route_lanes": torch.randn(1, c.route_num, c.lane_len, 12),
    }
    inputs = teacher.normalize(raw)
    result = teacher.sample(inputs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(result["x0"][:, :, 0], result["encoded"]["current_states"])
    assert torch.count_nonzero(result["x0"][:, :, 1:]) == 0
    assert torch.allclose(result["prediction"][0, 0, :, :2], torch.tensor([10.0, 0.0]).expand(80, 2))


def test_bad_inputs_are_clear_errors():
    teacher = Teacher.untrained(DiffusionPlannerConfig.tiny(), seed=0)
    ref = torch.load(require_path(DP_FIXTURES / "tiny" / "reference.pt"), weights_only=True)
    raw = dict(ref["inputs_raw"])
    with pytest.raises(ValueError, match="missing input 'lanes'"):
        teacher.normalize({k: v for k, v in raw.items() if k != "lanes"})
    with pytest.raises(ValueError, match=r"'neighbor_agents_past' has shape \(2, 5, 21, 11\), expected \[B, 6, 21, 11\]"):
        teacher.normalize({**raw, "neighbor_agents_past": raw["neighbor_agents_past"][:, :5]})
    bad = raw["static_objects"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="'static_objects' contains NaN"):
        teacher.normalize({**raw, "static_objects": bad})
