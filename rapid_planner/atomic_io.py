"""Atomic file writes: a temporary file in the target folder, fsync, then `os.replace`.

An interrupted write (Ctrl-C, OOM, a killed worker) leaves the previous file — or nothing — never half a file, so
resumable stages can trust every file they find. Used by checkpoints, caches, replay shards and training state.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Union

import torch

PathLike = Union[str, "os.PathLike[str]"]


def atomic_write(path: PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call `write(binary_file)` on a temporary file beside `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_torch_save(obj: Any, path: PathLike) -> Path:
    """`torch.save(obj, path)`, atomically."""
    return atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: PathLike, data: Any, **dumps_kwargs: Any) -> Path:
    """Write JSON atomically (`dumps_kwargs` go to `json.dumps`, default indent 1)."""
    dumps_kwargs.setdefault("indent", 1)
    return atomic_write_text(path, json.dumps(data, **dumps_kwargs))
