"""What the critic's pick does differently from PDM selection's, open loop (stop 37, issue 18).

    python results/critic/five-town-v9/pick_reach.py --out results/critic/five-town-v9/pick_reach.json

On the 48 held-out val scenes of the stop-36 diagnose (iteration 0; the deployed 32 candidates drawn as
`rapid diagnose critic` draws them), three picks: the shipped critic's, the reward's (`ScorerConfig()`, what PDM
selection ran with until stop 36) and the run-time scorer's (`config.run_time_selection()`). Per pick: its tracked
rollout's mean distance to the route centerline over 4 s (the scorer's [LANE] term) and its reach (ego-frame x at
4 s). Paired differences over the scenes, mean ± standard error.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
from rapid_planner.diagnostics.critic_ranking import candidate_sets
from rapid_planner.policy.policy_step import load_rapid_step
from rapid_planner.scoring.config import ScorerConfig, run_time_selection
from rapid_planner.scoring.pdm_selection import CandidateScoring

HORIZON = 40  # poses of the scored 4 s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--diagnose", default="results/critic/five-town-v8/diagnose-shipped-cl-log/diagnose.json")
    ap.add_argument("--bundle", default="checkpoints/synthetic-large")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenes = [r["scenario_token"] for r in json.loads(Path(args.diagnose).read_text())["rows"]]
    ds = NuPlanDataset("data/large-val", "data/large-val/maps", "val",
                       config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))
    step = load_rapid_step(*[f"{args.bundle}/{r}.pt" for r in ("teacher", "student", "critic")], device="cpu")
    policy, critic = step.model, step.model.critic
    lane = replace(ScorerConfig(), centerline_multiplier=True)
    rows = []
    for token in scenes:
        scene = ds.build_scene(token, 0)
        sets = candidate_sets(policy, scene, torch.Generator().manual_seed(0))
        k = len(sets.deployed)
        with torch.inference_mode():
            q = critic.q(critic.state_input(sets.encoded, sets.ego, sets.raw), sets.actions[None])[0].numpy()[:k]
        distance = 10.0 * (1.0 - CandidateScoring(scene, sets.deployed, lane).result().centerline.numpy())
        picks = {"critic": int(q.argmax()),
                 "pdm_reward": int(CandidateScoring(scene, sets.deployed).scores().argmax()),
                 "pdm_run_time": int(CandidateScoring(scene, sets.deployed, run_time_selection()).scores().argmax())}
        rows.append({"scenario_token": token, "mean_distance_all": float(distance.mean()),
                     **{f"distance_{n}": float(distance[i]) for n, i in picks.items()},
                     **{f"reach_{n}": float(sets.deployed[i, HORIZON - 1, 0]) for n, i in picks.items()}})
    summary = {}
    for a, b in (("critic", "pdm_reward"), ("critic", "pdm_run_time"), ("pdm_run_time", "pdm_reward")):
        for m in ("distance", "reach"):
            x = np.array([r[f"{m}_{a}"] - r[f"{m}_{b}"] for r in rows])
            summary[f"{m}: {a} - {b}"] = {"mean": float(x.mean()), "se": float(x.std(ddof=1) / np.sqrt(len(x)))}
    for key in rows[0]:
        if key != "scenario_token":
            summary[f"mean {key}"] = float(np.mean([r[key] for r in rows]))
    print(json.dumps(summary, indent=1))
    args.out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
