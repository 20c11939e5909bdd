"""The teacher's checkpoints: the official DiffusionPlanner layout, and the teacher in our container.

Official layout (what users download): a folder with
- `args.json`: training arguments, read key by key into `DiffusionPlannerConfig` and the two normalisers; unknown keys
  are ignored with a warning naming them, missing required keys are an error naming the file and the keys;
- `model.pth`: `{"ema_state_dict": sd, "model": sd, ...}` (EMA weights are what inference uses), every key prefixed
  with the DDP `module.`, which we strip explicitly. A bare state dict (prefixed or not) is accepted too.

Our format: `rapid_planner.checkpoint`'s container with kind "diffusion_planner", the weights under "model", the
`DiffusionPlannerConfig` as config and both normalisers. Loading is as strict as the container's.
"""
from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch.nn as nn

from rapid_planner.checkpoint import (FORMAT_TAG, CheckpointError, PathLike, StateDict, check_tensor_dict,
                                      is_rapid_checkpoint, key_listing, load_state_dict_strict, parse_checkpoint,
                                      safe_torch_load, save_checkpoint)
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner

TEACHER_KIND = "diffusion_planner"
ARGS_FILE = "args.json"
OFFICIAL_WEIGHTS_FILE = "model.pth"
DDP_PREFIX = "module."
OFFICIAL_STATE_DICT_KEYS = ("ema_state_dict", "model")

# args.json keys of the official training script that are not model fields: accepted silently, kept as-is.
OFFICIAL_TRAINING_KEYS = frozenset({
    "name", "save_dir", "train_set", "train_set_list", "normalization_file_path", "augment_prob", "use_data_augment",
    "num_workers", "pin_mem", "seed", "train_epochs", "save_utd", "batch_size", "learning_rate", "warm_up_epoch",
    "alpha_planning_loss", "use_ema", "ddp", "device", "port", "resume_model_path", "use_wandb", "notes",
    "guidance_fn",
})
NORMALIZER_KEYS = ("state_normalizer", "observation_normalizer")


# ---------------------------------------------------------------------------------------------------- args.json
@dataclass
class OfficialArgs:
    """What an official args.json holds for inference."""

    config: DiffusionPlannerConfig  # the model fields
    observation_normalizer: ObservationNormalizer  # `observation_normalizer` entry
    state_normalizer: StateNormalizer  # `state_normalizer` entry
    training: Dict[str, Any] = field(default_factory=dict)  # known non-model keys (batch size, epochs, ...), as read


def _field_type_ok(value: Any, typ: Any) -> bool:
    if typ in (int, "int"):
        return isinstance(value, int) and not isinstance(value, bool)
    if typ in (float, "float"):
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if typ in (str, "str"):
        return isinstance(value, str)
    return True


def config_from_args(args: Mapping[str, Any], source: str) -> DiffusionPlannerConfig:
    """The model fields of an args.json dict, key by key (type-checked); missing fields are an error."""
    fields = dataclasses.fields(DiffusionPlannerConfig)
    missing = [f.name for f in fields if f.name not in args]
    if missing:
        raise CheckpointError(f"{source}: missing required keys {key_listing(missing)}")
    wrong = [f"{f.name}={args[f.name]!r} (expected {getattr(f.type, '__name__', f.type)})"
             for f in fields if not _field_type_ok(args[f.name], f.type)]
    if wrong:
        raise CheckpointError(f"{source}: keys of the wrong type: {', '.join(wrong[:5])}")
    try:
        return DiffusionPlannerConfig(**{f.name: args[f.name] for f in fields})
    except ValueError as e:
        raise CheckpointError(f"{source}: inconsistent model configuration: {e}") from None


