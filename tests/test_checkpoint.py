"""Checkpoint I/O: the official layout loads strictly and reproduces the fixture; every bad file is a clear error."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import warnings

import pytest
import torch

from conftest import DP_FIXTURES, require_path
from rapid_planner.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.checkpoint_io import load_teacher, read_args_json
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
from rapid_planner.teacher import Teacher


def reference(name):
    return torch.load(require_path(DP_FIXTURES / name / "reference.pt"), weights_only=True)


def official_dir(tmp_path, name, ema=None, model=None):
    """An official checkpoint folder: args.json from the fixture + model.pth with DDP-prefixed keys."""
    ref = reference(name)
    folder = tmp_path / f"official_{name}"
    folder.mkdir()
    shutil.copy(DP_FIXTURES / name / "args.json", folder / "args.json")
    ema = ref["state_dict"] if ema is None else ema
    model = ema if model is None else model
    torch.save({"ema_state_dict": {"module." + k: v for k, v in ema.items()},
                "model": {"module." + k: v for k, v in model.items()}, "epoch": 499}, folder / "model.pth")
    return folder, ref


def assert_reproduces(teacher: Teacher, ref, tol=1e-5):
    inputs, out = ref["inputs_normalized"], ref["outputs"]
    with torch.no_grad():
        enc = teacher.encode(teacher.normalize(ref["inputs_raw"]))
        assert (enc["encoding"] - out["encoding"]).abs().max() <= tol
        call = out["denoiser"][2]
        x0 = teacher.denoise(out["denoiser_x"], call["t"], enc, inputs)
        assert (x0 - call["out"]).abs().max() <= tol


@pytest.mark.parametrize("name", ["tiny", "default"])
def test_official_layout_loads_and_reproduces_fixture(tmp_path, name):
    folder, ref = official_dir(tmp_path, name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the fixture args.json has no unknown keys: no warning
        teacher = Teacher.from_checkpoint(folder)
    assert teacher.config == {"tiny": DiffusionPlannerConfig.tiny, "default": DiffusionPlannerConfig.default}[name]()
    assert not teacher.model.training
    assert_reproduces(teacher, ref)
    # The weights file itself (args.json found beside it) works too.
    assert_reproduces(Teacher.from_checkpoint(folder / "model.pth"), ref)


def test_state_dict_key_selects_ema_or_model(tmp_path):
    ref = reference("tiny")
    other = {k: v + 1.0 for k, v in ref["state_dict"].items()}
    folder, _ = official_dir(tmp_path, "tiny", ema=ref["state_dict"], model=other)
    ema = Teacher.from_checkpoint(folder).model.state_dict()
    raw = Teacher.from_checkpoint(folder, state_dict_key="model").model.state_dict()
    key = "decoder.decoder.dit.preproj.fc1.weight"
    assert torch.equal(ema[key], ref["state_dict"][key])
    assert torch.equal(raw[key], other[key])
    with pytest.raises(CheckpointError, match="no 'swa' entry"):
        Teacher.from_checkpoint(folder, state_dict_key="swa")


@pytest.mark.parametrize("prefix", ["", "module."])
def test_bare_state_dict_loads(tmp_path, prefix):
    ref = reference("tiny")
    shutil.copy(DP_FIXTURES / "tiny" / "args.json", tmp_path / "args.json")
    torch.save({prefix + k: v for k, v in ref["state_dict"].items()}, tmp_path / "weights.pth")
    assert_reproduces(Teacher.from_checkpoint(tmp_path / "weights.pth"), ref)


def _write_official(tmp_path, sd):
    shutil.copy(DP_FIXTURES / "tiny" / "args.json", tmp_path / "args.json")
    torch.save({"ema_state_dict": {"module." + k: v for k, v in sd.items()}, "model": {}}, tmp_path / "model.pth")
    return tmp_path


def test_wrong_keys_are_listed_with_counts(tmp_path):
    sd = dict(reference("tiny")["state_dict"])
    for k in [k for k in sd if "route_encoder" in k]:
        sd["renamed." + k] = sd.pop(k)
    with pytest.raises(CheckpointError) as e:
        load_teacher(_write_official(tmp_path, sd))
    msg = str(e.value)
    n = sum("route_encoder" in k for k in reference("tiny")["state_dict"])
    assert "model.pth" in msg
    assert f"{n} missing keys" in msg and f"{n} unexpected keys" in msg
    assert "'decoder.decoder.dit.route_encoder.channel_pre_project.fc1.weight'" in msg
    assert f"({n} in all)" in msg  # only the first few are listed


def test_wrong_shapes_are_listed(tmp_path):
    sd = dict(reference("tiny")["state_dict"])
    sd["encoder.encoder.pos_emb.weight"] = torch.zeros(32, 8)
    with pytest.raises(CheckpointError, match=r"1 mis-shaped keys \[encoder.encoder.pos_emb.weight: file \(32, 8\) "
                                              r"vs model \(32, 7\)\]"):
        load_teacher(_write_official(tmp_path, sd))


def test_non_finite_weights_are_refused(tmp_path):
    sd = dict(reference("tiny")["state_dict"])
    sd["encoder.encoder.pos_emb.bias"] = torch.full_like(sd["encoder.encoder.pos_emb.bias"], float("nan"))
    with pytest.raises(CheckpointError, match="NaN or inf.*pos_emb.bias"):
        load_teacher(_write_official(tmp_path, sd))


def test_mixed_ddp_prefix_is_an_error(tmp_path):
    sd = reference("tiny")["state_dict"]
    keys = list(sd)
    mixed = {("module." + k if i % 2 else k): v for i, (k, v) in enumerate(sd.items())}
    shutil.copy(DP_FIXTURES / "tiny" / "args.json", tmp_path / "args.json")
    torch.save({"ema_state_dict": mixed}, tmp_path / "model.pth")
    with pytest.raises(CheckpointError, match=f"some keys carry the DDP prefix.*'{keys[0]}'"):
        load_teacher(tmp_path)


def test_truncated_file_is_a_clear_error(tmp_path):
    folder, _ = official_dir(tmp_path, "tiny")
    data = (folder / "model.pth").read_bytes()
    (folder / "model.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="model.pth: truncated, corrupted or not a torch checkpoint"):
        load_teacher(folder)


def test_non_torch_file_is_a_clear_error(tmp_path):
    path = tmp_path / "model.pth"
    path.write_text("this is not a checkpoint\n")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_teacher(path, args_path=DP_FIXTURES / "tiny" / "args.json")


def test_pickled_non_tensor_object_is_refused_with_reason(tmp_path):
    folder, ref = official_dir(tmp_path, "tiny")
    torch.save({"ema_state_dict": ref["state_dict"], "args": argparse.Namespace(hidden_dim=32)}, folder / "model.pth")
    with pytest.raises(CheckpointError, match=r"refusing to load.*weights_only.*argparse\.Namespace"):
        load_teacher(folder)


def test_non_tensor_entries_in_state_dict_are_refused(tmp_path):
    sd = dict(reference("tiny")["state_dict"])
    sd["encoder.encoder.pos_emb.bias"] = [0.0] * 32
    with pytest.raises(CheckpointError, match="non-tensor entries.*pos_emb.bias"):
        load_teacher(_write_official(tmp_path, sd))


def test_missing_args_json_is_a_clear_error(tmp_path):
    folder, _ = official_dir(tmp_path, "tiny")
    os.remove(folder / "args.json")
    with pytest.raises(CheckpointError, match=f"{folder.name}: no args.json"):
        load_teacher(folder)
    with pytest.raises(CheckpointError, match="model.pth: no args.json beside the weights"):
        load_teacher(folder / "model.pth")


def test_args_json_unknown_keys_warn_and_missing_keys_raise(tmp_path):
    args = json.loads((require_path(DP_FIXTURES / "tiny") / "args.json").read_text())
    path = tmp_path / "args.json"
    path.write_text(json.dumps({**args, "fancy_new_option": 3, "another": "x"}))
    with pytest.warns(UserWarning, match=r"ignoring unknown args.json keys \['another', 'fancy_new_option'\]"):
        parsed = read_args_json(path)
    assert parsed.config == DiffusionPlannerConfig.tiny()
    assert parsed.training["batch_size"] == 2048
    assert parsed.observation_normalizer == ObservationNormalizer.default()
    for key in ("hidden_dim", "observation_normalizer"):
        path.write_text(json.dumps({k: v for k, v in args.items() if k != key}))
        with pytest.raises(CheckpointError, match=rf"args.json: missing required keys \['{key}'\]"):
            read_args_json(path)
    path.write_text(json.dumps({**args, "hidden_dim": "32"}))
    with pytest.raises(CheckpointError, match="wrong type: hidden_dim='32'"):
        read_args_json(path)
    path.write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_args_json(path)


def test_our_format_round_trips(tmp_path):
    folder, ref = official_dir(tmp_path, "tiny")
    teacher = Teacher.from_checkpoint(folder)
    path = teacher.save(tmp_path / "out" / "teacher.pt", metadata={"note": "converted", "step": 3})
    assert sorted(os.listdir(path.parent)) == ["teacher.pt"]  # the temporary file was renamed, nothing left over
    ckpt = load_checkpoint(path)
    assert ckpt.kind == "diffusion_planner" and ckpt.format_version == FORMAT_VERSION
    assert ckpt.metadata["note"] == "converted" and ckpt.metadata["step"] == 3
    assert ckpt.metadata["source_format"] == "official"
    again = Teacher.from_checkpoint(path)
    assert again.config == teacher.config
    assert again.observation_normalizer == teacher.observation_normalizer
    assert again.state_normalizer == teacher.state_normalizer
    for k, v in teacher.model.state_dict().items():
        assert torch.equal(again.model.state_dict()[k], v), k
    assert_reproduces(again, ref)


def test_generic_container_holds_other_kinds(tmp_path):
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(2, 1)
    path = save_checkpoint(tmp_path / "critic.pt", {"q1": a, "v": b.state_dict()}, {"hidden": 2, "tau": 0.9},
                           None, {"epoch": 1}, kind="iql_critic")
    ckpt = load_checkpoint(path)
    assert ckpt.kind == "iql_critic" and ckpt.config == {"hidden": 2, "tau": 0.9} and ckpt.normalizers is None
    assert torch.equal(ckpt.state_dicts["q1"]["weight"], a.weight.detach())
    assert torch.equal(ckpt.state_dicts["v"]["bias"], b.bias.detach())
    with pytest.raises(CheckpointError, match="holds a 'iql_critic' network, not the teacher"):
        load_teacher(path)
    with pytest.raises(CheckpointError, match="only JSON-like values"):
        save_checkpoint(tmp_path / "bad.pt", a, {"x": object()}, None, None, kind="x")
    assert not (tmp_path / "bad.pt").exists()


def test_newer_format_version_is_refused(tmp_path):
    model = DiffusionPlanner(DiffusionPlannerConfig.tiny())
    path = save_checkpoint(tmp_path / "t.pt", model, model.config,
                           (ObservationNormalizer.default(), StateNormalizer.default(3)), kind="diffusion_planner")
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="newer than this rapid-planner reads"):
        load_checkpoint(path)
