"""`rapid render-scenes`: bird's-eye pictures of RAPiD's K candidates, one scenario per picture, for the report.

    rapid render-scenes --data-root D --maps-root M --split test \
        --checkpoint ckpt --out results/scenes       # ckpt: a RAPiD bundle (teacher.pt, student.pt, critic.pt)

For each chosen scenario the `Scene` at `--iteration` is built, the policy plans once (K candidates from one seeded
`torch.Generator`, so the same seed gives the same candidates), and `OUT/<index:02d>_<scenario_type>.png` shows the
scene in the ego frame with all K candidates coloured by their critic value Q̄ and the selected one thick
(`rapid_planner.viz.save_scene_png`); the title is the scenario type and the chosen Q̄. `rapid report` shows the
pictures of `RESULTS/scenes/`.

Scenarios: the first `--per-type` of each `--scenario-types` (default: every type in the split), picked by the
reader's `ScenarioFilter` (`num_scenarios_per_type`), ordered by type (the order asked for, else alphabetical) and then
by time. Without a critic checkpoint the selection falls back to "random" (the pictures then have no Q̄ colours).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, List, Optional, Sequence, Union

import torch
from torch import Tensor

from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.features.ego_dynamics import ego_dynamics
from rapid_planner.viz import save_scene_png

PathLike = Union[str, "os.PathLike[str]"]
CHECKPOINT_NAMES = ("teacher", "student", "critic")


@dataclass
class SceneCandidates:
    """One planning step of the policy on one scene, on the CPU: what the picture draws."""

    candidates: Tensor  # [K, F, 4] clipped candidates, normalised action space (the policy's output)
    candidates_m: Tensor  # [K, F, 3] the same in metres / radians, ego frame (x, y, heading)
    q: Optional[Tensor]  # [K] Q̄ of every candidate (selection "critic"), else None
    index: int  # the selected candidate
    ego_plan: Tensor  # [F, 3] the policy's plan (= candidates_m[index])

    @property
    def chosen_q(self) -> Optional[float]:
        """Q̄ of the selected candidate (None without a critic)."""
        return None if self.q is None else float(self.q[self.index])


def plan_candidates(policy: Any, scene: Any, seed: int = 0, feature_config: Any = None) -> SceneCandidates:
    """Run `policy` (a `RAPiDPolicy`) once on `scene` with a fresh generator seeded `seed` → its K candidates.

    The candidates are turned into metres with the policy's own de-normalisation (`RAPiDPolicy.to_ego_plan`, the
    inverse of the teacher's state normaliser that produces `ego_plan`).
    """
    cfg = feature_config if feature_config is not None else FeatureConfig.from_model_config(policy.teacher.config)
    raw = build_features(scene, cfg)
    inputs = to_torch({k: v[None] for k, v in raw.items()}, policy.device)
    generator = torch.Generator(device="cpu").manual_seed(int(seed))  # CPU noise: the policy_step convention
    ego = torch.from_numpy(ego_dynamics(scene)[None]).to(policy.device)
    out = policy.plan(inputs, generator=generator, ego_dynamics=ego)
    candidates = out.candidates[0]
    candidates_m = policy.to_ego_plan(candidates)
    return SceneCandidates(candidates=candidates.detach().cpu().clone(),
                           candidates_m=candidates_m.detach().cpu().clone(),
                           q=None if out.q is None else out.q[0].detach().cpu().clone(),
                           index=int(out.index[0]), ego_plan=out.ego_plan[0].detach().cpu().clone())


def picture_name(index: int, scenario_type: str) -> str:
    """`<index:02d>_<scenario_type>.png` (characters other than letters, digits, '_', '-' become '_')."""
    safe = re.sub(r"[^A-Za-z0-9_-]", "_", scenario_type or "unknown")
    return f"{index:02d}_{safe}.png"


def picture_title(scenario_type: str, result: SceneCandidates, selection: str = "critic") -> str:
    """Scenario type + the chosen Q̄ (or the selection rule when there is no critic value)."""
    k = int(result.candidates.shape[0])
    if result.chosen_q is None:
        return f"{scenario_type}: K={k}, {selection} selection (no critic)"
    return rf"{scenario_type}: K={k}, chosen $\bar{{Q}}$ = {result.chosen_q:.3f}"


def render_scenes(dataset: Any, policy: Any, tokens_or_refs: Sequence[Any], out_dir: PathLike, iteration: int = 0,
                  seed: int = 0, radius: float = 60.0) -> List[Path]:
    """Render one picture per scenario (tokens or `ScenarioRef`s of `dataset`, a `NuPlanDataset`) into `out_dir`.

    Each scenario's `Scene` at `iteration` is planned once by `policy` (`plan_candidates`, generator seeded `seed`
    for every scenario) and written as `out_dir/<index:02d>_<scenario_type>.png`. Returns the paths in order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    feature_config = FeatureConfig.from_model_config(policy.teacher.config)
    selection = getattr(getattr(policy, "config", None), "selection", "critic")
    paths: List[Path] = []
    for i, item in enumerate(tokens_or_refs):
        ref = dataset.scenario(item) if isinstance(item, str) else item
        scene = dataset.build_scene(ref, iteration)
        scenario_type = getattr(ref, "scenario_type", "") or scene.scenario_type or "unknown"
        result = plan_candidates(policy, scene, seed=seed, feature_config=feature_config)
        path = out / picture_name(i, scenario_type)
        save_scene_png(path, scene, candidates_m=result.candidates_m.numpy(), selected=result.index,
                       q=None if result.q is None else result.q.numpy(), radius=radius,
                       title=picture_title(scenario_type, result, selection))
        paths.append(path)
    return paths


def order_by_type(scenarios: Iterable[Any], scenario_types: Optional[Sequence[str]] = None) -> List[Any]:
    """Scenarios grouped by type (the order of `scenario_types`, else alphabetical), by time within a type."""
    scenarios = list(scenarios)
    types = list(dict.fromkeys(scenario_types)) if scenario_types else sorted({s.scenario_type for s in scenarios})
    rank = {t: i for i, t in enumerate(types)}
    kept = [s for s in scenarios if s.scenario_type in rank]
    return sorted(kept, key=lambda s: (rank[s.scenario_type], s.timestamp_us, s.token))


__all__ = ["SceneCandidates", "plan_candidates", "picture_name", "picture_title", "render_scenes", "order_by_type"]
