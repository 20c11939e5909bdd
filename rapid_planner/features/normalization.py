"""Observation and state normalisers with the official DiffusionPlanner semantics.

- `ObservationNormalizer`: per feature key, `(x - mean) / std` over the last axis; a row whose raw values are all
  exactly zero (a padded slot or point) stays exactly zero. `inverse` is `x * std + mean` with the same rule applied
  to the normalised rows (as the official code does). Keys without statistics (e.g. the boolean
  `lanes_has_speed_limit`) pass through unchanged.
- `StateNormalizer`: the decoded joint trajectories [B, P, T, 4] (x, y, cos, sin) per agent slot P, no masking.

`ego_plan_in_metres` / `ego_plan_normalised` convert one agent slot's plans between that normalised space and the
ego frame in metres and radians (x, y, ψ): the one place where the deployed policy, the critic and the replay
buffer turn a plan from one into the other.

Both normalisers are built from the checkpoint's `args.json` dicts (`from_dict`), serialise back with `to_dict`, and
run on any device / float dtype (statistics are cached per device and dtype).
"""
from __future__ import annotations

from typing import Dict, Mapping, Optional, Sequence, Tuple

import torch

from rapid_planner.geometry.angles import xycs_from_xyh, xyh_from_xycs

Stats = Tuple[torch.Tensor, torch.Tensor]

# The repository defaults of the official code (a checkpoint's args.json takes precedence).
_POS_STD = [20.0, 20.0]
DEFAULT_OBSERVATION_STATS: Dict[str, Dict[str, list]] = {
    "ego_current_state": {"mean": [10.0] + [0.0] * 9, "std": _POS_STD + [1.0, 1.0] + [20.0] * 4 + [1.0, 1.0]},
    "neighbor_agents_past": {"mean": [10.0] + [0.0] * 10, "std": _POS_STD + [1.0, 1.0] + [20.0] * 4 + [1.0] * 3},
    "static_objects": {"mean": [10.0] + [0.0] * 9, "std": _POS_STD + [1.0, 1.0, 20.0, 20.0] + [1.0] * 4},
    "lanes": {"mean": [10.0] + [0.0] * 11, "std": [20.0] * 8 + [1.0] * 4},
    "lanes_speed_limit": {"mean": [0.0], "std": [20.0]},
    "route_lanes": {"mean": [10.0] + [0.0] * 11, "std": [20.0] * 8 + [1.0] * 4},
    "route_lanes_speed_limit": {"mean": [0.0], "std": [20.0]},
}
DEFAULT_STATE_MEAN = [10.0, 0.0, 0.0, 0.0]  # x, y, cos, sin of every agent slot
DEFAULT_STATE_STD = [20.0, 20.0, 1.0, 1.0]


def _as_stats(name: str, mean, std) -> Stats:
    mean_t = torch.as_tensor(mean, dtype=torch.float32)
    std_t = torch.as_tensor(std, dtype=torch.float32)
    if mean_t.shape != std_t.shape:
        raise ValueError(f"normaliser '{name}': mean shape {tuple(mean_t.shape)} != std shape {tuple(std_t.shape)}")
    if not torch.isfinite(mean_t).all() or not torch.isfinite(std_t).all():
        raise ValueError(f"normaliser '{name}': mean / std contain NaN or inf")
    if (std_t == 0).any():
        raise ValueError(f"normaliser '{name}': std contains zeros")
    return mean_t, std_t


class _Cache:
    """Statistics moved to a (device, dtype) once."""

    def __init__(self) -> None:
        self._cache: Dict[tuple, object] = {}

    def get(self, key: tuple, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]


def _is_zero_row(x: torch.Tensor) -> torch.Tensor:
    return ~(x != 0).any(dim=-1, keepdim=True)


