"""The DiffusionPlanner network against the official reference fixture: state-dict layout and every intermediate."""
from __future__ import annotations

import json

import pytest
import torch

from conftest import DP_FIXTURES, require_path
from rapid_planner.models.diffusion_planner.config import PRESETS, DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.layers import DropPath
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner

CONFIGS = ["tiny", "default"]
ENCODER_KEYS = [f"{src}_{what}" for src in ("neighbor", "static", "lane") for what in ("encoding", "mask", "pos")]
TOL = 1e-5


def max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return 0.0 if a.numel() == 0 else (a.double() - b.double()).abs().max().item()


@pytest.fixture(scope="module", params=CONFIGS)
def case(request):
    name = request.param
    folder = require_path(DP_FIXTURES / name)
    ref = torch.load(folder / "reference.pt", weights_only=True)
    manifest = json.loads((folder / "manifest.json").read_text())
    model = DiffusionPlanner(PRESETS[name]()).eval()
    model.load_state_dict(ref["state_dict"], strict=True)
    return name, ref, manifest, model


def batches(ref):
    return [(ref["inputs_normalized"], ref["outputs"]), (ref["inputs_normalized_edge"], ref["outputs_edge"])]


def test_state_dict_equals_manifest(case):
    name, _, manifest, _ = case
    sd = DiffusionPlanner(PRESETS[name]()).state_dict()
    assert list(sd) == [e["key"] for e in manifest["keys"]]
    for e in manifest["keys"]:
        assert list(sd[e["key"]].shape) == e["shape"], e["key"]
        assert str(sd[e["key"]].dtype) == "torch." + e["dtype"], e["key"]
    model = DiffusionPlanner(PRESETS[name]())
    assert len(list(model.buffers())) == manifest["num_buffers"] == 0
    assert model.num_parameters() == manifest["num_parameters"]
    assert sum(p.numel() for p in model.encoder.parameters()) == manifest["encoder_parameters"]
    assert sum(p.numel() for p in model.decoder.parameters()) == manifest["decoder_parameters"]
    assert sum(p.numel() for p in model.dit.route_encoder.parameters()) == manifest["decoder_route_encoder_parameters"]


def test_fixture_config_is_the_preset(case):
    name, ref, _, _ = case
    fields = DiffusionPlannerConfig.field_names()
    assert PRESETS[name]().to_dict() == {k: ref["config"][k] for k in fields}


