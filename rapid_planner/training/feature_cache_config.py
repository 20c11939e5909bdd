"""The settings of `rapid cache-features` (torch-free: the command line reads them without loading torch)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CacheConfig:
    """What `rapid cache-features` builds."""

    model_config: str = "default"  # model preset (default | medium | small | tiny) or an args.json / checkpoint folder
    stride: int = 1  # keep every stride-th 0.1 s time bin of each log (with dedupe_interval_s 0 every stride-th iteration of each scenario)
    dedupe_interval_s: float = 0.1  # [s] steps of one log in the same time bin are one step (0: keep repeats)
    shard_steps: int = 500  # at most this many steps per shard file
    workers: int = 2  # parallel processes building shards (0 or 1: in this process)
    storage_dtype: str = "float32"  # on-disk dtype of the float32 tensors (float16: half the size; read as float32)

    def __post_init__(self) -> None:
        if self.stride < 1 or self.shard_steps < 1 or self.workers < 0 or self.dedupe_interval_s < 0 or \
                self.storage_dtype not in ("float32", "float16"):
            raise ValueError(f"invalid CacheConfig {self}")
