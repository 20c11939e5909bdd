"""Which combination of a critic's multiplier heads, Q̄ and the route progress ranks like the scorer and picks well?
(issue 18, stop 35)

On the diagnose's own sets (`rapid diagnose critic`: the same 48 held-out val scenes, seed and candidates) this
scores every plan once with the critic (Q̄, the sub-score heads' m̂, the route progress at 4 s) and with the
modified PDM scorer, then ranks each set by a family of rules over those numbers. Per rule: the median within-scene
Spearman with PDM on the full and the deployed sets (scenes with PDM std ≥ 0.02), the top-1 regret and the share of
the oracle-over-random gap its pick closes among the deployed K = 32 — the diagnose's columns, for rules no critic
file stores yet.

    python results/critic/five-town-v7/score_probe.py --checkpoint checkpoints/synthetic-large \
        --critic runs/critic-v7/critic-heads/critic.pt --data-root data/large-val --maps-root data/large-val/maps \
        --out results/critic/five-town-v7/score_probe.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.diagnostics import sampler_diversity as sd
from rapid_planner.diagnostics.critic_ranking import SPREAD_MIN, candidate_sets
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.models.critic_scores import MULTIPLIERS, WEIGHTED
from rapid_planner.rank_correlation import spearman
from rapid_planner.scoring.pdm_selection import pdm_scores


def rules(q: np.ndarray, m: dict, progress: np.ndarray, weights: list) -> dict:
    """Scores [n] per rule from Q̄, the heads' predicted sub-scores m̂ by name and the route progress at 4 s."""
    prog = np.maximum(progress, 0.0)
    mult = [n for n in MULTIPLIERS if n in m]
    keep = np.prod([m[n] for n in mult], 0)
    out = {"Q̄ (TD heads)": q, "route progress": progress, "Π m̂·Q̄": keep * np.maximum(q, 0),
           "Π m̂·progress": keep * prog}
    if "drivable_area" in m:
        out["m̂_DA·progress"] = m["drivable_area"] * prog
    for alpha in (4, 8):
        out[f"(Π m̂)^{alpha}·progress"] = keep ** alpha * prog
    big = 1e3
    for t in (0.5, 0.8):
        out[f"Π m̂ > {t}, then progress"] = (keep > t) * big + prog
        out[f"Π m̂ > {t}, then Q̄"] = (keep > t) * big + q
    if all(t in m for t in WEIGHTED):
        weighted = keep * prog
        best = weighted.max()
        ep = weighted / best if best > 0.1 else np.ones_like(weighted)
        w = np.asarray(weights)

        def pdm(terms):
            return keep * (np.stack(terms, -1) * w).sum(-1) / w.sum()
        out["pdm form (every sub-score predicted)"] = pdm([ep, *(m[t] for t in WEIGHTED)])
        out["pdm form without progress"] = pdm([np.ones_like(ep), *(m[t] for t in WEIGHTED)])
        out["pdm form, then Q̄ for the weighted terms"] = keep * (w[0] * ep + w[1:].sum() * np.maximum(q, 0)) / w.sum()
        out["pdm form × Q̄"] = pdm([ep, *(m[t] for t in WEIGHTED)]) * np.maximum(q, 0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in ("--checkpoint", "--critic", "--data-root", "--maps-root", "--out"):
        p.add_argument(name, required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    config = DiagnoseConfig(split="val", per_type=4, max_scenarios=48)
    b = Path(args.checkpoint)
    policy = RAPiDPolicy.from_checkpoints(teacher=b / "teacher.pt", student=b / "student.pt", critic=args.critic,
                                          device="cpu", num_candidates=32, nfe=2, selection="critic",
                                          seed=config.seed, measure_time=False)
    critic = policy.critic
    c = critic.config
    progress_col = c.interaction_features.index("route_progress")
    stats: dict = {}
    for scene in sd.load_scenes(args.data_root, args.maps_root, config):
        sets = candidate_sets(policy, scene, torch.Generator().manual_seed(config.seed))  # as the diagnose does
        deployed, full, actions = sets.deployed, sets.full, sets.actions[None].float()
        with torch.inference_mode():
            s = critic.state_input(sets.encoded, sets.ego, sets.raw)
            q = (0.5 * sum(critic.q_both(s, actions)))[0].double().numpy()
            heads = torch.sigmoid(critic.subscore_logits(s, actions))[0].double().numpy()
            m = {name: heads[:, i] for i, name in enumerate(c.subscore_heads)}
            inter = critic.interactions_of(s, actions)[0].reshape(len(full), -1, len(c.interaction_features))
            progress = inter[:, c.progress_index, progress_col].double().numpy()
        k = len(deployed)
        pdm_full, pdm_dep = pdm_scores(scene, full), pdm_scores(scene, deployed)
        for rule, score in rules(q, m, progress, c.pdm_weights).items():
            r = stats.setdefault(rule, {"full": [], "deployed": [], "regret": [], "gain": [], "gap": []})
            if pdm_full.std() >= SPREAD_MIN:
                r["full"].append(spearman(score, pdm_full))
            if pdm_dep.std() >= SPREAD_MIN:
                r["deployed"].append(spearman(score[:k], pdm_dep))
            pick = int(np.argmax(score[:k]))
            r["regret"].append(pdm_dep.max() - pdm_dep[pick])
            r["gain"].append(pdm_dep[pick] - pdm_dep.mean())
            r["gap"].append(pdm_dep.max() - pdm_dep.mean())
    summary = {}
    for rule, r in stats.items():
        full, dep = [x for x in r["full"] if np.isfinite(x)], [x for x in r["deployed"] if np.isfinite(x)]
        summary[rule] = {"spearman_full": float(np.median(full)), "scenes_full": len(full),
                         "spearman_deployed": float(np.median(dep)), "scenes_deployed": len(dep),
                         "regret": float(np.mean(r["regret"])),
                         "regret_se": float(np.std(r["regret"], ddof=1) / np.sqrt(len(r["regret"]))),
                         "gap_closed": float(np.sum(r["gain"]) / np.sum(r["gap"]))}
    Path(args.out).write_text(json.dumps(summary, indent=1, ensure_ascii=False))
    print("| rule | Spearman, full | Spearman, deployed | top-1 regret | gap closed |\n|---|---|---|---|---|")
    for rule, v in summary.items():
        print(f"| {rule} | {v['spearman_full']:.3f} | {v['spearman_deployed']:.3f} | {v['regret']:.3f} ± "
              f"{v['regret_se']:.3f} | {100 * v['gap_closed']:.0f} % |")


if __name__ == "__main__":
    main()
