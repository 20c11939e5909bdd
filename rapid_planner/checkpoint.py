"""Checkpoint I/O: the official DiffusionPlanner layout and our own single-file format, loaded strictly and safely.

Official layout (what users download): a folder with
- `args.json`: training arguments, read key by key into `DiffusionPlannerConfig` and the two normalisers; unknown keys
  are ignored with a warning naming them, missing required keys are an error naming the file and the keys;
- `model.pth`: `{"ema_state_dict": sd, "model": sd, ...}` (EMA weights are what inference uses), every key prefixed
  with the DDP `module.`, which we strip explicitly. A bare state dict (prefixed or not) is accepted too.

Our format: one `torch.save` file holding only plain containers and tensors:
`{"format": "rapid-planner-checkpoint", "format_version": 1, "kind": str, "state_dicts": {name: sd},
"config": dict, "normalizers": {"observation": dict, "state": dict} | None, "metadata": dict}`.
`kind` says which network the file holds ("diffusion_planner" for the teacher; students and critics store their own
kind, config and any number of named state dicts in the same container).

Every file is opened with `torch.load(..., weights_only=True)`: a file that needs arbitrary unpickling is refused with a
message saying why. Loading is strict: missing, unexpected, mis-shaped or non-finite weights raise `CheckpointError`
listing the first few of each with counts and naming the file.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn

from rapid_planner.atomic_io import atomic_torch_save
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig

PathLike = Union[str, os.PathLike]
StateDict = Dict[str, torch.Tensor]

FORMAT_TAG = "rapid-planner-checkpoint"
FORMAT_VERSION = 1
TEACHER_KIND = "diffusion_planner"
ARGS_FILE = "args.json"
OFFICIAL_WEIGHTS_FILE = "model.pth"
DDP_PREFIX = "module."
OFFICIAL_STATE_DICT_KEYS = ("ema_state_dict", "model")
_LIST_AT_MOST = 5  # how many keys of each problem an error message lists

# args.json keys of the official training script that are not model fields: accepted silently, kept as-is.
OFFICIAL_TRAINING_KEYS = frozenset({
    "name", "save_dir", "train_set", "train_set_list", "normalization_file_path", "augment_prob", "use_data_augment",
    "num_workers", "pin_mem", "seed", "train_epochs", "save_utd", "batch_size", "learning_rate", "warm_up_epoch",
    "alpha_planning_loss", "use_ema", "ddp", "device", "port", "resume_model_path", "use_wandb", "notes",
    "guidance_fn",
})
NORMALIZER_KEYS = ("state_normalizer", "observation_normalizer")


class CheckpointError(RuntimeError):
    """A checkpoint (or its args.json) cannot be used; the message names the file and the problem."""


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
        raise CheckpointError(f"{source}: missing required keys {_listing(missing)}")
    wrong = [f"{f.name}={args[f.name]!r} (expected {getattr(f.type, '__name__', f.type)})"
             for f in fields if not _field_type_ok(args[f.name], f.type)]
    if wrong:
        raise CheckpointError(f"{source}: keys of the wrong type: {', '.join(wrong[:_LIST_AT_MOST])}")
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
        raise CheckpointError(f"{path}: missing required keys {_listing(missing)}")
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


# ---------------------------------------------------------------------------------------------------- safe load
def safe_torch_load(path: PathLike) -> Any:
    """`torch.load(path, weights_only=True)` on CPU, with clear errors for absent, truncated or unsafe files."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        if "Weights only load failed" in text:
            detail = next((line.strip() for line in text.splitlines() if "Unsupported" in line), text.splitlines()[0])
            detail = detail.split(" was not an allowed global")[0].replace("WeightsUnpickler error: ", "")
            raise CheckpointError(
                f"{path}: refusing to load: the file holds Python objects other than tensors and plain containers, "
                f"which would need full (arbitrary-code) unpickling; only weights_only loading is allowed. "
                f"Re-save just the state dict / plain data. ({detail})"
            ) from None
        raise CheckpointError(f"{path}: not a torch checkpoint or corrupted ({text.splitlines()[0]})") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError) as e:
        first = str(e).splitlines()[0].split(". This is an internal")[0] if str(e) else ""
        raise CheckpointError(
            f"{path}: truncated, corrupted or not a torch checkpoint ({type(e).__name__}{': ' + first if first else ''})"
        ) from None


# ---------------------------------------------------------------------------------------------------- state dicts
def _listing(keys: Sequence[str]) -> str:
    shown = ", ".join(repr(k) for k in list(keys)[:_LIST_AT_MOST])
    more = f", ... ({len(keys)} in all)" if len(keys) > _LIST_AT_MOST else ""
    return f"[{shown}{more}]"


