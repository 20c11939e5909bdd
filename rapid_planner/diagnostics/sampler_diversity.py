"""`rapid diagnose teacher` / `student`: diversity and best-of-K headroom of a sampler's K plans on held-out scenes.

    rapid diagnose teacher --checkpoint checkpoints/synthetic-small --data-root D --maps-root D/maps \
        --split test --temperatures 0.5 1.0 --out results/diagnose/teacher
    rapid diagnose student --checkpoint checkpoints/synthetic-small --data-root D --maps-root D/maps --out …

For each chosen scene (iteration `iteration` of the first `per_type` scenarios of every type) the sampler draws K
plans from one seeded generator, and the table reports, as mean ± standard error over scenes:
- spread: `diversity.cross_sample_spread` (m);
- oracle gain: best minus mean PDM score of the K plans (`scoring.pdm_scorer.score`, the Diffusion-ES weights the
  replay buffer uses), with the mean and best scores beside it;
- disagreement of the manoeuvre labels (path, stop, junction and any; `diversity.manoeuvre_disagreement`);
- ADE / FDE to the expert's 8 s future, of the average sample and of the closest one (minADE);
- for a policy with a selection rule (`rapid diagnose student`): the score of the candidate it picks, and that
  minus the mean (what the selection buys of the oracle gain);
- the PDM sub-scores (NC, DAC, DDC, TTC, EP, comfort) of the candidates (mean) and of the picked one;
- roughness (`diversity.roughness`, m/s²) of the candidates and of the picked one; the expert's 8 s future is a
  row of its own (`expert_draw`: one plan, its roughness and PDM score);
- with `displacement_reference`, how far each sampler's plans lie from that sampler's plans drawn from the same
  seed (`moved_m`: for RAPiD at NFE 2 against NFE 1, what the second step changes).
The teacher's temperature scales its initial noise: x_T = (current, temperature · z), 0.5 being the official
sampler's (`teacher_sampling.NOISE_SCALE`).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from rapid_planner.data.scenarios import ScenarioFilter
from rapid_planner.data.scene import Scene
from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
from rapid_planner.diagnostics import diversity
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.diffusion.teacher_sampling import NOISE_SCALE
from rapid_planner.geometry.frames import ego_to_global, global_to_ego
from rapid_planner.policy.policy_step import TeacherStep
from rapid_planner.policy.deploy_config import SCENE_SELECTIONS
from rapid_planner.scoring.pdm_scorer import score
from rapid_planner.scoring.pdm_selection import scene_selector_for

# draw(scene, generator) -> (ego-frame plans [K, F, 3] of the one scene, the index a selection rule picks or None)
Draw = Callable[[Scene, torch.Generator], Tuple[np.ndarray, Optional[int]]]
SUB_SCORES = {"nc": "no_collision", "dac": "drivable_area", "ddc": "driving_direction", "ttc": "ttc", "ep": "progress",
              "comfort": "comfort"}  # short name -> `ScoreResult` field
METRICS = ("spread_m", "oracle_gain", "score_mean", "score_best", "score_chosen", "chosen_gain",
           *(f"{k}_mean" for k in SUB_SCORES), *(f"{k}_chosen" for k in SUB_SCORES), "roughness_mps2",
           "roughness_chosen_mps2", "moved_m", "disagree_path", "disagree_stop", "disagree_junction", "disagree_any",
           "ade_mean_m", "min_ade_m", "fde_mean_m")


def teacher_draw(step: TeacherStep, k: int, temperature: float) -> Draw:
    """K teacher plans of one scene at `temperature` (features once, repeated along the batch)."""
    def draw(scene: Scene, generator: torch.Generator) -> np.ndarray:
        raw = step.features([scene])
        raw = {name: t.expand(k, *t.shape[1:]).contiguous() for name, t in raw.items()}
        noise = step.teacher.noise(k, generator) * (temperature / NOISE_SCALE)
        return step.teacher.plan(raw, noise=noise).detach().to("cpu", torch.float64).numpy(), None
    return draw


def expert_draw() -> Draw:
    """The expert's 8 s future of the scene as one plan (ego frame)."""
    def draw(scene: Scene, generator: torch.Generator) -> Tuple[np.ndarray, Optional[int]]:
        if scene.ego_future is None:
            raise ValueError(f"scene {scene.token!r} has no expert future")
        return global_to_ego(scene.ego_future.rear_axle, scene.ego.current)[None], 0
    return draw


def policy_draw(policy: Any) -> Draw:
    """The K candidates of a `RAPiDPolicy` step (student samples, one batched pass) and the one its selection
    rule picks (the critic's argmax, a random one, the PDM scorer's best, or the single candidate)."""
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
    from rapid_planner.features.ego_dynamics import ego_dynamics

    cfg = FeatureConfig.from_model_config(policy.teacher.config)

    def draw(scene: Scene, generator: torch.Generator) -> Tuple[np.ndarray, Optional[int]]:
        raw = build_features(scene, cfg)
        ego = torch.from_numpy(ego_dynamics(scene)[None]).to(policy.device)
        out = policy.plan(to_torch({k: v[None] for k, v in raw.items()}, policy.device), generator=generator,
                          ego_dynamics=ego)
        plans = policy.to_ego_plan(out.candidates[0]).detach().to("cpu", torch.float64).numpy()
        if policy.config.selection in SCENE_SELECTIONS:  # "pdm": ranked on the scene, as `RAPiDStep` does
            select = scene_selector_for(policy.config.selection, policy.config.pdm_rules)
            return plans, int(select([scene], plans[None])[0][0])
        return plans, int(out.index[0])
    return draw


