"""Selection "pdm": RAPiD's K candidates ranked at run time by the modified PDM scorer (PDM-Closed style).

    step = load_rapid_step(teacher, student, selection="pdm", scene_selector=pdm_selector())
    out = step.plan(scenes)          # out.index: argmax_k S_PDM(scene, a_k); out.scores: [B, K] the scores

The student draws its K candidates as for every selection (`deploy.RAPiDPolicy`); each is then tracked and scored
on its scene by `pdm_scorer.score` (the replay buffer's reward: the Diffusion-ES weights, progress normalised over
the K candidates as PDM-Closed does) and the best is driven. It is the upper bound of any learned ranking of those
candidates (the critic of Stage 2 is trained to approximate exactly this score) and a planner of its own, at the cost
of the scorer's run time (`pdm_ms` in the step's timings).

The scorer needs the `Scene` (map, objects, lights), which the feature-level policy never sees, so the pick is made
here, in the scoring layer, and handed to the step as its `scene_selector`.
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np
import torch

from rapid_planner.data.scene import Scene
from rapid_planner.geometry.frames import ego_to_global
from rapid_planner.scoring.config import ScorerConfig
from rapid_planner.scoring.pdm_scorer import aggregate, score

def pdm_scores(scene: Scene, ego_candidates: np.ndarray, config: Optional[ScorerConfig] = None,
               progress_reference: Optional[int] = None) -> np.ndarray:
    """The modified PDM score [K] of one scene's ego-frame candidates [K, F, 3] (scored together; progress over the
    set, or against candidate `progress_reference` as `pdm_scorer.score` has it)."""
    glob = ego_to_global(np.asarray(ego_candidates, dtype=np.float64), scene.ego.current)
    return score(scene, torch.as_tensor(glob), config, progress_reference=progress_reference).total.detach().to(
        "cpu", torch.float64).numpy()


def pdm_scores_both_ways(scene: Scene, ego_candidates: np.ndarray, reference: int,
                         config: Optional[ScorerConfig] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(`pdm_scores` with progress over the set, with progress against candidate `reference`) of one scene's
    candidates, simulated and scored once and aggregated twice (`pdm_scorer.aggregate`)."""
    config = config or ScorerConfig()
    glob = ego_to_global(np.asarray(ego_candidates, dtype=np.float64), scene.ego.current)
    r = score(scene, torch.as_tensor(glob), config)
    against = aggregate(r.multiplicative, r.progress_raw, r.ttc, r.comfort, r.lane_following, r.proximity, config,
                        progress_reference=reference)[1]
    return tuple(x.detach().to("cpu", torch.float64).numpy() for x in (r.total, against))


def pdm_selector(config: Optional[ScorerConfig] = None):
    """A `scene_selector` for `RAPiDStep`: per scene, the candidate with the highest modified PDM score (the first
    of equal best ones)."""
    def select(scenes: Sequence[Scene], ego_candidates: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        if len(scenes) != len(ego_candidates):
            raise ValueError(f"pdm selection: {len(scenes)} scenes but {len(ego_candidates)} candidate sets")
        scores = np.stack([pdm_scores(s, c, config) for s, c in zip(scenes, ego_candidates)])
        return scores.argmax(axis=1).astype(np.int64), scores
    return select


def scene_selector_for(selection: str, config: Optional[ScorerConfig] = None):
    """The `scene_selector` a RAPiD step needs for `selection` (None for the selections the policy makes itself)."""
    return pdm_selector(config) if selection == "pdm" else None


__all__ = ["pdm_scores", "pdm_scores_both_ways", "pdm_selector", "scene_selector_for"]
