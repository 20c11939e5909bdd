"""`rapid diagnose critic`: does the critic rank the candidates it has to choose between (issue 18)?

    rapid diagnose critic --checkpoint checkpoints/synthetic-small --data-root D --maps-root D/maps --split val \
        --per-type 4 --out results/critic/diagnose

On each held-out scene two candidate sets are scored by the modified PDM scorer (`pdm_scorer.score`, the replay
buffer's reward; each set scored together, so progress is normalised over that set) and by the critic's Q̄:
- deployed: the K candidates of the deployed policy (student, NFE, noise as deployed; what the critic picks from);
- full: the deployed K, the expert's 8 s future, one teacher plan and the structured perturbations of the expert's
  and of the teacher's plan (`geometry.plan_perturbations`): a set with real spread in PDM score.

Per scene and set: within-state Spearman(Q̄, PDM) (undefined where either is constant), the PDM spread (std) it is
computed over. On the deployed set also: the top-1 regret (best candidate's PDM − the critic-picked one's), the
oracle-over-random gap (best − mean PDM; a random pick scores the mean in expectation) and the critic's gain (picked
− mean). Summaries, per scenario type and over all scenes: the median Spearman over the scenes whose set has real
spread (PDM std ≥ `SPREAD_MIN`), the mean regret, and the share of the oracle-over-random gap the critic closes
(Σ gain / Σ gap over scenes); the medians and the gap closed with their scene-bootstrap standard errors
(`scene_bootstrap`; `critic_comparison` pairs two critics' figures on the same scenes). Per candidate source of the
full set (student, expert, teacher, each perturbation): its mean PDM and its mean Q̄ rank within the scene (1 = the
critic's favourite), which shows what the critic prefers where the scorer disagrees.

Against the buffer's reward (ours, stop 35). The critic is trained on the replay buffer's reward: the same scorer
with each plan's progress measured against the expert's plan (`progress_reference`, a plan that goes further than
the expert gets EP = 1), not over the set. Beside the figures above, each set is also scored that way (the deployed
set with the expert appended as the reference) and the Spearman and the gap closed are reported against it.

Against hindsight (ours, stop 36). The scorer forecasts the agents at constant velocity, as it must at run time (and
so do the buffer's rewards). Where the scenes carry the agents' logged future
(`Scene.agents_future`), each set is also scored with the agents where the log moved them (`ScorerConfig.forecast =
"log"`): what each plan, driven open loop for the scorer's 4 s, would have met. Reported for the critic and, beside
it, for the deployable PDM score itself (its Spearman with the hindsight score, and its pick's regret and gap closed:
PDM selection's pick), with the paired difference of the two picks.

Against PDM selection's scorer (ours, stop 37; `--scorer run_time`): the sets are scored by the scorer PDM selection
ranks with at run time (`config.run_time_selection`: the reward's scorer with the [LANE] multiplier and the
latest leaver of the drivable area preferred when every plan leaves) instead of the reward's; every figure above is
then against it.

The cascade (ours, stop 39; selection "cascade" of `deploy`): among the deployed, the critic's m best re-ranked by
the scorer the sets are scored by (progress over those m), for m in `CASCADE_TOPS`; per m the share of the gap its
pick closes and its regret, open loop and (with the logged futures) in hindsight. m = 1 is the critic's pick, m = K
PDM selection's.

Against each plan's closed-loop outcome (ours, stop 36; `--closed-loop` or `--outcomes`): the CLS of a closed-loop run
in which the ego holds that plan for the first iterations and the deployed planner drives after
(`closed_loop_outcomes`), reported the same way.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from rapid_planner.data.scene import Scene
from rapid_planner.diagnostics import closed_loop_outcomes
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.diagnostics.scene_bootstrap import BOOTSTRAP_DRAWS, bootstrap_se, median_ignoring_nan, ratio_of_sums
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.features.ego_dynamics import ego_dynamics
from rapid_planner.geometry.frames import global_to_ego
from rapid_planner.markdown import table
from rapid_planner.policy.policy_step import cascade_candidates
from rapid_planner.geometry.plan_perturbations import PERTURBATIONS, structured_perturbations
from rapid_planner.rank_correlation import spearman
from rapid_planner.scoring.config import ScorerConfig
from rapid_planner.scoring.pdm_selection import SCORER_RULES, CandidateScoring
from rapid_planner.training.replay_buffer import normalize_plan

SPREAD_MIN = 0.02  # PDM std of a candidate set below which its ranking is not counted (nothing to rank)
CASCADE_TOPS = (2, 4, 8)  # m of the cascade rows: the critic's m best of the deployed re-ranked by the scorer
SOURCES = ("student", "expert", "teacher", *(f"expert {p}" for p in PERTURBATIONS),
           *(f"teacher {p}" for p in PERTURBATIONS))


def _ranks_desc(x: np.ndarray) -> np.ndarray:
    """1 = the largest value."""
    order = np.argsort(-x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    return ranks


@dataclass
class CandidateSets:
    """One scene's sets as the diagnose builds them: the deployed K and the full set (module docstring), with what
    the critic reads of the scene."""

    raw: Dict[str, torch.Tensor]  # the scene's raw DiffusionPlanner inputs (batch of one, on the policy's device)
    ego: torch.Tensor  # [1, 6] its ego dynamics
    encoded: Dict[str, torch.Tensor]  # the teacher encoder's output
    deployed: np.ndarray  # [K, F, 3] the deployed candidates, ego frame
    expert: np.ndarray  # [F, 3] the expert's future, ego frame
    full: np.ndarray  # [K + 2 + 2·len(PERTURBATIONS), F, 3] the deployed, the expert, a teacher plan, perturbations
    sources: List[str]  # the source of each plan of `full`
    actions: torch.Tensor  # [len(full), F, 4] `full` normalised as the critic reads plans


def candidate_sets(policy: Any, scene: Scene, generator: torch.Generator) -> CandidateSets:
    """The deployed and the full candidate set of one scene (the deployed pass draws from `generator` first, then
    the teacher plan)."""
    teacher = policy.teacher
    raw = to_torch({k: v[None] for k, v in build_features(scene, FeatureConfig.from_model_config(teacher.config)).items()},
                   policy.device)
    ego = torch.from_numpy(ego_dynamics(scene)[None]).to(policy.device)
    with torch.inference_mode():
        out = policy.plan(raw, generator=generator, ego_dynamics=ego)
        deployed = policy.to_ego_plan(out.candidates[0]).to("cpu", torch.float64).numpy()  # [K, F, 3]
        teacher_plan = teacher.plan(raw, noise=teacher.noise(1, generator), encoded=out.encoded)  # T = 0.5
        teacher_plan = teacher_plan.to("cpu", torch.float64).numpy()[0]
    if scene.ego_future is None:
        raise ValueError(f"scene {scene.token!r} has no expert future")
    expert = global_to_ego(scene.ego_future.rear_axle[:deployed.shape[1]], scene.ego.current)
    pert_expert, _ = structured_perturbations(expert)
    pert_teacher, _ = structured_perturbations(teacher_plan)
    full = np.concatenate([deployed, expert[None], teacher_plan[None], pert_expert, pert_teacher])
    sources = ["student"] * len(deployed) + ["expert", "teacher"] + [f"expert {p}" for p in PERTURBATIONS] + [
        f"teacher {p}" for p in PERTURBATIONS]
    actions = torch.from_numpy(normalize_plan(full, teacher.state_normalizer)).to(policy.device)
    return CandidateSets(raw, ego, out.encoded, deployed, expert, full, sources, actions)


def scene_rows(policy: Any, scene: Scene, generator: torch.Generator,
               outcomes: Optional[Sequence[Mapping[str, float]]] = None,
               scorer: Optional[ScorerConfig] = None) -> Dict[str, Any]:
    """The critic's and the scorer's view of one scene's candidate sets (see the module docstring); `outcomes`:
    the closed-loop outcome of each plan of the full set (`closed_loop_outcomes`), when measured; `scorer`: the
    scorer's settings (default: the reward's)."""
    critic = policy.critic
    sets = candidate_sets(policy, scene, generator)
    deployed, full, sources = sets.deployed, sets.full, sets.sources
    with torch.inference_mode():
        q = critic.q(critic.state_input(sets.encoded, sets.ego, sets.raw), sets.actions[None])[0].to(
            "cpu", torch.float64).numpy()
    k = len(deployed)
    scoring = CandidateScoring(scene, full, scorer)  # full = [deployed, expert, ...]: every set below is a part of it
    pdm_dep, pdm_full = scoring.scores(slice(k)), scoring.scores()
    ref_full = scoring.scores(progress_reference=k)  # the buffer's reward: progress against the expert (k)
    ref_dep = scoring.scores(slice(k + 1), progress_reference=k)[:k]
    q_dep = q[:k]
    pick = int(np.argmax(q_dep))
    row: Dict[str, Any] = {
        "scenario_token": scene.scenario_token, "scenario_type": scene.scenario_type, "map_name": scene.map_name,
        "spearman_deployed": spearman(q_dep, pdm_dep),
        "spearman_full": spearman(q, pdm_full),
        # what each ranking rewards among the deployed: the plan's reach (ego-frame x at the horizon)
        "spearman_q_reach_deployed": spearman(q_dep, deployed[:, -1, 0]),
        "spearman_pdm_reach_deployed": spearman(pdm_dep, deployed[:, -1, 0]),
        "pdm_std_deployed": float(pdm_dep.std()), "pdm_std_full": float(pdm_full.std()),
        "q_std_deployed": float(q_dep.std()), "q_std_full": float(q.std()),
        "pdm_best": float(pdm_dep.max()), "pdm_mean": float(pdm_dep.mean()), "pdm_picked": float(pdm_dep[pick]),
        "regret": float(pdm_dep.max() - pdm_dep[pick]), "gap": float(pdm_dep.max() - pdm_dep.mean()),
        "gain": float(pdm_dep[pick] - pdm_dep.mean()),
        "spearman_full_expert_ref": spearman(q, ref_full), "spearman_deployed_expert_ref": spearman(q_dep, ref_dep),
        "pdm_std_full_expert_ref": float(ref_full.std()), "pdm_std_deployed_expert_ref": float(ref_dep.std()),
        "gap_expert_ref": float(ref_dep.max() - ref_dep.mean()), "gain_expert_ref": float(ref_dep[pick] - ref_dep.mean()),
    }
    tops = {m: cascade_candidates(q_dep[None], m)[0] for m in CASCADE_TOPS if m < k}
    cascade = {m: int(top[np.argmax(scoring.scores(top))]) for m, top in tops.items()}
    row["cascade"] = {str(m): float(pdm_dep[i]) for m, i in cascade.items()}
    if scene.agents_future is not None:
        hind_dep = scoring.scores(slice(k), forecast="log")
        row.update(target_row("hindsight", q, pdm_dep, pdm_full, scoring.scores(forecast="log"), pick, hind_dep))
        row["cascade_gain_hindsight"] = {str(m): float(hind_dep[i] - hind_dep.mean()) for m, i in cascade.items()}
    if outcomes is not None:
        row.update(target_row("closed_loop", q, pdm_dep, pdm_full, closed_loop_outcomes.scores(outcomes), pick))
    ranks = _ranks_desc(q)
    row["by_source"] = {s: {"pdm": float(np.mean([p for p, t in zip(pdm_full, sources) if t == s])),
                            "q_rank": float(np.mean([r for r, t in zip(ranks, sources) if t == s]))}
                        for s in dict.fromkeys(sources)}
    return row


TARGETS = {  # what else a set is ranked against, beside the open-loop PDM score: name → the markdown's description
    "hindsight": "the hindsight score (the same scorer and plans, the agents where the log moved them instead of "
                 "forecast at constant velocity: what each plan, driven open loop for 4 s, would have met among the "
                 "logged agents)",
    "closed_loop": "each plan's closed-loop outcome (`closed_loop_outcomes`: the ego holds the plan for the first "
                   "iterations, then the deployed planner drives; the run's CLS)",
}


def target_row(name: str, q: np.ndarray, pdm_dep: np.ndarray, pdm_full: np.ndarray, target_full: np.ndarray,
               pick: int, target_dep: Optional[np.ndarray] = None) -> Dict[str, float]:
    """One scene's figures against another target (`TARGETS`), per plan of the full set (its first K: the
    deployed; `target_dep` when the target of the deployed set differs, as a set-normalised score does): the
    critic's Spearman, the deployable PDM score's own Spearman with it, and the regret and gain of the critic's pick
    and of PDM selection's pick (argmax of the PDM score among the deployed), in the target."""
    k = len(pdm_dep)
    t_dep = target_full[:k] if target_dep is None else target_dep
    pdm_pick = int(np.argmax(pdm_dep))
    return {f"spearman_full_{name}": spearman(q, target_full), f"spearman_deployed_{name}": spearman(q[:k], t_dep),
            f"spearman_pdm_full_{name}": spearman(pdm_full, target_full),
            f"spearman_pdm_deployed_{name}": spearman(pdm_dep, t_dep),
            f"{name}_std_full": float(target_full.std()), f"{name}_std_deployed": float(t_dep.std()),
            f"gap_{name}": float(t_dep.max() - t_dep.mean()), f"gain_{name}": float(t_dep[pick] - t_dep.mean()),
            f"gain_{name}_pdm_pick": float(t_dep[pdm_pick] - t_dep.mean()),
            f"regret_{name}": float(t_dep.max() - t_dep[pick]),
            f"regret_{name}_pdm_pick": float(t_dep.max() - t_dep[pdm_pick])}