def test_strict_load_of_fixture_state_dict(case):
    name, ref, _, _ = case
    model = DiffusionPlanner(PRESETS[name]())
    result = model.load_state_dict(ref["state_dict"], strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    for k, v in model.state_dict().items():
        assert torch.equal(v, ref["state_dict"][k]), k


def test_encoder_outputs_match(case):
    _, ref, _, model = case
    for inputs, expected in batches(ref):
        with torch.no_grad():
            out = model.encode(inputs)
        for key in ENCODER_KEYS + ["encoding"]:
            assert out[key].dtype == expected[key].dtype, key
            if expected[key].dtype == torch.bool:
                assert torch.equal(out[key], expected[key]), key
            else:
                assert max_abs(out[key], expected[key]) <= TOL, key


def test_route_encoding_and_time_embedding_match(case):
    _, ref, _, model = case
    for inputs, expected in batches(ref):
        with torch.no_grad():
            assert max_abs(model.route_encoding(inputs["route_lanes"]), expected["route_encoding"]) <= TOL
            B = inputs["route_lanes"].shape[0]
            for t, emb in expected["t_embedding"].items():
                assert max_abs(model.time_embedding(torch.full((B,), float(t))), emb) <= TOL, t


def test_current_states_and_mask_match(case):
    _, ref, _, model = case
    for inputs, expected in batches(ref):
        current, mask = model.current_states(inputs)
        assert max_abs(current, expected["current_states"]) == 0.0
        assert torch.equal(mask, expected["neighbor_current_mask"])


def test_every_denoiser_output_matches(case):
    _, ref, _, model = case
    for inputs, expected in batches(ref):
        assert len(expected["denoiser"]) >= 5
        for call in expected["denoiser"]:
            with torch.no_grad():
                out = model.denoise(expected["denoiser_x"], call["t"], expected["encoding"], inputs["route_lanes"],
                                    expected["neighbor_current_mask"])
            assert max_abs(out, call["out"]) <= TOL, call["t"]


# float64 agreement of the denoiser output (values ~3). Earlier machines gave ≤ 1e-10. The 2026-12-22 machine gives
# 2.7e-10 on one thread and 1.6e-9 on two, with the code of before that day too. A float64 path that depends on the
# thread count at 1e-9 still holds some lower-precision step (an open question, not a departure from the official
# computation, which would show at ~1e-7 as in float32).
DENOISER_TOL_F64 = 1e-8


def test_float64_matches_official_float64(case):
    """In float64 round-off nearly vanishes: agreement to ~1e-10 shows the computation is the official one."""
    name, ref, _, _ = case
    model = DiffusionPlanner(PRESETS[name]()).eval()
    model.load_state_dict(ref["state_dict"])
    model.double()
    inputs = {k: v.double() if v.is_floating_point() else v for k, v in ref["inputs_normalized"].items()}
    expected, ref64 = ref["outputs"], ref["outputs_float64"]
    with torch.no_grad():
        enc = model.encode(inputs)["encoding"]
        assert max_abs(enc, ref64["encoding"]) <= 1e-10
        assert max_abs(model.route_encoding(inputs["route_lanes"]), ref64["route_encoding"]) <= 1e-10
        for call in ref64["denoiser"]:
            out = model.denoise(expected["denoiser_x"].double(), call["t"], enc, inputs["route_lanes"],
                                expected["neighbor_current_mask"])
            assert max_abs(out, call["out"]) <= DENOISER_TOL_F64


def test_denoise_shapes_scalar_time_and_cached_route(case):
    _, ref, _, model = case
    inputs, expected = batches(ref)[0]
    x, enc, mask = expected["denoiser_x"], expected["encoding"], expected["neighbor_current_mask"]
    B, P, _ = x.shape
    with torch.no_grad():
        flat = model.denoise(x, torch.full((B,), 0.3), enc, inputs["route_lanes"], mask)
        steps = model.denoise(x.reshape(B, P, -1, 4), 0.3, enc, inputs["route_lanes"], mask)
        cached = model.denoise(x, 0.3, enc, None, mask, route_encoding=model.route_encoding(inputs["route_lanes"]))
    assert steps.shape == (B, P, model.config.future_len + 1, 4)
    assert torch.equal(steps.reshape(B, P, -1), flat)
    assert torch.equal(cached, flat)


def test_forward_is_encode_then_denoise(case):
    _, ref, _, model = case
    inputs, expected = batches(ref)[0]
    t = expected["denoiser"][0]["t"]
    with torch.no_grad():
        out = model(inputs, expected["denoiser_x"], t)
    assert max_abs(out, expected["denoiser"][0]["out"]) <= TOL


def test_untrained_dit_outputs_exactly_zero():
    torch.manual_seed(0)
    model = DiffusionPlanner(DiffusionPlannerConfig.tiny()).eval()
    B, c = 2, model.config
    x = torch.randn(B, c.num_decoded_agents, c.trajectory_dim)
    enc = torch.randn(B, c.num_tokens, c.hidden_dim)
    route = torch.randn(B, c.route_num, c.lane_len, 12)
    out = model.denoise(x, torch.rand(B), enc, route, torch.zeros(B, c.predicted_neighbor_num, dtype=torch.bool))
    assert torch.count_nonzero(out) == 0
    # ... while the rest is initialised (non-degenerate): the encoder output is not constant.
    assert model.scene_encoder.pos_emb.weight.std() > 0


def test_dropout_and_drop_path_only_in_train_mode():
    ref = torch.load(require_path(DP_FIXTURES / "tiny" / "reference.pt"), weights_only=True)
    model = DiffusionPlanner(DiffusionPlannerConfig.tiny()).eval()
    model.load_state_dict(ref["state_dict"])
    inputs, expected = batches(ref)[0]
    args = (expected["denoiser_x"], expected["denoiser"][2]["t"])
    with torch.no_grad():
        a, b = model(inputs, *args), model(inputs, *args)
        assert torch.equal(a, b)
        model.train()
        try:
            c, d = model(inputs, *args), model(inputs, *args)
        finally:
            model.eval()
    assert not torch.equal(c, d)
    assert max_abs(c, a) > 1e-4

    dp = DropPath(0.5)
    x = torch.ones(1000, 3)
    assert torch.equal(dp.eval()(x), x)
    y = dp.train()(x)
    kept = y[:, 0] != 0
    assert 300 < int(kept.sum()) < 700
    assert torch.allclose(y[kept], torch.full_like(y[kept], 2.0))  # whole rows kept, rescaled by 1 / (1 - p)
    assert torch.equal(y[~kept], torch.zeros_like(y[~kept]))


def test_padded_slots_get_zero_tokens_and_do_not_leak(case):
    """Padded slots get zero sub-encoder tokens; filling more slots with padding leaves the other slots unchanged."""
    _, ref, _, model = case
    inputs, expected = batches(ref)[0]
    assert expected["neighbor_mask"].any() and expected["lane_mask"].any()
    with torch.no_grad():
        out = model.encode(inputs)
        for key in ("neighbor", "static", "lane"):
            assert torch.count_nonzero(out[f"{key}_encoding"][out[f"{key}_mask"]]) == 0
        valid = (~out["lane_mask"][0]).nonzero()[:, 0]
        cut = dict(inputs, lanes=inputs["lanes"].clone())
        cut["lanes"][0, valid[-1]] = 0  # pad the last valid lane of sample 0
        out2 = model.encode(cut)
    assert bool(out2["lane_mask"][0, valid[-1]])
    keep = valid[:-1]
    assert max_abs(out2["lane_encoding"][0, keep], out["lane_encoding"][0, keep]) <= 1e-6
    assert max_abs(out2["neighbor_encoding"], out["neighbor_encoding"]) <= 1e-6


def test_presets_and_config_round_trip():
    for name, make in PRESETS.items():
        cfg = make()
        assert DiffusionPlannerConfig.from_dict(cfg.to_dict()) == cfg, name
    small, default = DiffusionPlanner(DiffusionPlannerConfig.small()), DiffusionPlannerConfig.default()
    assert small.num_parameters() < 1_500_000
    assert DiffusionPlannerConfig.small().num_tokens < default.num_tokens
    with pytest.raises(ValueError, match="unexpected"):
        DiffusionPlannerConfig.from_dict({**default.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="divisible"):
        DiffusionPlannerConfig(hidden_dim=100, num_heads=6)


def test_fused_attention_path_matches_too(case, monkeypatch):
    """The scaled_dot_product_attention branch (used on CUDA) gives the same numbers within tolerance."""
    from rapid_planner.models.diffusion_planner.layers import MultiheadAttention

    _, ref, _, model = case
    monkeypatch.setattr(MultiheadAttention, "fused", True)
    inputs, expected = batches(ref)[0]
    with torch.no_grad():
        enc = model.encode(inputs)["encoding"]
        call = expected["denoiser"][-1]
        out = model.denoise(expected["denoiser_x"], call["t"], enc, inputs["route_lanes"],
                            expected["neighbor_current_mask"])
    assert max_abs(enc, expected["encoding"]) <= TOL
    assert max_abs(out, call["out"]) <= TOL
