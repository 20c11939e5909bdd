"""Why PDM selection leaves the drivable area where the critic does not (stop 37, issue 18).

    python results/critic/five-town-v9/offroad_probe.py --all-offroad compliant --out offroad_compliant.json
    python results/critic/five-town-v9/offroad_probe.py --all-offroad latest --out offroad_latest.json
    python results/critic/five-town-v9/offroad_probe.py --all-offroad latest --lane --out offroad_latest_lane.json

The scenarios: the first `--max-scenarios` (token order) of the standard set on which the stop-34 PDM selection run
(`--pdm-run`) fails drivable-area compliance and the shipped critic's run (`--critic-run`) does not. Each is
simulated again (log agents, 15 s, seed 0, the five-town bundle) with PDM selection under the scorer rule given, and
at every step the share of the 32 candidates whose tracked 4-s rollout stays on the drivable area is recorded with
the raw rule (no candidate called compliant when all leave). Per scenario: CLS, DAC, the first step at which the
ego's box is off the drivable area by nuPlan's metric, and the smallest share of on-road candidates in the 40 steps
before it. A sample chosen by the old rule's failure: any change of the picks would also fix some of them, so it
shows the mechanism, not the effect size (the standard-set runs measure that).
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.dynamics.vehicle import EgoStateIndex as S, VehicleParameters
from rapid_planner.policy.policy_step import load_rapid_step
from rapid_planner.scoring.config import ScorerConfig
from rapid_planner.scoring.pdm_selection import CandidateScoring, pdm_selector
from rapid_planner.sim import metrics as M
from rapid_planner.sim.learned_planner import LearnedPlanner
from rapid_planner.sim.runner import SimulationConfig, run_scenario

WINDOW = 40  # steps before the ego leaves in which the on-road share is read (the scorer's 4 s)


def off_steps(result, dataset) -> list:
    """Steps at which nuPlan's drivable-area check fails for the ego's box."""
    q = M.MapQueries(dataset.map(result.map_name))
    v = VehicleParameters()
    centers = M.ego_centers(result.ego_states[:, [S.X, S.Y, S.HEADING]], v)
    corners = M._corners(centers, v.length, v.width)
    route, corner_route, cfg = M.driven_route(q, centers[:, :2]), M.corners_route(q, corners), M.MetricsConfig()
    return [t for t in range(len(corners))
            if not M._drivable_area(q, corners[t:t + 1], corner_route[t:t + 1], route[t:t + 1], cfg)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--all-offroad", choices=("compliant", "latest"), required=True)
    ap.add_argument("--lane", action="store_true", help="also the [LANE] multiplier")
    ap.add_argument("--pdm-run", default="results/standard/sim/rapid-large-pdm-log-s0")
    ap.add_argument("--critic-run", default="results/standard/sim/rapid-large-inter128-log-s0")
    ap.add_argument("--max-scenarios", type=int, default=12)
    ap.add_argument("--bundle", default="checkpoints/synthetic-large")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pdm = pd.read_parquet(Path(args.pdm_run) / "results.parquet").set_index("token")
    critic = pd.read_parquet(Path(args.critic_run) / "results.parquet").set_index("token").loc[pdm.index]
    tokens = sorted(pdm.index[(pdm.drivable_area_compliance == 0) & (critic.drivable_area_compliance == 1)])
    tokens = tokens[:args.max_scenarios]
    config = replace(ScorerConfig(), all_offroad=args.all_offroad, centerline_multiplier=args.lane)
    raw = replace(config, all_offroad="zero")
    ds = NuPlanDataset("data/eval", "data/eval/maps", "test")
    paths = [f"{args.bundle}/{r}.pt" for r in ("teacher", "student", "critic")]
    rows = []
    for token in tokens:
        planner = LearnedPlanner(lambda: load_rapid_step(*paths, device="cpu", scene_selector=pdm_selector(config),
                                                         selection="pdm"), seed=0)
        share = []

        def on_step(record):
            ego = planner.step.model.to_ego_plan(planner.last.candidates)[0].to(torch.float64).numpy()
            share.append(float(CandidateScoring(record.scene, ego, raw).result().drivable_area.mean()))

        result = run_scenario(ds, ds.scenario(token), planner, SimulationConfig(agents="log", duration_s=15.0),
                              on_step=on_step)
        metrics = M.scenario_metrics(result, ds.map(result.map_name))
        off = off_steps(result, ds)
        end = off[0] if off else len(share)
        rows.append({"token": token, "scenario_type": str(pdm.loc[token, "scenario_type"]), "cls": metrics.score,
                     "dac": metrics.drivable_area_compliance, "first_off_step": off[0] if off else None,
                     "min_on_road_share_before": float(min(share[max(0, end - WINDOW):end] or [1.0])),
                     "cls_before": float(pdm.loc[token, "score"]), "cls_critic": float(critic.loc[token, "score"])})
        print(json.dumps(rows[-1]), flush=True)
    summary = {"rule": args.all_offroad, "lane": args.lane, "scenarios": len(rows),
               "stay_on_road": int(sum(r["dac"] == 1.0 for r in rows)),
               "every_candidate_off_before_leaving": int(sum(r["first_off_step"] is not None
                                                             and r["min_on_road_share_before"] == 0.0 for r in rows)),
               "mean_cls": float(np.mean([r["cls"] for r in rows]))}
    print(json.dumps(summary))
    args.out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