def ego_plan_in_metres(a: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Normalised plans [..., T, 4] (x, y, cos ψ, sin ψ of one slot, `mean` / `std` [4]) -> [..., T, 3] x, y (m) and
    ψ = atan2(sin, cos) (rad)."""
    return xyh_from_xycs(a * std.to(a.device, a.dtype) + mean.to(a.device, a.dtype))


def ego_plan_normalised(plan: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """The inverse of `ego_plan_in_metres`: plans [..., T, 3] (m, rad) -> normalised [..., T, 4]."""
    return (xycs_from_xyh(plan) - mean.to(plan.device, plan.dtype)) / std.to(plan.device, plan.dtype)


class ObservationNormalizer:
    """Per-feature-key affine normalisation; all-zero rows stay zero."""

    def __init__(self, stats: Mapping[str, Mapping[str, Sequence]]):
        self._stats: Dict[str, Stats] = {}
        for name, entry in stats.items():
            if not isinstance(entry, Mapping) or set(entry) != {"mean", "std"}:
                raise ValueError(f"normaliser '{name}': expected a dict with exactly 'mean' and 'std', got {entry!r:.80}")
            self._stats[name] = _as_stats(name, entry["mean"], entry["std"])
        self._cache = _Cache()

    @classmethod
    def from_dict(cls, d: Mapping[str, Mapping[str, Sequence]]) -> "ObservationNormalizer":
        """From the `observation_normalizer` entry of an official args.json."""
        return cls(d)

    @classmethod
    def default(cls) -> "ObservationNormalizer":
        """The official repository defaults (a checkpoint's own statistics take precedence)."""
        return cls(DEFAULT_OBSERVATION_STATS)

    def to_dict(self) -> Dict[str, Dict[str, list]]:
        return {k: {"mean": m.tolist(), "std": s.tolist()} for k, (m, s) in self._stats.items()}

    @property
    def keys(self) -> Tuple[str, ...]:
        return tuple(self._stats)

    def _on(self, x: torch.Tensor) -> Dict[str, Stats]:
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return self._cache.get(
            (x.device, dtype), lambda: {k: (m.to(x.device, dtype), s.to(x.device, dtype)) for k, (m, s) in self._stats.items()}
        )

    def _apply(self, data: Mapping[str, torch.Tensor], inverse: bool) -> Dict[str, torch.Tensor]:
        out = dict(data)
        if not data:
            return out
        stats = self._on(next(iter(data.values())))
        for name, (mean, std) in stats.items():
            if name not in data:
                continue
            x = data[name]
            if x.shape[-1] != mean.shape[-1]:
                raise ValueError(f"feature '{name}': last axis {x.shape[-1]} != normaliser width {mean.shape[-1]}")
            y = x * std + mean if inverse else (x - mean) / std
            out[name] = torch.where(_is_zero_row(x), torch.zeros((), dtype=y.dtype, device=y.device), y)
        return out

    def normalize(self, data: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Raw feature dict -> normalised copy (unknown keys pass through)."""
        return self._apply(data, inverse=False)

    __call__ = normalize

    def inverse(self, data: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Normalised feature dict -> raw copy (rows that are all zero stay zero)."""
        return self._apply(data, inverse=True)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ObservationNormalizer) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"ObservationNormalizer(keys={list(self._stats)})"


class StateNormalizer:
    """Affine normalisation of joint trajectories [..., P, T, 4] with per-slot statistics of shape [P, 1, 4]."""

    def __init__(self, mean: Sequence, std: Sequence):
        self.mean, self.std = _as_stats("state_normalizer", mean, std)
        if self.mean.dim() != 3 or self.mean.shape[1] != 1:
            raise ValueError(f"state_normalizer: expected mean / std of shape [P, 1, D], got {tuple(self.mean.shape)}")
        self._cache = _Cache()

    @classmethod
    def from_dict(cls, d: Mapping[str, Sequence]) -> "StateNormalizer":
        """From the `state_normalizer` entry of an official args.json ({"mean": [P][1][4], "std": ...})."""
        if not isinstance(d, Mapping) or set(d) != {"mean", "std"}:
            raise ValueError("state_normalizer: expected a dict with exactly 'mean' and 'std'")
        return cls(d["mean"], d["std"])

    @classmethod
    def default(cls, predicted_neighbor_num: int = 10) -> "StateNormalizer":
        P = 1 + predicted_neighbor_num
        return cls([[DEFAULT_STATE_MEAN]] * P, [[DEFAULT_STATE_STD]] * P)

    def to_dict(self) -> Dict[str, list]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @property
    def num_agents(self) -> int:
        return self.mean.shape[0]

    def _on(self, x: torch.Tensor) -> Stats:
        P = x.shape[-3]
        if P != self.num_agents:
            raise ValueError(f"state_normalizer has {self.num_agents} agent slots, the trajectories have {P}")
        return self._cache.get((x.device, x.dtype), lambda: (self.mean.to(x.device, x.dtype), self.std.to(x.device, x.dtype)))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._on(x)
        return (x - mean) / std

    __call__ = normalize

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._on(x)
        return x * std + mean

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StateNormalizer) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"StateNormalizer(agents={self.num_agents})"


def normalizers_from_args(args: Mapping[str, object],
                          predicted_neighbor_num: Optional[int] = None) -> Tuple[ObservationNormalizer, StateNormalizer]:
    """Both normalisers from an official args.json dict (keys `observation_normalizer`, `state_normalizer`)."""
    obs = ObservationNormalizer.from_dict(args["observation_normalizer"])  # type: ignore[arg-type]
    state = StateNormalizer.from_dict(args["state_normalizer"])  # type: ignore[arg-type]
    if predicted_neighbor_num is not None and state.num_agents != 1 + predicted_neighbor_num:
        raise ValueError(
            f"state_normalizer has {state.num_agents} agent slots but predicted_neighbor_num + 1 = "
            f"{1 + predicted_neighbor_num}"
        )
    return obs, state
