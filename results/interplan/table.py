"""The interPlan table of the synthetic suite from the runs' aggregator files, with paired standard errors.

    python results/interplan/table.py [PLANNER | LABEL=PLANNER ...] [--compare A-B ...] [--against REFERENCE]

Each planner's scenario rows come from `results/interplan/<planner>/aggregator.parquet` (the lane-change part) and
`results/interplan/special/<planner>/aggregator.parquet` (the special part), whichever exist; a scenario's score is
interPlan's (its weighted average times its multipliers, × 100). The aggregate is the mean over the scenarios run,
as interPlan's final score weighs every scenario type 1 and every category has 10. Differences are paired over the
scenarios both planners ran; 2 SE resolves. `--against REFERENCE` adds a column with each planner's paired
difference to REFERENCE (a planner name or label; names may hold "-", which `--compare` cannot take). A planner is a
folder under `results/interplan/` (e.g. `native80/large-rapid`); `LABEL=PLANNER` names its row.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, List

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
CATEGORIES = ["low_traffic_density", "medium_traffic_density", "high_traffic_density", "approaching_construction_zone",
              "avoid_crashed_cars", "jaywalking_pedestrian", "nudge_around_parked_vehicle", "overtake_parked_vehicle"]
SHORT = {"low_traffic_density": "low", "medium_traffic_density": "medium", "high_traffic_density": "high",
         "approaching_construction_zone": "construction", "avoid_crashed_cars": "crashed cars",
         "jaywalking_pedestrian": "jaywalker", "nudge_around_parked_vehicle": "nudge",
         "overtake_parked_vehicle": "overtake"}
SORTS = {"approaching_construction_zone": "ego_sorts_construction_zone", "avoid_crashed_cars": "ego_sorts_stopped_vehicle",
         "jaywalking_pedestrian": "ego_sorts_jaywalking_pedestrian",
         "nudge_around_parked_vehicle": "ego_sorts_stopped_vehicle", "overtake_parked_vehicle": "ego_sorts_stopped_vehicle"}


LABELS: Dict[str, str] = {}  # row label → planner folder (`LABEL=PLANNER` arguments)


def scenario_rows(planner: str) -> pd.DataFrame:
    """Scenario rows (not the per-type and final rows) of the planner's runs, indexed by scenario token."""
    planner = LABELS.get(planner, planner)
    parts = [p for p in (HERE / planner / "aggregator.parquet", HERE / "special" / planner / "aggregator.parquet")
             if p.exists()]
    if not parts:
        raise SystemExit(f"no aggregator.parquet for {planner!r} under {HERE}")
    rows = pd.concat([pd.read_parquet(p) for p in parts])
    rows = rows[rows.log_name.notna()].copy()
    rows["score"] = 100.0 * rows["score"]
    return rows.set_index("scenario")


def table(planners: List[str], against: str = "") -> str:
    extra = f" − {against} (2 SE resolves) |" if against else ""
    head = "| planner | " + " | ".join(SHORT[c] for c in CATEGORIES) + " | all | scenarios |" + extra
    lines = [head, "|" + "---|" * (len(CATEGORIES) + 3 + bool(against))]
    for name in planners:
        rows = scenario_rows(name)
        cells = [f"{rows[rows.scenario_type == c].score.mean():.1f}" if (rows.scenario_type == c).any() else "—"
                 for c in CATEGORIES]
        line = f"| {name} | " + " | ".join(cells) + f" | {rows.score.mean():.1f} | {len(rows)} |"
        if against:
            if name == against:
                line += " — |"
            else:
                r = paired(name, against)
                verdict = "resolved" if abs(r["mean"]) > 2 * r["se"] else "not resolved"
                line += f" {r['mean']:+.1f} ± {r['se']:.1f}, {verdict} |"
        lines.append(line)
    return "\n".join(lines)


def passes(planners: List[str]) -> str:
    """How often each planner passes the obstacle (interPlan's ego_sorts_* multiplier = 1), per special type."""
    special = [c for c in CATEGORIES if c in SORTS]
    lines = ["| planner | " + " | ".join(SHORT[c] for c in special) + " |", "|" + "---|" * (len(special) + 1)]
    for name in planners:
        rows = scenario_rows(name)
        cells = []
        for c in special:
            mine = rows[rows.scenario_type == c]
            cells.append(f"{int((mine[SORTS[c]] == 1).sum())} / {len(mine)}" if len(mine) else "—")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired(a: str, b: str) -> Dict[str, float]:
    ra, rb = scenario_rows(a), scenario_rows(b)
    common = ra.index.intersection(rb.index)
    d = (ra.loc[common, "score"] - rb.loc[common, "score"]).to_numpy(float)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"n": len(d), "mean": float(d.mean()), "se": se}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("planners", nargs="*", default=["idm", "idm_mobil", "teacher", "rapid", "rapid_random"])
    parser.add_argument("--compare", nargs="*", default=[], help="A-B pairs of planner names")
    parser.add_argument("--against", default="", help="a planner every row is paired with")
    args = parser.parse_args()
    planners = []
    for item in args.planners:
        label, _, folder = item.rpartition("=")
        if label:
            LABELS[label] = folder
        if (HERE / folder).exists() or (HERE / "special" / folder).exists():
            planners.append(label or folder)
    print(table(planners, args.against))
    print()
    print(passes(planners))
    for pair in args.compare:
        a, b = pair.split("-", 1)
        r = paired(a, b)
        verdict = "resolved" if abs(r["mean"]) > 2 * r["se"] else "not resolved"
        print(f"{a} − {b}: {r['mean']:+.1f} ± {r['se']:.1f} over {r['n']} scenarios, {verdict}")


if __name__ == "__main__":
    main()
