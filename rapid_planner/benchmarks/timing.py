"""What the latency benchmarks share: a device sync before each clock reading, and per-stage medians."""
from __future__ import annotations

import statistics
from typing import Callable, Dict, List

import torch


def device_sync(device: torch.device) -> Callable[[], None]:
    """A function that waits for the device's queued work (CUDA), or does nothing (CPU)."""
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def medians(rows: List[Dict[str, float]]) -> Dict[str, float]:
    """Median of every key over rows of per-stage milliseconds."""
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}