REACH_KEYS = ("spearman_q_reach_deployed", "spearman_pdm_reach_deployed")  # (absent from older diagnose.json files)


EXPERT_REF_KEY = "spearman_full_expert_ref"  # (absent from older diagnose.json files)


def spearman_values(rows: Sequence[Mapping[str, Any]], key: str, spread: str) -> np.ndarray:
    """[n] the rows' `key`, NaN where the set does not spread (`spread` < SPREAD_MIN) or the value is undefined: what
    the median Spearman counts, one entry per scene (for `scene_bootstrap`)."""
    return np.array([r[key] if r[spread] >= SPREAD_MIN and np.isfinite(r[key]) else np.nan for r in rows], float)


def gap_values(rows: Sequence[Mapping[str, Any]], gain: str = "gain", gap: str = "gap") -> np.ndarray:
    """[n, 2] each row's (gain, gap): the gap closed is Σ gain / Σ gap (`scene_bootstrap.ratio_of_sums`)."""
    return np.array([[r[gain], r[gap]] for r in rows], float).reshape(len(rows), 2)


def _median_spearman(rows: Sequence[Mapping[str, Any]], key: str, spread: str, se: bool = False) -> Dict[str, Any]:
    """The median of `key` over the rows whose set spreads (`spread` ≥ SPREAD_MIN), their count, the mean spread;
    with `se`, the median's scene-bootstrap standard error."""
    v = spearman_values(rows, key, spread)
    counted = v[np.isfinite(v)]
    out = {"median": float(np.median(counted)) if len(counted) else float("nan"), "scenes": len(counted),
           "pdm_std": float(np.mean([r[spread] for r in rows])) if rows else float("nan")}
    if se:
        out["se"] = bootstrap_se(v, median_ignoring_nan)
    return out


