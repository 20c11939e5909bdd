"""The settings of `rapid train-critic` (torch-free: the command line reads them without loading torch)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional


# Fields that may differ when a run is continued from train_state.pt (everything else must match).
RESUMABLE_FIELDS = frozenset({"out", "steps", "device", "eval_every", "save_every", "log_every"})


@dataclass
class IQLConfig:
    """Stage 2 hyper-parameters (offline-RL reference values unless documented above)."""

    buffer: str = ""  # replay buffer folder (`rapid build-buffer --out`)
    out: str = ""  # output folder: critic.pt, train_state.pt, losses.png, metrics.json
    steps: int = 20_000  # gradient steps (V and Q each once per step)
    batch_size: int = 256  # transitions per step
    lr: float = 3e-4  # Adam learning rate of V and of the twin Q
    gamma: float = 0.9  # discount per 0.1 s step (see the module docstring; 0.99 = offline-RL reference)
    expectile: float = 0.7  # τ of the expectile regression of V (0.5 = mean; → 1 = max over the data's actions)
    polyak: float = 0.005  # ρ of the target update φ⁻ ← (1 − ρ) φ⁻ + ρ φ
    v_target: str = "mean"  # how the twin target heads combine in L_V: "mean" (paper) or "min" (CORL)
    reward_scale: float = 1.0  # r is multiplied by this before the TD target
    grad_clip: Optional[float] = None  # max global grad norm per optimiser (None = no clipping)
    balance_sources: bool = True  # draw each batch 50/50 from log and teacher transitions
    alternatives_weight: float = 1.0  # weight of the TD loss of each state's alternative actions (0: executed only)
    alternatives_per_step: int = 8  # alternatives drawn (uniformly, with replacement) per state and step (0: all)
    bootstrap_time_limits: bool = True  # a rollout's last step is a time limit whose target bootstraps V(s) (not terminal)
    standardize_actions: bool = True  # standardise the critic's action features on the buffer's actions
    within_state_weight: float = 0.0  # weight of the within-state loss (Q − mean Q vs y − mean y over a state's actions)
    ranking_weight: float = 0.0  # weight of the pairwise ranking loss over each state's actions (0: off)
    ranking_temperature: float = 0.05  # Q difference per unit of the ranking loss's logistic (y is in [0, 1])
    ranking_margin: float = 0.005  # pairs whose targets differ by less are not ranked
    ranking_by_difference: bool = False  # weight each ranked pair by its target difference
    ego_dynamics: bool = False  # the critic reads the ego's speed, acceleration and yaw rate too (a buffer of format 3)
    interactions: bool = False  # the Q heads read each plan's clearances and lane margins too (a buffer of format 4)
    interaction_features: List[str] = field(default_factory=list)  # which plan interactions (empty: the first six)
    subscore_heads: List[str] = field(default_factory=list)  # scorer sub-scores given a head each (a v5 buffer)
    score: str = "q"  # what the critic ranks by (models.critic_scores.SCORES)
    progress_per_state: bool = False  # re-aggregate rewards with progress normalised over each state's actions (v5)
    held_out_fraction: float = 0.1  # scenarios held out for the ranking metric (0 = none)
    hidden_dim: int = 256  # critic width
    num_layers: int = 2  # critic depth (see CriticConfig)
    dropout: float = 0.0  # critic dropout
    state_embed_dim: int = 0  # width of the Q heads' state embedding (0: hidden_dim; small: a bottleneck)
    state_dropout: float = 0.0  # dropout on the state features the Q heads read
    eval_every: int = 1000  # steps between held-out evaluations
    save_every: int = 1000  # steps between training-state snapshots
    log_every: int = 50  # steps between loss-curve points
    seed: int = 0  # seed of initialisation, held-out split and batch sampling
    device: str = "cpu"  # training device

    def __post_init__(self) -> None:
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {self.expectile}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.polyak <= 1.0:
            raise ValueError(f"polyak must be in (0, 1], got {self.polyak}")
        if self.v_target not in ("mean", "min"):
            raise ValueError(f"v_target must be 'mean' or 'min', got {self.v_target!r}")
        if self.ranking_weight < 0 or self.ranking_temperature <= 0 or self.ranking_margin < 0:
            raise ValueError("ranking_weight and ranking_margin must be >= 0, ranking_temperature > 0")
        if self.interaction_features and not self.interactions:
            raise ValueError("interaction_features names plan interactions: it needs interactions")
        if self.subscore_heads and not self.interactions:
            raise ValueError("subscore_heads read the plan interactions: they need interactions")
        if self.score != "q" and not self.subscore_heads:
            raise ValueError(f"score {self.score!r} combines sub-score heads: name them (subscore_heads)")
        if self.steps < 0 or self.batch_size < 1:
            raise ValueError("steps must be >= 0 and batch_size >= 1")

    def identity(self) -> Dict[str, Any]:
        """Fields that must match to resume (steps may grow; device and cadences may change)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in RESUMABLE_FIELDS}