def scene_row(scene: Scene, plans: np.ndarray, chosen: Optional[int] = None) -> Dict[str, float]:
    """Every metric of one scene's K ego-frame plans [K, F, 3] (and of the one a selection rule picked)."""
    glob = np.stack([ego_to_global(p, scene.ego.current) for p in plans])
    result = score(scene, torch.as_tensor(glob))
    s = result.total.detach().to("cpu", torch.float64).numpy()
    row = {"spread_m": diversity.cross_sample_spread(plans), "oracle_gain": diversity.oracle_gain(s),
           "score_mean": float(s.mean()), "score_best": float(s.max()),
           "roughness_mps2": diversity.roughness(plans)}
    subs = {k: getattr(result, f).detach().to("cpu", torch.float64).numpy() for k, f in SUB_SCORES.items()}
    row.update({f"{k}_mean": float(v.mean()) for k, v in subs.items()})
    if chosen is not None:
        row.update({"score_chosen": float(s[chosen]), "chosen_gain": float(s[chosen] - s.mean()),
                    "roughness_chosen_mps2": diversity.roughness(plans[chosen:chosen + 1])})
        row.update({f"{k}_chosen": float(v[chosen]) for k, v in subs.items()})
    dis = diversity.manoeuvre_disagreement(plans, glob, scene.map.intersections, scene.ego.current)
    row.update({f"disagree_{k}": v for k, v in dis.items()})
    if scene.ego_future is not None:
        fut = scene.ego_future.rear_axle[:, :2]
        n = min(len(fut), glob.shape[1])
        err = np.linalg.norm(glob[:, :n, :2] - fut[None, :n], axis=-1)  # [K, n]
        ade = err.mean(1)
        row.update({"ade_mean_m": float(ade.mean()), "min_ade_m": float(ade.min()), "fde_mean_m": float(err[:, -1].mean())})
    return row


def summarize(rows: Sequence[Dict[str, float]], metrics: Sequence[str] = METRICS) -> Dict[str, Dict[str, float]]:
    """mean, standard error, max and count over scenes of every metric (finite values only)."""
    out = {}
    for m in metrics:
        v = np.array([r[m] for r in rows if m in r and np.isfinite(r[m])])
        if len(v):
            out[m] = {"mean": float(v.mean()), "se": float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0,
                      "max": float(v.max()), "n": int(len(v))}
    return out


def scenario_filter(cfg: DiagnoseConfig) -> ScenarioFilter:
    """Which scenarios of the split a diagnose reads."""
    return ScenarioFilter(num_scenarios_per_type=cfg.per_type, limit_total_scenarios=cfg.max_scenarios)


def load_scenes(data_root: str, maps_root: str, cfg: DiagnoseConfig) -> List[Scene]:
    """The diagnosed scenes, each with the expert's 8 s future."""
    dataset = NuPlanDataset(data_root, maps_root, cfg.split, scenario_filter=scenario_filter(cfg),
                            config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))
    if not dataset.scenarios:
        raise SystemExit(f"rapid diagnose: no scenarios in split {cfg.split!r} of {data_root}")
    return [dataset.build_scene(s, cfg.iteration) for s in dataset.scenarios]


def run(draws: Dict[str, Draw], scenes: Sequence[Scene], seed: int, progress: bool = True,
        displacement_reference: Optional[Dict[str, str]] = None) -> Dict[str, List[Dict[str, float]]]:
    """Per sampler name, one row per scene (each scene's generator seeded `seed`: every sampler sees the same noise).
    `displacement_reference` maps a sampler to another (drawn before it) whose plans of the same seed it is
    compared with (`moved_m`)."""
    from tqdm import tqdm

    reference = displacement_reference or {}
    rows: Dict[str, List[Dict[str, float]]] = {name: [] for name in draws}
    for scene in tqdm(scenes, desc="diagnose", unit="scene", disable=not progress):
        drawn: Dict[str, np.ndarray] = {}
        for name, draw in draws.items():
            plans, chosen = draw(scene, torch.Generator().manual_seed(seed))
            drawn[name] = plans
            row = scene_row(scene, plans, chosen)
            if name in reference:
                row["moved_m"] = diversity.mean_displacement(plans, drawn[reference[name]])
            row.update({"scenario_token": scene.scenario_token, "scenario_type": scene.scenario_type,
                        "map_name": scene.map_name})
            rows[name].append(row)
    return rows


def markdown_table(summaries: Dict[str, Dict[str, Dict[str, float]]], title: str,
                   metrics: Optional[Sequence[str]] = None, heading: bool = True) -> str:
    """One row per sampler: mean ± s.e. of each metric (`metrics`: the columns, default every one present)."""
    cols = [m for m in (metrics or METRICS) if any(m in s for s in summaries.values())]
    lines = ([f"## {title}", ""] if heading else []) + ["| sampler | scenes | " + " | ".join(cols) + " |",
                                                         "|---|---|" + "---|" * len(cols)]
    for name, s in summaries.items():
        n = max((v["n"] for v in s.values()), default=0)
        cells = [f"{s[m]['mean']:.3f} ± {s[m]['se']:.3f}" if m in s else "—" for m in cols]
        lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write(out: Path, cfg: DiagnoseConfig, rows: Dict[str, List[Dict[str, float]]], title: str,
          source: Dict[str, str]) -> Dict[str, Dict[str, Dict[str, float]]]:
    """out/diagnose.json (config, per-scene rows, summaries) and out/diagnose.md."""
    out.mkdir(parents=True, exist_ok=True)
    summaries = {name: summarize(r) for name, r in rows.items()}
    (out / "diagnose.json").write_text(json.dumps({"config": asdict(cfg), "source": source, "summary": summaries,
                                                   "rows": rows}, indent=1))
    (out / "diagnose.md").write_text(markdown_table(summaries, title))
    return summaries