def read_args_json(path: PathLike) -> OfficialArgs:
    """Read an official args.json: model config + normalisers; unknown keys warn, missing required keys raise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: args.json not found (the official checkpoint's configuration and "
                              f"normalisers live in args.json beside model.pth)")
    try:
        args = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(args, dict):
        raise CheckpointError(f"{path}: expected a JSON object at the top level, got {type(args).__name__}")
    known = set(DiffusionPlannerConfig.field_names()) | OFFICIAL_TRAINING_KEYS | set(NORMALIZER_KEYS)
    unknown = sorted(set(args) - known)
    if unknown:
        warnings.warn(f"{path}: ignoring unknown args.json keys {unknown}", stacklevel=2)
    missing = [k for k in (*DiffusionPlannerConfig.field_names(), *NORMALIZER_KEYS) if k not in args]
    if missing:
        raise CheckpointError(f"{path}: missing required keys {key_listing(missing)}")
    config = config_from_args(args, str(path))
    try:
        obs = ObservationNormalizer.from_dict(args["observation_normalizer"])
        state = StateNormalizer.from_dict(args["state_normalizer"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: bad normaliser entry: {e}") from None
    if state.num_agents != config.num_decoded_agents:
        raise CheckpointError(f"{path}: state_normalizer has {state.num_agents} agent slots but "
                              f"1 + predicted_neighbor_num = {config.num_decoded_agents}")
    training = {k: args[k] for k in args if k in OFFICIAL_TRAINING_KEYS}
    return OfficialArgs(config, obs, state, training)


def official_args_dict(config: DiffusionPlannerConfig, observation_normalizer: ObservationNormalizer,
                       state_normalizer: StateNormalizer) -> Dict[str, Any]:
    """The args.json content of the official layout for a model configuration and its normalisers (the inference
    keys only; `read_args_json` reads it back)."""
    return {**config.to_dict(), "state_normalizer": state_normalizer.to_dict(),
            "observation_normalizer": observation_normalizer.to_dict()}


# ---------------------------------------------------------------------------------------------------- model.pth
def strip_ddp_prefix(state_dict: Mapping[str, Any], source: str = "state dict") -> StateDict:
    """Remove the DDP `module.` prefix; all keys carry it or none does (a mix is an error)."""
    prefixed = [k for k in state_dict if k.startswith(DDP_PREFIX)]
    if not prefixed:
        return dict(state_dict)
    if len(prefixed) != len(state_dict):
        plain = [k for k in state_dict if not k.startswith(DDP_PREFIX)]
        raise CheckpointError(f"{source}: some keys carry the DDP prefix '{DDP_PREFIX}' and some do not "
                              f"(unprefixed: {key_listing(plain)})")
    return {k[len(DDP_PREFIX):]: v for k, v in state_dict.items()}


def official_state_dict(obj: Any, source: str, state_dict_key: str = "ema_state_dict") -> StateDict:
    """The weights of an official `model.pth` (dict with `ema_state_dict` / `model`) or of a bare state dict."""
    if isinstance(obj, Mapping) and any(k in obj for k in OFFICIAL_STATE_DICT_KEYS):
        if state_dict_key not in obj:
            raise CheckpointError(f"{source}: no '{state_dict_key}' entry (it has {sorted(map(str, obj))})")
        sd = check_tensor_dict(obj[state_dict_key], source, f"'{state_dict_key}'")
    elif isinstance(obj, Mapping) and obj.get("format") == FORMAT_TAG:
        raise CheckpointError(f"{source}: this is a rapid-planner checkpoint, not an official model.pth")
    else:
        sd = check_tensor_dict(obj, source, "the checkpoint")
    return strip_ddp_prefix(sd, source)


def _official_weights_in(folder: Path) -> Path:
    path = folder / OFFICIAL_WEIGHTS_FILE
    if path.is_file():
        return path
    candidates = sorted(folder.glob("*.pth"))
    if len(candidates) == 1:
        return candidates[0]
    raise CheckpointError(f"{folder}: no {OFFICIAL_WEIGHTS_FILE} in the checkpoint folder"
                          + (f" (several .pth files: {[c.name for c in candidates]})" if candidates else ""))


# ---------------------------------------------------------------------------------------------------- the teacher
@dataclass
class LoadedTeacher:
    """A teacher network with its normalisers, loaded from any supported checkpoint."""

    model: nn.Module  # DiffusionPlanner in eval mode
    config: DiffusionPlannerConfig  # its configuration
    observation_normalizer: ObservationNormalizer  # raw features -> model inputs
    state_normalizer: StateNormalizer  # model trajectories <-> metres
    source: str  # the file the weights came from
    metadata: Dict[str, Any] = field(default_factory=dict)  # our format's metadata, or the official training args


def _build_teacher(config: DiffusionPlannerConfig, sd: StateDict, source: str) -> nn.Module:
    model = DiffusionPlanner(config)
    load_state_dict_strict(model, sd, source)
    return model.eval()


def _teacher_from_container(obj: Any, path: Path) -> LoadedTeacher:
    ckpt = parse_checkpoint(obj, str(path), kind=TEACHER_KIND, state_dicts=("model",), what="the teacher")
    config = ckpt.config_as(DiffusionPlannerConfig, str(path), "teacher")
    normalizers = ckpt.normalizers or {}
    if "observation" not in normalizers or "state" not in normalizers:
        raise CheckpointError(f"{path}: the teacher checkpoint lacks its normalisers")
    obs = ObservationNormalizer.from_dict(normalizers["observation"])
    state = StateNormalizer.from_dict(normalizers["state"])
    model = _build_teacher(config, ckpt.state_dicts["model"], str(path))
    return LoadedTeacher(model, config, obs, state, str(path), ckpt.metadata)


def load_teacher(path_or_dir: PathLike, state_dict_key: str = "ema_state_dict",
                 args_path: Optional[PathLike] = None) -> LoadedTeacher:
    """Load the teacher from an official folder (args.json + model.pth), an official / bare `.pth` with args.json
    beside it (or at `args_path`), or one of our single-file checkpoints. Weights land on CPU, in eval mode."""
    path = Path(path_or_dir)
    if path.is_dir():
        args_file = Path(args_path) if args_path else path / ARGS_FILE
        if not args_file.is_file():
            raise CheckpointError(f"{path}: no {ARGS_FILE} in the checkpoint folder (the official checkpoint's "
                                  f"configuration and normalisers live there)")
        weights = _official_weights_in(path)
        obj = safe_torch_load(weights)
    else:
        obj = safe_torch_load(path)
        weights = path
        if is_rapid_checkpoint(obj):
            return _teacher_from_container(obj, path)
        args_file = Path(args_path) if args_path else path.parent / ARGS_FILE
        if not args_file.is_file():
            raise CheckpointError(f"{path}: no {ARGS_FILE} beside the weights (pass args_path=...); the official "
                                  f"configuration and normalisers live there")
    args = read_args_json(args_file)
    sd = official_state_dict(obj, str(weights), state_dict_key)
    model = _build_teacher(args.config, sd, str(weights))
    meta = {"source_format": "official", "state_dict_key": state_dict_key, "training_args": args.training}
    return LoadedTeacher(model, args.config, args.observation_normalizer, args.state_normalizer, str(weights), meta)


def save_teacher(path: PathLike, teacher: Union[LoadedTeacher, nn.Module],
                 normalizers: Optional[Tuple[ObservationNormalizer, StateNormalizer]] = None,
                 metadata: Optional[Mapping[str, Any]] = None) -> Path:
    """Write a teacher (a `LoadedTeacher`, or a `DiffusionPlanner` + normalisers) in our format."""
    if isinstance(teacher, LoadedTeacher):
        model, config = teacher.model, teacher.config
        normalizers = normalizers or (teacher.observation_normalizer, teacher.state_normalizer)
    else:
        model, config = teacher, teacher.config
    if normalizers is None:
        raise CheckpointError(f"{path}: a teacher checkpoint needs its normalisers")
    return save_checkpoint(path, model, config, normalizers, metadata, kind=TEACHER_KIND)
