"""Selection "pdm": RAPiD's K candidates ranked at run time by the modified PDM scorer (PDM-Closed style).

    step = load_rapid_step(teacher, student, selection="pdm", scene_selector=pdm_selector())
    out = step.plan(scenes)          # out.index: argmax_k S_PDM(scene, a_k); out.scores: [B, K] the scores

The student draws its K candidates as for every selection (`deploy.RAPiDPolicy`); each is then tracked and scored
on its scene by `pdm_scorer.score` (the replay buffer's reward: the Diffusion-ES weights, progress normalised over
the K candidates as PDM-Closed does) and the best is driven. Two rules differ from the reward
(`config.run_time_selection`), both against drifting off the road, which the reward's binary 4-s drivable-area check
lets a pick do: when every candidate leaves the drivable area within the horizon the candidate that stays on longest
scores DA 1 and the others their share of its steps (the reward calls them all compliant), and the distance to the
route centerline is a multiplier (Diffusion-ES's optional [LANE] term); `DeployConfig.pdm_rules = "reward"` scores
with the reward's rules instead (`SCORER_RULES`). It is the upper bound of any learned ranking of those candidates
(the critic of Stage 2 is trained on the buffer's reward: the reward's rules by default, these with
`rapid build-buffer --scorer run_time`) and a planner of its own, at the cost of the scorer's run time (`pdm_ms` in
the step's timings).

The scorer needs the `Scene` (map, objects, lights), which the feature-level policy never sees, so the pick is made
here, in the scoring layer, and handed to the step as its `scene_selector`. Selection "cascade" uses the same
selector on the critic's `DeployConfig.cascade_top` best candidates only (progress normalised over those), which
costs a few plans' scoring instead of K.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from rapid_planner.data.scene import Scene
from rapid_planner.geometry.frames import ego_to_global
from rapid_planner.policy.deploy_config import SCENE_SELECTIONS
from rapid_planner.scoring.config import SCORERS, ScorerConfig, run_time_selection
from rapid_planner.scoring.observation import Observation, build_observation
from rapid_planner.scoring.pdm_scorer import ScoreResult, score_states, simulate_candidates


def pdm_scores(scene: Scene, ego_candidates: np.ndarray, config: Optional[ScorerConfig] = None,
               progress_reference: Optional[int] = None) -> np.ndarray:
    """The modified PDM score [K] of one scene's ego-frame candidates [K, F, 3] (scored together; progress over the
    set, or against candidate `progress_reference` as `pdm_scorer.score` has it)."""
    return CandidateScoring(scene, ego_candidates, config).scores(progress_reference=progress_reference)


class CandidateScoring:
    """One scene's ego-frame candidates [K, F, 3] tracked once (`pdm_scorer.simulate_candidates`), then scored as any
    set of them: progress over that set or against one of its plans, agents forecast as deployed or as the log moved
    them (`ScorerConfig.forecast`; "log" is hindsight, for diagnostics only). Every score equals `pdm_scores` of the
    same set; the tracking, which dominates the cost, is done once."""

    def __init__(self, scene: Scene, ego_candidates: np.ndarray, config: Optional[ScorerConfig] = None):
        self.scene, self.config = scene, config or ScorerConfig()
        glob = torch.as_tensor(ego_to_global(np.asarray(ego_candidates, dtype=np.float64), scene.ego.current))
        if not torch.isfinite(glob).all():
            raise ValueError(f"scene {scene.token!r}: candidates contain non-finite values")
        self.states = simulate_candidates(scene, glob, self.config)  # [K, T, 11]
        self._observations: Dict[str, Observation] = {}

    def result(self, subset=slice(None), progress_reference: Optional[int] = None,
               forecast: Optional[str] = None) -> ScoreResult:
        """The scorer's result of the candidates `subset` (a slice or indices) scored as one set; `progress_reference`
        indexes into the subset; `forecast` overrides the config's."""
        config = replace(self.config, forecast=forecast) if forecast else self.config
        if config.forecast not in self._observations:
            self._observations[config.forecast] = build_observation(self.scene, config, self.states.device)
        return score_states(self.states[subset], self._observations[config.forecast], config,
                            progress_reference=progress_reference)

    def scores(self, subset=slice(None), progress_reference: Optional[int] = None,
               forecast: Optional[str] = None) -> np.ndarray:
        """`result(...).total` as float64 numpy [len(subset)]."""
        return self.result(subset, progress_reference, forecast).total.detach().to("cpu", torch.float64).numpy()


def pdm_selector(config: Optional[ScorerConfig] = None):
    """A `scene_selector` for `RAPiDStep`: per scene, the candidate with the highest modified PDM score (the first
    of equal best ones); `config` defaults to `config.run_time_selection()` (module docstring)."""
    config = config or run_time_selection()

    def select(scenes: Sequence[Scene], ego_candidates: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        if len(scenes) != len(ego_candidates):
            raise ValueError(f"pdm selection: {len(scenes)} scenes but {len(ego_candidates)} candidate sets")
        scores = np.stack([pdm_scores(s, c, config) for s, c in zip(scenes, ego_candidates)])
        return scores.argmax(axis=1).astype(np.int64), scores
    return select


# `DeployConfig.pdm_rules` → scorer settings, by their names in `SCORERS` ("reward": the buffer's default reward)
SCORER_RULES = {"run_time": SCORERS["run_time"], "reward": SCORERS["diffusion_es"]}


def scene_selector_for(selection: str, rules: str):
    """The `scene_selector` a RAPiD step needs for `selection` ("pdm", and "cascade" on the critic's best; None for
    the selections the policy makes itself);
    `rules`: the scorer's, a name of `SCORER_RULES` (`DeployConfig.pdm_rules`)."""
    if rules not in SCORER_RULES:
        raise ValueError(f"pdm rules must be one of {sorted(SCORER_RULES)}, got {rules!r}")
    return pdm_selector(SCORER_RULES[rules]()) if selection in SCENE_SELECTIONS else None


__all__ = ["pdm_scores", "CandidateScoring", "pdm_selector", "scene_selector_for", "SCORER_RULES"]
