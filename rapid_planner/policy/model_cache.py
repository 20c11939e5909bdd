"""One copy of each model per process: a small cache keyed by (what, checkpoint path(s), device).

nuplan-devkit builds a new planner object for every scenario, and a ray or thread-pool worker runs many scenarios in
one process; loading the network once per process (not once per scenario) keeps start-up and memory flat. The cache
is thread-safe (`single_machine_thread_pool` initialises planners from several threads) and bounded: the least
recently used entry is dropped when more than `MAX_ENTRIES` models are alive.

This module never imports nuplan-devkit.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Hashable, Optional, Tuple

MAX_ENTRIES = 4  # models kept alive per process (a sweep over a few checkpoints stays cached)

_CACHE: "OrderedDict[Hashable, Any]" = OrderedDict()
_LOCK = threading.RLock()  # re-entrant: a loader may fetch a cached part (RAPiD its teacher)


def resolve_device(device: Optional[str]) -> str:
    """`"auto"` / None → "cuda" when torch sees a GPU (ray sets CUDA_VISIBLE_DEVICES per task), else "cpu"."""
    import torch

    if device is None or str(device).lower() == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    device = str(device)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} was asked for, but torch sees no CUDA device "
                           "(with ray, set number_of_gpus_allocated_per_simulation > 0 or use device=auto)")
    return device


def path_key(path: Any) -> str:
    """A cache key for a checkpoint path (absolute, so two spellings of one file share the entry)."""
    return str(Path(str(path)).expanduser().resolve())


def cached(key: Tuple[Hashable, ...], load: Callable[[], Any]) -> Any:
    """The cached value of `key`, loading it with `load()` (under the lock, so once per process) when absent."""
    with _LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
        value = load()
        _CACHE[key] = value
        while len(_CACHE) > MAX_ENTRIES:
            _CACHE.popitem(last=False)
        return value


def clear() -> None:
    """Drop every cached model (tests; freeing GPU memory)."""
    with _LOCK:
        _CACHE.clear()


def size() -> int:
    """Number of cached models."""
    with _LOCK:
        return len(_CACHE)