def _check_tensor_dict(obj: Any, source: str, what: str) -> StateDict:
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: {what} is {'empty' if isinstance(obj, Mapping) else type(obj).__name__}, "
                              f"expected a non-empty dict of tensors")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{source}: {what} has non-tensor entries {_listing([str(k) for k in bad])}")
    return dict(obj)


def strip_ddp_prefix(state_dict: Mapping[str, torch.Tensor], source: str = "state dict") -> StateDict:
    """Remove the DDP `module.` prefix; all keys carry it or none does (a mix is an error)."""
    prefixed = [k for k in state_dict if k.startswith(DDP_PREFIX)]
    if not prefixed:
        return dict(state_dict)
    if len(prefixed) != len(state_dict):
        plain = [k for k in state_dict if not k.startswith(DDP_PREFIX)]
        raise CheckpointError(f"{source}: some keys carry the DDP prefix '{DDP_PREFIX}' and some do not "
                              f"(unprefixed: {_listing(plain)})")
    return {k[len(DDP_PREFIX):]: v for k, v in state_dict.items()}


def official_state_dict(obj: Any, source: str, state_dict_key: str = "ema_state_dict") -> StateDict:
    """The weights of an official `model.pth` (dict with `ema_state_dict` / `model`) or of a bare state dict."""
    if isinstance(obj, Mapping) and any(k in obj for k in OFFICIAL_STATE_DICT_KEYS):
        if state_dict_key not in obj:
            raise CheckpointError(f"{source}: no '{state_dict_key}' entry (it has {sorted(map(str, obj))})")
        sd = _check_tensor_dict(obj[state_dict_key], source, f"'{state_dict_key}'")
    elif isinstance(obj, Mapping) and obj.get("format") == FORMAT_TAG:
        raise CheckpointError(f"{source}: this is a rapid-planner checkpoint, not an official model.pth")
    else:
        sd = _check_tensor_dict(obj, source, "the checkpoint")
    return strip_ddp_prefix(sd, source)


