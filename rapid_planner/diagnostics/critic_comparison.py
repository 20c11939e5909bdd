"""`rapid diagnose critic-compare`: several critics' diagnoses side by side, paired on the same scenes (issue 18).

    rapid diagnose critic-compare --baseline results/critic/v/diagnose-shipped results/critic/v/diagnose-heads \
        --out results/critic/v/compare.md

Reads the `diagnose.json` of each folder (`rapid diagnose critic`) and, per figure (the median within-state Spearman
over the full and the deployed sets, the gap closed among the deployed, the top-1 regret), gives:
- each critic's figure with its scene-bootstrap standard error (`scene_bootstrap`);
- its paired difference from the baseline's on the same scenes, ± the paired standard error, "resolved" outside
  two of them (the evaluation's rule for closed loop, applied open loop);
- against the issue's targets (`TARGETS`: Spearman, full set ≥ 0.6; gap closed ≥ 0.5): "met" where the figure's
  two-SE interval lies above the target, "missed" where it lies below, else "not resolved".

The pairing needs the same candidate sets: the same scenes (by scenario token) with the same oracle-over-random gap
(same data, split, seed, K, NFE and scorer). Diagnoses that differ are refused with what differs.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from rapid_planner.diagnostics.critic_ranking import gap_values, spearman_values
from rapid_planner.diagnostics.scene_bootstrap import (BOOTSTRAP_DRAWS, bootstrap_se, median_ignoring_nan,
                                                       paired_difference, ratio_of_sums)
from rapid_planner.markdown import table

TARGETS = {"spearman_full": 0.6, "gap_closed": 0.5}  # the "done when" thresholds
GAP_TOLERANCE = 1e-6  # a scene's oracle-over-random gap may differ by this between diagnoses of the same sets


def _mean(values: np.ndarray) -> np.ndarray:
    return values.mean(-1)


FIGURES: Tuple[Tuple[str, str], ...] = (
    ("spearman_full", "Spearman, full set (median)"),
    ("spearman_deployed", "Spearman, deployed (median)"),
    ("gap_closed", "gap closed"),
    ("regret", "top-1 regret (mean)"),
)


def figure_values(rows: Sequence[Mapping[str, Any]], figure: str):
    """(per-scene values, statistic) of a figure of `FIGURES` for `scene_bootstrap`."""
    if figure == "spearman_full":
        return spearman_values(rows, "spearman_full", "pdm_std_full"), median_ignoring_nan
    if figure == "spearman_deployed":
        return spearman_values(rows, "spearman_deployed", "pdm_std_deployed"), median_ignoring_nan
    if figure == "gap_closed":
        return gap_values(rows), ratio_of_sums
    if figure == "regret":
        return np.array([r["regret"] for r in rows], float), _mean
    raise ValueError(f"critic_comparison: unknown figure {figure!r} (known: {[f for f, _ in FIGURES]})")


def load_diagnose(folder: Path) -> Dict[str, Any]:
    """The `diagnose.json` of a `rapid diagnose critic` folder, with a clear error naming the file and the problem."""
    path = Path(folder) if Path(folder).suffix == ".json" else Path(folder) / "diagnose.json"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (a `rapid diagnose critic --out` folder holds diagnose.json)")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not readable as JSON ({error})") from error
    rows = data.get("rows") if isinstance(data, dict) else None
    if not rows or not all(isinstance(r, dict) and "scenario_token" in r for r in rows):
        raise ValueError(f"{path}: no per-scene rows (is it the diagnose.json of `rapid diagnose critic`?)")
    return data


def paired_rows(base: Mapping[str, Any], other: Mapping[str, Any], base_name: str, name: str
                ) -> Tuple[List[Mapping[str, Any]], List[Mapping[str, Any]]]:
    """Both diagnoses' rows in one scene order; refuses diagnoses of other scenes, scorers or candidate sets."""
    if base.get("scorer", "reward") != other.get("scorer", "reward"):
        raise ValueError(f"{name}: scored by the {other.get('scorer', 'reward')} scorer, {base_name} by the "
                         f"{base.get('scorer', 'reward')} scorer: compare diagnoses of one scorer")
    a = {r["scenario_token"]: r for r in base["rows"]}
    b = {r["scenario_token"]: r for r in other["rows"]}
    if a.keys() != b.keys():
        only_a, only_b = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
        raise ValueError(f"{name}: not the scenes of {base_name} ({len(only_a)} only in {base_name}, {len(only_b)} "
                         f"only in {name}, e.g. {(only_a or only_b)[:3]}): diagnose both with the same data, split, "
                         f"--per-type, --max-scenarios and seed")
    tokens = [r["scenario_token"] for r in base["rows"]]
    differ = [t for t in tokens if not math.isclose(a[t]["gap"], b[t]["gap"], abs_tol=GAP_TOLERANCE)]
    if differ:
        raise ValueError(f"{name}: {len(differ)} of {len(tokens)} scenes have another oracle-over-random gap than in "
                         f"{base_name} (e.g. {differ[0]}: {b[differ[0]]['gap']:.4f} vs {a[differ[0]]['gap']:.4f}): "
                         f"not the same candidate sets (the seed, K, NFE or the bundle's student differ)")
    return [a[t] for t in tokens], [b[t] for t in tokens]