def _mean_se(v: np.ndarray) -> Dict[str, float]:
    return {"mean": float(v.mean()) if len(v) else float("nan"),
            "se": float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0}


def summarize(rows: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """The summary of a group of scene rows (see the module docstring)."""
    gap = sum(r["gap"] for r in rows)
    return {"scenes": len(rows), "spearman_full": _median_spearman(rows, "spearman_full", "pdm_std_full", se=True),
            "spearman_deployed": _median_spearman(rows, "spearman_deployed", "pdm_std_deployed", se=True),
            "regret": _mean_se(np.array([r["regret"] for r in rows])),
            "gap_mean": gap / max(len(rows), 1), "gain_mean": sum(r["gain"] for r in rows) / max(len(rows), 1),
            "gap_closed": sum(r["gain"] for r in rows) / gap if gap > 0 else float("nan"),
            "gap_closed_se": bootstrap_se(gap_values(rows), ratio_of_sums) if gap > 0 else float("nan"),
            "q_std_deployed": float(np.mean([r["q_std_deployed"] for r in rows])) if rows else float("nan"),
            **{key: _median_spearman(rows, key, "pdm_std_deployed") for key in REACH_KEYS
               if all(key in r for r in rows)},
            **(expert_reference(rows) if rows and all(EXPERT_REF_KEY in r for r in rows) else {}),
            **{name: against(rows, name) for name in TARGETS
               if rows and all(f"spearman_full_{name}" in r for r in rows)},
            **({"cascade": cascade_summary(rows)} if rows and all("cascade" in r for r in rows) else {})}


def expert_reference(rows: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """The summary's figures against the buffer's reward (progress against the expert; module docstring)."""
    gap = sum(r["gap_expert_ref"] for r in rows)
    return {"expert_reference": {
        "spearman_full": _median_spearman(rows, "spearman_full_expert_ref", "pdm_std_full_expert_ref"),
        "spearman_deployed": _median_spearman(rows, "spearman_deployed_expert_ref", "pdm_std_deployed_expert_ref"),
        "gap_closed": sum(r["gain_expert_ref"] for r in rows) / gap if gap > 0 else float("nan")}}


def against(rows: Sequence[Mapping[str, Any]], name: str) -> Dict[str, Any]:
    """The summary's figures against target `name` (`target_row`), for the critic and for the deployable PDM
    score; `critic_minus_pdm_pick`: the two picks' difference in the target, paired over scenes."""
    gap = sum(r[f"gap_{name}"] for r in rows)
    std_full, std_dep = f"{name}_std_full", f"{name}_std_deployed"
    return {
        "spearman_full": _median_spearman(rows, f"spearman_full_{name}", std_full),
        "spearman_deployed": _median_spearman(rows, f"spearman_deployed_{name}", std_dep),
        "pdm_spearman_full": _median_spearman(rows, f"spearman_pdm_full_{name}", std_full),
        "pdm_spearman_deployed": _median_spearman(rows, f"spearman_pdm_deployed_{name}", std_dep),
        "gap_closed": sum(r[f"gain_{name}"] for r in rows) / gap if gap > 0 else float("nan"),
        "gap_closed_pdm_pick": sum(r[f"gain_{name}_pdm_pick"] for r in rows) / gap if gap > 0 else float("nan"),
        "regret": _mean_se(np.array([r[f"regret_{name}"] for r in rows])),
        "regret_pdm_pick": _mean_se(np.array([r[f"regret_{name}_pdm_pick"] for r in rows])),
        "critic_minus_pdm_pick": _mean_se(np.array([r[f"gain_{name}"] - r[f"gain_{name}_pdm_pick"] for r in rows]))}


def cascade_summary(rows: Sequence[Mapping[str, Any]]) -> Dict[str, Dict[str, Any]]:
    """Per m of the cascade rows: the share of the gap its pick closes and its regret, open loop and, where every
    row has them, in hindsight (the deployed set scored with the logged futures)."""
    out: Dict[str, Dict[str, Any]] = {}
    gap = sum(r["gap"] for r in rows)
    hindsight = all("cascade_gain_hindsight" in r for r in rows)
    gap_h = sum(r["gap_hindsight"] for r in rows) if hindsight else 0.0
    for m in sorted({m for r in rows for m in r.get("cascade", {})}, key=int):
        if not all(m in r.get("cascade", {}) for r in rows):
            continue
        picked = np.array([r["cascade"][m] for r in rows])
        s: Dict[str, Any] = {
            "gap_closed": float((picked - [r["pdm_mean"] for r in rows]).sum() / gap) if gap > 0 else float("nan"),
            "regret": _mean_se(np.array([r["pdm_best"] for r in rows]) - picked)}
        if hindsight:
            gain_h = sum(r["cascade_gain_hindsight"][m] for r in rows)
            s["gap_closed_hindsight"] = float(gain_h / gap_h) if gap_h > 0 else float("nan")
        out[m] = s
    return out


def by_source(rows: Sequence[Mapping[str, Any]]) -> Dict[str, Dict[str, float]]:
    """Mean PDM and mean Q̄ rank of each candidate source over the scenes."""
    out = {}
    for s in SOURCES:
        v = [r["by_source"][s] for r in rows if s in r["by_source"]]
        if v:
            out[s] = {"pdm": float(np.mean([x["pdm"] for x in v])), "q_rank": float(np.mean([x["q_rank"] for x in v]))}
    return out


SUMMARY_COLUMNS = ("n", "Spearman, full set", "Spearman, deployed", "top-1 regret", "oracle − random", "gap closed",
                   "Q̄ std (deployed)")  # the columns of `summary_row` after the name


def explanation(full_size: int) -> str:
    """What the columns of `summary_row` mean."""
    return (f"Spearman: median within-state Spearman(Q̄, PDM) over the scenes whose set has PDM std ≥ {SPREAD_MIN} "
            f"(in brackets: those scenes; the mean PDM std of the set). Full set: the deployed candidates plus "
            f"the expert, a teacher plan and their structured perturbations ({full_size} plans). Regret: best − "
            f"picked PDM among the deployed; gap: best − mean; closed: Σ(picked − mean) / Σ gap. ± after a median or "
            f"the gap closed: its standard error by the scene bootstrap ({BOOTSTRAP_DRAWS} draws; "
            f"`diagnostics.scene_bootstrap`).")


def summary_row(name: str, s: Mapping[str, Any]) -> str:
    """One markdown table row of a `summarize` result: the name, then `SUMMARY_COLUMNS`."""
    f, d = s["spearman_full"], s["spearman_deployed"]
    pm = lambda se, digits: f" ± {se:.{digits}f}" if se is not None and np.isfinite(se) else ""  # noqa: E731
    return (f"| {name} | {s['scenes']} | {f['median']:.3f}{pm(f.get('se'), 3)} ({f['scenes']}; {f['pdm_std']:.3f}) | "
            f"{d['median']:.3f}{pm(d.get('se'), 3)} ({d['scenes']}; {d['pdm_std']:.3f}) | {s['regret']['mean']:.3f} ± "
            f"{s['regret']['se']:.3f} | {s['gap_mean']:.3f} | {s['gap_closed']:.2f}{pm(s.get('gap_closed_se'), 2)} | "
            f"{s['q_std_deployed']:.4f} |")


def summary_header(first: str) -> List[str]:
    """The header lines of a table of `summary_row`s whose first column is `first`."""
    return table((first,) + SUMMARY_COLUMNS, [])


def target_markdown(h: Mapping[str, Any], description: str) -> List[str]:
    """The markdown lines of one `against` summary."""
    m = h["critic_minus_pdm_pick"]
    lines = ["", f"Against {description}:", "",
             "| ranking | Spearman, full set | Spearman, deployed | top-1 regret | gap closed |", "|---|---|---|---|---|"]
    for who, f, d, r, g in (("critic (Q̄)", h["spearman_full"], h["spearman_deployed"], h["regret"], h["gap_closed"]),
                            ("open-loop PDM score (PDM selection)", h["pdm_spearman_full"], h["pdm_spearman_deployed"],
                             h["regret_pdm_pick"], h["gap_closed_pdm_pick"])):
        lines.append(f"| {who} | {f['median']:.3f} ({f['scenes']}; {f['pdm_std']:.3f}) | {d['median']:.3f} "
                     f"({d['scenes']}; {d['pdm_std']:.3f}) | {r['mean']:.3f} ± {r['se']:.3f} | {g:.2f} |")
    return lines + ["", f"The critic's pick − PDM selection's pick in it, paired over the scenes: {m['mean']:+.4f} ± "
                        f"{m['se']:.4f}."]


def cascade_markdown(summary: Mapping[str, Any]) -> List[str]:
    """The cascade's table: the critic's pick (m = 1), the cascade per m, PDM selection's pick (m = K)."""
    h = summary.get("hindsight")
    rows = [("critic (m = 1)", summary["gap_closed"], summary["regret"], h["gap_closed"] if h else None)]
    rows += [(f"cascade, m = {m}", c["gap_closed"], c["regret"], c.get("gap_closed_hindsight"))
             for m, c in summary["cascade"].items()]
    if h:
        rows.append(("PDM selection (m = K)", 1.0, {"mean": 0.0, "se": 0.0}, h["gap_closed_pdm_pick"]))
    lines = ["", "The cascade (selection \"cascade\"): among the deployed, the critic's m best re-ranked by the "
                 "scorer; gap closed open loop and in hindsight:", "",
             "| pick | gap closed | top-1 regret | gap closed, hindsight |", "|---|---|---|---|"]
    for name, g, r, gh in rows:
        lines.append(f"| {name} | {g:.2f} | {r['mean']:.3f} ± {r['se']:.3f} | "
                     f"{'—' if gh is None else f'{gh:.2f}'} |")
    return lines


def markdown(summary: Mapping[str, Any], per_type: Mapping[str, Mapping[str, Any]],
             sources: Mapping[str, Mapping[str, float]], title: str, full_size: int) -> str:
    lines = [f"## {title}", "", explanation(full_size), "", *summary_header("scenes"), summary_row("all", summary)]
    lines += [summary_row(t, s) for t, s in sorted(per_type.items())]
    if all(k in summary for k in REACH_KEYS):
        q, p = (summary[k] for k in REACH_KEYS)
        lines += ["", f"What each ranks by among the deployed (median within-scene Spearman with the plan's reach, "
                      f"its ego-frame x at the horizon, same {q['scenes']} scenes): Q̄ {q['median']:+.3f}, PDM "
                      f"{p['median']:+.3f}."]
    if "expert_reference" in summary:
        e = summary["expert_reference"]
        f, d = e["spearman_full"], e["spearman_deployed"]
        lines += ["", f"Against the buffer's reward (the same scorer, each plan's progress against the expert's plan, "
                      f"as the critic is trained): Spearman, full set {f['median']:.3f} ({f['scenes']}; "
                      f"{f['pdm_std']:.3f}); deployed {d['median']:.3f} ({d['scenes']}; {d['pdm_std']:.3f}); gap "
                      f"closed {e['gap_closed']:.2f}."]
    for name, description in TARGETS.items():
        if name in summary:
            lines += target_markdown(summary[name], description)
    if summary.get("cascade"):
        lines += cascade_markdown(summary)
    lines += ["", "Per candidate source of the full set: mean PDM and mean rank by Q̄ within the scene (1 = the "
              "critic's favourite):", "", "| source | PDM | Q̄ rank |", "|---|---|---|"]
    lines += [f"| {s} | {v['pdm']:.3f} | {v['q_rank']:.1f} |" for s, v in sources.items()]
    return "\n".join(lines) + "\n"


def run(policy: Any, scenes: Sequence[Scene], config: DiagnoseConfig, out: Path, source: Mapping[str, str],
        progress: bool = True, outcomes: Optional[Sequence[Sequence[Mapping[str, float]]]] = None,
        scorer: str = "reward") -> Dict[str, Any]:
    """Diagnose every scene, write out/diagnose.json and out/diagnose.md; returns the overall summary. `outcomes`:
    per scene, the closed-loop outcome of each plan of its full set (`closed_loop_outcomes`), when measured;
    `scorer`: what the sets are scored by, a name of `pdm_selection.SCORER_RULES`."""
    if scorer not in SCORER_RULES:
        raise ValueError(f"rapid diagnose critic: scorer must be one of {sorted(SCORER_RULES)}, got {scorer!r}")
    from tqdm import tqdm

    if policy.critic is None:
        raise ValueError("rapid diagnose critic: the policy has no critic")
    rows: List[Dict[str, Any]] = []
    for n, scene in enumerate(tqdm(scenes, desc="diagnose critic", unit="scene", disable=not progress)):
        rows.append(scene_rows(policy, scene, torch.Generator().manual_seed(config.seed),
                               None if outcomes is None else outcomes[n], SCORER_RULES[scorer]()))
    summary = summarize(rows)
    types = sorted({r["scenario_type"] for r in rows})
    per_type = {t: summarize([r for r in rows if r["scenario_type"] == t]) for t in types}
    sources = by_source(rows)
    out.mkdir(parents=True, exist_ok=True)
    full_size = policy.config.candidates + 2 + 2 * len(PERTURBATIONS)
    title = (f"Critic ranking: {len(rows)} scenes of split {config.split}, K = {policy.config.candidates}, "
             f"NFE = {policy.config.nfe}" + ("" if scorer == "reward" else f", scored by the {scorer} scorer"))
    (out / "diagnose.json").write_text(json.dumps({"config": asdict(config), "source": dict(source), "scorer": scorer,
                                                   "full_size": full_size,
                                                   "summary": summary, "per_type": per_type, "by_source": sources,
                                                   "rows": rows}, indent=1))
    (out / "diagnose.md").write_text(markdown(summary, per_type, sources, title, full_size))
    return summary


__all__ = ["run", "scene_rows", "candidate_sets", "CandidateSets", "summarize", "spearman_values", "gap_values", "expert_reference", "by_source",
           "cascade_summary", "cascade_markdown", "CASCADE_TOPS",
           "against", "target_row", "target_markdown", "TARGETS", "markdown", "summary_row", "summary_header",
           "explanation", "SPREAD_MIN", "SOURCES", "SUMMARY_COLUMNS"]
