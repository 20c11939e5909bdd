"""Our checkpoint container: one `torch.save` file = kind + named weights + config + normalisers + metadata.

Layout (plain containers and tensors only):
`{"format": "rapid-planner-checkpoint", "format_version": 1, "kind": str, "state_dicts": {name: sd},
"config": dict, "normalizers": {name: dict} | None, "metadata": dict}`.
`kind` says which network the file holds; each network's own module (the teacher's checkpoint I/O beside
`models/diffusion_planner/`, `models/student.py`, `models/critic.py`) saves and loads it on top of this container, so
nothing here knows a particular model.

Every file is opened with `torch.load(..., weights_only=True)`: a file that needs arbitrary unpickling is refused with a
message saying why. Loading is strict: a wrong kind, missing state dicts, and missing, unexpected, mis-shaped or
non-finite weights raise `CheckpointError` listing the first few of each with counts and naming the file.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Type, TypeVar, Union

import torch
import torch.nn as nn

from rapid_planner.atomic_io import atomic_torch_save

PathLike = Union[str, os.PathLike]
StateDict = Dict[str, torch.Tensor]
ConfigT = TypeVar("ConfigT")

FORMAT_TAG = "rapid-planner-checkpoint"
FORMAT_VERSION = 1
_LIST_AT_MOST = 5  # how many keys of each problem an error message lists


class CheckpointError(RuntimeError):
    """A checkpoint (or its configuration) cannot be used; the message names the file and the problem."""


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
def key_listing(keys: Sequence[str]) -> str:
    """`['a', 'b', ... (12 in all)]`: the first few keys of a problem, for an error message."""
    shown = ", ".join(repr(k) for k in list(keys)[:_LIST_AT_MOST])
    more = f", ... ({len(keys)} in all)" if len(keys) > _LIST_AT_MOST else ""
    return f"[{shown}{more}]"


def check_tensor_dict(obj: Any, source: str, what: str) -> StateDict:
    """`obj` as a non-empty dict of str -> tensor, or `CheckpointError` naming the entries that are not."""
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: {what} is {'empty' if isinstance(obj, Mapping) else type(obj).__name__}, "
                              f"expected a non-empty dict of tensors")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{source}: {what} has non-tensor entries {key_listing([str(k) for k in bad])}")
    return dict(obj)


def load_state_dict_strict(module: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Load with exact keys and shapes and finite values; otherwise `CheckpointError` listing what is wrong."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    shapes = [f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(v.shape)}"
              for k, v in expected.items() if k in state_dict and state_dict[k].shape != v.shape]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys {key_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys {key_listing(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} mis-shaped keys [{'; '.join(shapes[:_LIST_AT_MOST])}"
                        f"{', ...' if len(shapes) > _LIST_AT_MOST else ''}]")
    if problems:
        raise CheckpointError(f"{source}: state dict does not match {type(module).__name__} "
                              f"({len(expected)} tensors expected): " + "; ".join(problems))
    nonfinite = [k for k, v in state_dict.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if nonfinite:
        raise CheckpointError(f"{source}: {len(nonfinite)} tensors hold NaN or inf {key_listing(nonfinite)}")
    module.load_state_dict(state_dict, strict=True)


# ---------------------------------------------------------------------------------------------------- configs
def config_dict(config: Any) -> Dict[str, Any]:
    """A config as a plain dict: its `to_dict()`, a dataclass's fields, or a mapping's items."""
    if hasattr(config, "to_dict"):
        return config.to_dict()
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)


def config_from_dict(cls: Type[ConfigT], d: Mapping[str, Any], require_all: bool = False) -> ConfigT:
    """A config dataclass from a dict of its fields; unexpected keys (and, with `require_all`, missing ones) raise
    `ValueError` naming them, so a file written by another version is never read half-way."""
    names = [f.name for f in dataclasses.fields(cls)]
    extra = sorted(set(d) - set(names))
    missing = sorted(set(names) - set(d)) if require_all else []
    if extra or missing:
        problems = ([f"missing {missing}"] if missing else []) + ([f"unexpected keys {extra}"] if extra else [])
        raise ValueError(f"{cls.__name__}: {', '.join(problems)}")
    return cls(**dict(d))


# ---------------------------------------------------------------------------------------------------- container
@dataclass
class Checkpoint:
    """Contents of one rapid-planner checkpoint file."""

    kind: str  # which network: "diffusion_planner" (teacher), "student", "critic", or a training state's kind
    state_dicts: Dict[str, StateDict]  # named weights, e.g. {"model": ...} or {"student": ..., "target": ...}
    config: Dict[str, Any]  # the network's configuration as a plain dict
    normalizers: Optional[Dict[str, Dict[str, Any]]] = None  # e.g. {"observation": ..., "state": ...} to_dict() forms
    metadata: Dict[str, Any] = field(default_factory=dict)  # free JSON-able facts (source, step, git hash, ...)
    format_version: int = FORMAT_VERSION  # version of this container layout

    def config_as(self, cls: Type[ConfigT], source: str, what: str) -> ConfigT:
        """`cls.from_dict(self.config)`; a config it cannot read is a `CheckpointError` naming `source`."""
        try:
            return cls.from_dict(self.config)  # type: ignore[attr-defined]
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{source}: bad {what} config: {e}") from None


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
                    config: Any, normalizers: Any = None, metadata: Optional[Mapping[str, Any]] = None, *,
                    kind: str) -> Path:
    """Write one checkpoint file atomically (temporary file in the same folder, then rename).

    `model`: a module (stored as state dict "model") or a dict of named modules / state dicts. `config`: a dataclass
    or a plain dict. `normalizers`: `(observation, state)` normalisers, a dict of them (objects with `to_dict()` or
    plain dicts), or None. `kind`: which network the file holds.
    """
    path = Path(path)
    models = {"model": model} if isinstance(model, nn.Module) else dict(model)
    state_dicts = {}
    for name, m in models.items():
        sd = m.state_dict() if isinstance(m, nn.Module) else m
        state_dicts[name] = {k: v.detach().cpu().clone() for k, v in check_tensor_dict(sd, str(path), name).items()}
    payload = {
        "format": FORMAT_TAG,
        "format_version": FORMAT_VERSION,
        "kind": str(kind),
        "state_dicts": state_dicts,
        "config": _plain(config_dict(config), "config"),
        "normalizers": _normalizers_dict(normalizers),
        "metadata": _plain(dict(metadata or {}), "metadata"),
    }
    atomic_torch_save(payload, path)
    return path


def is_rapid_checkpoint(obj: Any) -> bool:
    return isinstance(obj, Mapping) and obj.get("format") == FORMAT_TAG


def parse_checkpoint(obj: Any, source: str, kind: Optional[str] = None, state_dicts: Sequence[str] = (),
                     what: Optional[str] = None) -> Checkpoint:
    """Validate a loaded container; with `kind`, a file holding another kind is refused (`what` names the expected
    network in the message), and every name in `state_dicts` must be present."""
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
    if kind is not None and obj["kind"] != kind:
        raise CheckpointError(f"{source}: holds a '{obj['kind']}' network, not {what or 'a network'} ('{kind}')")
    sds = obj["state_dicts"]
    if not isinstance(sds, Mapping) or not sds:
        raise CheckpointError(f"{source}: 'state_dicts' must be a non-empty dict of state dicts")
    absent = [name for name in state_dicts if name not in sds]
    if absent:
        raise CheckpointError(f"{source}: no '{absent[0]}' state dict (has {sorted(sds)})")
    checked = {name: check_tensor_dict(sd, source, f"state dict '{name}'") for name, sd in sds.items()}
    return Checkpoint(kind=obj["kind"], state_dicts=checked, config=dict(obj["config"]),
                      normalizers=obj.get("normalizers"), metadata=dict(obj.get("metadata") or {}),
                      format_version=version)


def load_checkpoint(path: PathLike, kind: Optional[str] = None, state_dicts: Sequence[str] = (),
                    what: Optional[str] = None) -> Checkpoint:
    """Read one checkpoint file (any kind, or only `kind`; see `parse_checkpoint`)."""
    return parse_checkpoint(safe_torch_load(path), str(path), kind, state_dicts, what)