def _verdict(figure: float, se: float, target: float) -> str:
    if not (np.isfinite(figure) and np.isfinite(se)):
        return "–"
    if figure - 2 * se >= target:
        return "met"
    if figure + 2 * se < target:
        return "missed"
    return "not resolved"


def compare(diagnoses: Mapping[str, Mapping[str, Any]], baseline: str) -> Dict[str, Any]:
    """Every figure of every diagnosis ± its SE, its paired difference from `baseline`'s, and the targets' verdicts."""
    if baseline not in diagnoses:
        raise ValueError(f"critic_comparison: the baseline {baseline!r} is not among {list(diagnoses)}")
    out: Dict[str, Any] = {"baseline": baseline, "draws": BOOTSTRAP_DRAWS, "targets": dict(TARGETS), "critics": {}}
    for name, diagnosis in diagnoses.items():
        base_rows, rows = paired_rows(diagnoses[baseline], diagnosis, baseline, name)
        entry: Dict[str, Any] = {"scenes": len(rows)}
        for figure, _ in FIGURES:
            values, statistic = figure_values(rows, figure)
            f = {"value": float(statistic(values)), "se": bootstrap_se(values, statistic)}
            if name != baseline:
                base_values, _ = figure_values(base_rows, figure)
                d = paired_difference(values, base_values, statistic)
                f["difference"] = d["difference"]
                f["difference_se"] = d["se"]
                f["resolved"] = bool(np.isfinite(d["se"]) and abs(d["difference"]) > 2 * d["se"])
            if figure in TARGETS:
                f["target"] = _verdict(f["value"], f["se"], TARGETS[figure])
            entry[figure] = f
        out["critics"][name] = entry
    return out


def markdown(result: Mapping[str, Any]) -> str:
    """The comparison as markdown: a table of figures ± SE, then a table of the paired differences."""
    base = result["baseline"]
    names = list(result["critics"])
    n = result["critics"][base]["scenes"]
    lines = [f"## Critics compared on the same {n} scenes (paired scene bootstrap, {result['draws']} draws)", "",
             "Each figure ± its scene-bootstrap standard error; the targets' verdict: met (two-SE interval above), "
             "missed (below), not resolved (it straddles the target).", ""]
    head = ("critic",) + tuple(label for _, label in FIGURES)
    body = []
    for name in names:
        c = result["critics"][name]
        cells = [name]
        for figure, _ in FIGURES:
            f = c[figure]
            cell = f"{f['value']:.3f} ± {f['se']:.3f}"
            if "target" in f:
                cell += f" ({f['target']} ≥ {result['targets'][figure]})"
            cells.append(cell)
        body.append(cells)
    lines += table(head, body)
    others = [m for m in names if m != base]
    if others:
        lines += ["", f"Paired difference from {base} on the same scenes (bold: resolved, outside 2 SE):", ""]
        body = []
        for name in others:
            c = result["critics"][name]
            cells = [f"{name} − {base}"]
            for figure, _ in FIGURES:
                f = c[figure]
                text = f"{f['difference']:+.3f} ± {f['difference_se']:.3f}"
                cells.append(f"**{text}**" if f["resolved"] else f"{text}, not resolved")
            body.append(cells)
        lines += table(("comparison",) + tuple(label for _, label in FIGURES), body)
    return "\n".join(lines) + "\n"


def run(folders: Sequence[str], baseline: str, names: Sequence[str] = ()) -> Dict[str, Any]:
    """Load the baseline's and every folder's diagnose.json (named by `names`, else by folder name) and compare."""
    paths = [baseline, *[f for f in folders if f != baseline]]
    labels = list(names) if names else [Path(p).name for p in paths]
    if len(labels) != len(paths):
        raise ValueError(f"critic-compare: {len(labels)} names for {len(paths)} diagnoses (the baseline first)")
    if len(set(labels)) != len(labels):
        raise ValueError(f"critic-compare: two diagnoses share a name ({labels}); pass --names")
    return compare({label: load_diagnose(Path(p)) for label, p in zip(labels, paths)}, labels[0])


__all__ = ["compare", "markdown", "run", "load_diagnose", "paired_rows", "figure_values", "FIGURES", "TARGETS"]
