"""Observation / state normalisers: official semantics, exact against the fixture, round trips and bad input."""
from __future__ import annotations

import json

import pytest
import torch

from conftest import DP_FIXTURES, require_path
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer, normalizers_from_args


def load(name):
    folder = require_path(DP_FIXTURES / name)
    return json.loads((folder / "args.json").read_text()), torch.load(folder / "reference.pt", weights_only=True)


@pytest.mark.parametrize("name", ["tiny", "default"])
def test_raw_to_normalized_is_exact(name):
    args, ref = load(name)
    obs, _ = normalizers_from_args(args, ref["config"]["predicted_neighbor_num"])
    for sfx in ("", "_edge"):
        raw, expected = ref["inputs_raw" + sfx], ref["inputs_normalized" + sfx]
        out = obs.normalize(raw)
        assert set(out) == set(expected)
        for k, v in expected.items():
            assert out[k].dtype == v.dtype, k
            assert torch.equal(out[k], v), k


@pytest.mark.parametrize("name", ["tiny", "default"])
def test_state_inverse_gives_fixture_prediction(name):
    args, ref = load(name)
    _, state = normalizers_from_args(args)
    out = ref["outputs"]
    assert torch.equal(state.inverse(out["sampling_x0_normalized"])[:, :, 1:], out["prediction"])
    x = out["sampling_x0_normalized"]
    assert torch.allclose(state.normalize(state.inverse(x)), x, atol=1e-6)


def test_zero_rows_stay_zero_and_others_are_affine():
    obs = ObservationNormalizer.default()
    lanes = torch.zeros(2, 3, 20, 12)
    lanes[0, 0, :5, 0] = 4.0  # rows with some zero entries are still normalised
    lanes[1, 2] = torch.randn(20, 12)
    ego = torch.tensor([[0.0, 0, 1, 0, 0, 0, 0, 0, 0, 0], [0.0] * 10])
    out = obs.normalize({"lanes": lanes, "ego_current_state": ego})
    zero_rows = ~(lanes != 0).any(-1)
    assert torch.count_nonzero(out["lanes"][zero_rows]) == 0
    assert torch.allclose(out["lanes"][0, 0, :5, 0], torch.full((5,), (4.0 - 10.0) / 20.0))
    assert torch.allclose(out["lanes"][0, 0, :5, 1], torch.zeros(5))
    assert torch.equal(out["ego_current_state"][0, :4], torch.tensor([-0.5, 0.0, 1.0, 0.0]))
    assert torch.count_nonzero(out["ego_current_state"][1]) == 0
    back = obs.inverse(out)
    assert torch.allclose(back["lanes"], lanes, atol=1e-6)
    assert torch.equal(back["ego_current_state"], ego)


def test_inputs_not_mutated_unknown_keys_pass_through_and_dtype_follows():
    obs = ObservationNormalizer.default()
    raw = {"static_objects": torch.randn(1, 5, 10, dtype=torch.float64),
           "lanes_has_speed_limit": torch.ones(1, 70, 1, dtype=torch.bool), "extra": torch.arange(3)}
    copy = {k: v.clone() for k, v in raw.items()}
    out = obs.normalize(raw)
    for k in raw:
        assert torch.equal(raw[k], copy[k])
    assert out["static_objects"].dtype == torch.float64
    assert out["lanes_has_speed_limit"] is raw["lanes_has_speed_limit"] and out["extra"] is raw["extra"]


def test_dict_round_trip_and_defaults_equal_fixture_args():
    args, _ = load("default")
    obs, state = normalizers_from_args(args, 10)
    assert ObservationNormalizer.from_dict(obs.to_dict()) == obs
    assert StateNormalizer.from_dict(state.to_dict()) == state
    assert obs == ObservationNormalizer.default()
    assert state == StateNormalizer.default(10)
    assert json.loads(json.dumps(obs.to_dict())) == obs.to_dict()


def test_bad_statistics_and_shapes_are_clear_errors():
    with pytest.raises(ValueError, match="std contains zeros"):
        ObservationNormalizer({"lanes": {"mean": [0.0], "std": [0.0]}})
    with pytest.raises(ValueError, match="NaN"):
        ObservationNormalizer({"lanes": {"mean": [float("nan")], "std": [1.0]}})
    with pytest.raises(ValueError, match="exactly 'mean' and 'std'"):
        ObservationNormalizer({"lanes": {"mean": [0.0]}})
    with pytest.raises(ValueError, match="last axis 5"):
        ObservationNormalizer.default().normalize({"lanes": torch.ones(1, 2, 3, 5)})
    with pytest.raises(ValueError, match="11 agent slots"):
        StateNormalizer.default(10).inverse(torch.zeros(1, 4, 80, 4))
    args, _ = load("tiny")
    with pytest.raises(ValueError, match="predicted_neighbor_num"):
        normalizers_from_args(args, 10)
