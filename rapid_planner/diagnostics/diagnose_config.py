"""Settings of `rapid diagnose …` (a light module: the CLI parser imports it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional


@dataclass
class DiagnoseConfig:
    """Which scenes, how many samples, which temperatures."""

    split: str = "test"  # split folder of the scenes (test_heldout: the town kept out of training)
    per_type: int = 3  # scenarios per scenario type (the first in time order)
    max_scenarios: Optional[int] = 64  # at most this many scenes in all
    iteration: int = 0  # scenario iteration planned at
    num_samples: int = 32  # K, plans drawn per scene
    temperatures: List[float] = field(default_factory=lambda: [0.5, 1.0])  # teacher noise scales (0.5: official)
    seed: int = 0  # seed of each scene's noise stream
    nfe_sweep: List[int] = field(default_factory=lambda: [1, 2, 4])  # student: NFEs compared (same noise per scene)
    fit_samples: int = 256  # student: cache samples of the loss-floor table (with --cache)
