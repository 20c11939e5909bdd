"""The encoder's fast paths (token-major mixers, gathered vs dense rows) compute the official numbers."""
from __future__ import annotations

import pytest
import torch

import rapid_planner.models.diffusion_planner.encoder as encoder_module
from conftest import DP_FIXTURES, require_path
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.models.diffusion_planner.layers import MixerBlock
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner

TOL = 1e-5
KEYS = [f"{s}_{w}" for s in ("neighbor", "static", "lane") for w in ("encoding", "mask", "pos")] + ["encoding"]


def max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return 0.0 if a.numel() == 0 else (a.double() - b.double()).abs().max().item()


def _block_and_input(seed: int = 0):
    torch.manual_seed(seed)
    block = MixerBlock(tokens=16, channels=24, drop=0.0)
    for p in block.parameters():  # non-trivial LayerNorm affine as well
        torch.nn.init.normal_(p, std=0.3)
    return block, torch.randn(5, 16, 24, requires_grad=True)


def test_token_major_mixer_block_equals_official_layout():
    block, x = _block_and_input()
    ref = block(x)
    got = block.forward_token_major(x.transpose(0, 1).contiguous()).transpose(0, 1)
    assert max_abs(got, ref) <= 1e-5
    assert max_abs(block.forward_token_major_mean(x.transpose(0, 1).contiguous()), ref.mean(dim=1)) <= 1e-5
    # gradients through the token-major path (mean variant) equal those of the official layout
    x2 = x.detach().clone().requires_grad_(True)
    out = block.forward_token_major_mean(x2.transpose(0, 1).contiguous())
    g_new = torch.autograd.grad(out.square().sum(), [x2, *block.parameters()])
    g_ref = torch.autograd.grad(block(x).mean(dim=1).square().sum(), [x, *block.parameters()])
    for a, b in zip(g_new, g_ref):
        assert max_abs(a, b) <= 1e-4 * max(1.0, b.abs().max().item())


def test_token_major_mean_keeps_dropout_in_train_mode():
    torch.manual_seed(0)
    block = MixerBlock(tokens=16, channels=24, drop=0.5).train()
    x = torch.randn(16, 5, 24)
    a, b = block.forward_token_major_mean(x), block.forward_token_major_mean(x)
    assert not torch.allclose(a, b)  # dropout masks drawn per call
    block.eval()
    assert torch.equal(block.forward_token_major_mean(x), block.forward_token_major_mean(x))


@pytest.fixture(scope="module", params=["tiny", "default"])
def case(request):
    folder = require_path(DP_FIXTURES / request.param)
    ref = torch.load(folder / "reference.pt", weights_only=True)
    model = DiffusionPlanner(PRESETS[request.param]()).eval()
    model.load_state_dict(ref["state_dict"], strict=True)
    return ref, model


@pytest.mark.parametrize("mode", ["gather", "dense"])
def test_row_modes_match_the_fixture(case, mode, monkeypatch):
    """Both valid-row strategies (gather: CPU default; dense: CUDA default) give the fixture's encoder outputs."""
    ref, model = case
    monkeypatch.setattr(encoder_module, "ROW_MODE", mode)
    for inputs, expected in ((ref["inputs_normalized"], ref["outputs"]),
                             (ref["inputs_normalized_edge"], ref["outputs_edge"])):
        with torch.no_grad():
            out = model.encode(inputs)
            route = model.route_encoding(inputs["route_lanes"])
        for key in KEYS:
            assert max_abs(out[key], expected[key]) <= TOL, (mode, key)
        assert max_abs(route, expected["route_encoding"]) <= TOL, mode
        for key in ("neighbor", "static", "lane"):  # padded slots are exactly zero on both paths
            assert torch.count_nonzero(out[f"{key}_encoding"][out[f"{key}_mask"]]) == 0


def test_bad_row_mode_is_an_error(case, monkeypatch):
    ref, model = case
    monkeypatch.setattr(encoder_module, "ROW_MODE", "sparse")
    with pytest.raises(ValueError, match="ROW_MODE"):
        model.encode(ref["inputs_normalized"])


@pytest.mark.parametrize("mode", ["gather", "dense"])
def test_cache_blocks_give_the_unblocked_numbers(case, mode, monkeypatch):
    """Mixer rows run in cache blocks (inference on the CPU) compute what one block of all rows computes (to float32
    round-off: the matmul kernels may sum in another order for another block shape), for block sizes that split the
    rows unevenly, and still match the fixture; with autograd all rows form one block."""
    ref, model = case
    monkeypatch.setattr(encoder_module, "ROW_MODE", mode)
    inputs = ref["inputs_normalized"]
    monkeypatch.setattr(encoder_module, "BLOCK_ROWS", 0)
    with torch.no_grad():
        whole = model.encode(inputs)
    for size in (1, 3, 32):
        monkeypatch.setattr(encoder_module, "BLOCK_ROWS", size)
        with torch.no_grad():
            rows = inputs["lanes"].shape[0] * inputs["lanes"].shape[1]
            assert encoder_module.block_rows(inputs["lanes"]) == size
            blocked = model.encode(inputs)
        for key in KEYS:
            assert max_abs(blocked[key], whole[key]) <= 5e-6, (size, key)
            assert max_abs(blocked[key], ref["outputs"][key]) <= TOL, (size, key)
        assert rows > size or size == 32
    with torch.enable_grad():
        assert encoder_module.block_rows(inputs["lanes"]) == 0


def test_bad_block_rows_is_an_error(case, monkeypatch):
    ref, model = case
    monkeypatch.setattr(encoder_module, "BLOCK_ROWS", -4)
    with pytest.raises(ValueError, match="BLOCK_ROWS"), torch.no_grad():
        model.encode(ref["inputs_normalized"])