def load_state_dict_strict(module: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Load with exact keys and shapes and finite values; otherwise `CheckpointError` listing what is wrong."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    shapes = [f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(v.shape)}"
              for k, v in expected.items() if k in state_dict and state_dict[k].shape != v.shape]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys {_listing(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} mis-shaped keys [{'; '.join(shapes[:_LIST_AT_MOST])}"
                        f"{', ...' if len(shapes) > _LIST_AT_MOST else ''}]")
    if problems:
        raise CheckpointError(f"{source}: state dict does not match {type(module).__name__} "
                              f"({len(expected)} tensors expected): " + "; ".join(problems))
    nonfinite = [k for k, v in state_dict.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if nonfinite:
        raise CheckpointError(f"{source}: {len(nonfinite)} tensors hold NaN or inf {_listing(nonfinite)}")
    module.load_state_dict(state_dict, strict=True)


# ---------------------------------------------------------------------------------------------------- our format
@dataclass
class Checkpoint:
    """Contents of one rapid-planner checkpoint file."""

    kind: str  # which network: "diffusion_planner" (teacher), or a later stage's own kind
    state_dicts: Dict[str, StateDict]  # named weights, e.g. {"model": ...} or {"student": ..., "critic": ...}
    config: Dict[str, Any]  # the network's configuration as a plain dict
    normalizers: Optional[Dict[str, Dict[str, Any]]] = None  # {"observation": ..., "state": ...} to_dict() forms
    metadata: Dict[str, Any] = field(default_factory=dict)  # free JSON-able facts (source, step, git hash, ...)
    format_version: int = FORMAT_VERSION  # version of this container layout

    def observation_normalizer(self) -> Optional[ObservationNormalizer]:
        n = self.normalizers or {}
        return ObservationNormalizer.from_dict(n["observation"]) if "observation" in n else None

    def state_normalizer(self) -> Optional[StateNormalizer]:
        n = self.normalizers or {}
        return StateNormalizer.from_dict(n["state"]) if "state" in n else None


def _plain(value: Any, what: str) -> Any:
    """Check that `value` is JSON-like (so it round-trips through weights_only loading) and return a copy."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"cannot save {what}: only JSON-like values (dict, list, str, number, bool, None) are "
                              f"allowed so the file loads with weights_only=True ({e})") from None


def _normalizers_dict(normalizers: Any) -> Optional[Dict[str, Dict[str, Any]]]:
    if normalizers is None:
        return None
    if isinstance(normalizers, (tuple, list)):
        obs, state = normalizers
        normalizers = {"observation": obs, "state": state}
    out = {}
    for name, n in normalizers.items():
        if n is not None:
            out[name] = n.to_dict() if hasattr(n, "to_dict") else _plain(n, f"normaliser '{name}'")
    return out


def save_checkpoint(path: PathLike, model: Union[nn.Module, Mapping[str, Union[nn.Module, StateDict]]],
                    config: Any, normalizers: Any = None, metadata: Optional[Mapping[str, Any]] = None,
                    kind: str = TEACHER_KIND) -> Path:
    """Write our single-file checkpoint atomically (temporary file in the same folder, then rename).

    `model`: a module (stored as state dict "model") or a dict of named modules / state dicts. `config`: a dataclass
    or a plain dict. `normalizers`: `(ObservationNormalizer, StateNormalizer)`, a dict of them, or None.
    """
    path = Path(path)
    models = {"model": model} if isinstance(model, nn.Module) else dict(model)
    state_dicts = {}
    for name, m in models.items():
        sd = m.state_dict() if isinstance(m, nn.Module) else m
        state_dicts[name] = {k: v.detach().cpu().clone() for k, v in _check_tensor_dict(sd, str(path), name).items()}
    cfg = config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config) \
        if dataclasses.is_dataclass(config) else dict(config)
    payload = {
        "format": FORMAT_TAG,
        "format_version": FORMAT_VERSION,
        "kind": str(kind),
        "state_dicts": state_dicts,
        "config": _plain(cfg, "config"),
        "normalizers": _normalizers_dict(normalizers),
        "metadata": _plain(dict(metadata or {}), "metadata"),
    }
    atomic_torch_save(payload, path)
    return path


def is_rapid_checkpoint(obj: Any) -> bool:
    return isinstance(obj, Mapping) and obj.get("format") == FORMAT_TAG


def parse_checkpoint(obj: Any, source: str) -> Checkpoint:
    """Validate a loaded rapid-planner container."""
    if not is_rapid_checkpoint(obj):
        raise CheckpointError(f"{source}: not a rapid-planner checkpoint (no format tag '{FORMAT_TAG}')")
    version = obj.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise CheckpointError(f"{source}: invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{source}: format_version {version} is newer than this rapid-planner reads "
                              f"({FORMAT_VERSION}); upgrade rapid-planner")
    missing = [k for k in ("kind", "state_dicts", "config") if k not in obj]
    if missing:
        raise CheckpointError(f"{source}: missing entries {missing}")
    sds = obj["state_dicts"]
    if not isinstance(sds, Mapping) or not sds:
        raise CheckpointError(f"{source}: 'state_dicts' must be a non-empty dict of state dicts")
    state_dicts = {name: _check_tensor_dict(sd, source, f"state dict '{name}'") for name, sd in sds.items()}
    return Checkpoint(kind=obj["kind"], state_dicts=state_dicts, config=dict(obj["config"]),
                      normalizers=obj.get("normalizers"), metadata=dict(obj.get("metadata") or {}),
                      format_version=version)


def load_checkpoint(path: PathLike) -> Checkpoint:
    """Read one of our checkpoint files (any kind)."""
    return parse_checkpoint(safe_torch_load(path), str(path))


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
    from rapid_planner.models.diffusion_planner.model import DiffusionPlanner

    model = DiffusionPlanner(config)
    load_state_dict_strict(model, sd, source)
    return model.eval()


def _official_weights_in(folder: Path) -> Path:
    path = folder / OFFICIAL_WEIGHTS_FILE
    if path.is_file():
        return path
    candidates = sorted(folder.glob("*.pth"))
    if len(candidates) == 1:
        return candidates[0]
    raise CheckpointError(f"{folder}: no {OFFICIAL_WEIGHTS_FILE} in the checkpoint folder"
                          + (f" (several .pth files: {[c.name for c in candidates]})" if candidates else ""))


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
            ckpt = parse_checkpoint(obj, str(path))
            if ckpt.kind != TEACHER_KIND:
                raise CheckpointError(f"{path}: holds a '{ckpt.kind}' network, not the teacher ('{TEACHER_KIND}')")
            if "model" not in ckpt.state_dicts:
                raise CheckpointError(f"{path}: no 'model' state dict (has {sorted(ckpt.state_dicts)})")
            try:
                config = DiffusionPlannerConfig.from_dict(ckpt.config)
            except (TypeError, ValueError) as e:
                raise CheckpointError(f"{path}: bad teacher config: {e}") from None
            obs, state = ckpt.observation_normalizer(), ckpt.state_normalizer()
            if obs is None or state is None:
                raise CheckpointError(f"{path}: the teacher checkpoint lacks its normalisers")
            model = _build_teacher(config, ckpt.state_dicts["model"], str(path))
            return LoadedTeacher(model, config, obs, state, str(path), ckpt.metadata)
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
