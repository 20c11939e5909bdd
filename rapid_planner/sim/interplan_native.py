"""interPlan's scenarios run in our harness, without interPlan or the devkit (issue 19, item 3).

`rapid interplan-native` reads an interPlan scenario filter (`rapid interplan-suite` writes one), takes its special
(`<token>-s<N>`) and lane-change scenarios, and simulates each for interPlan's 30 s from its base token. The world of
a special scenario is `interplan_objects.SpecialObjects`, the loop `runner.run_scenario`, the tracker our two-stage
controller. Each
scenario is scored with nuPlan's metrics (`sim/metrics.py`) and interPlan's own (`interplan_metrics`). It writes:

- `scenarios/<token>.json`, one per scenario, so a rerun resumes;
- `aggregator.parquet`, rows as interPlan's aggregator writes them: a score column per metric and `score`;
- `summary.md`, the score per type and overall (× 100, as interPlan reports it).

`agreement` sets such a table against interPlan's own `aggregator.parquet` for the same scenarios and planner. It
reports how many scenarios have every multiplier metric equal, and the score differences per scenario and overall.

Lane-change scenarios (`<base>-d…g…o…`) run in the world of `interplan_traffic.LaneChangeTraffic`: interPlan's
spawned traffic as its modified IDM agents, the goal's route and mission goal for the planner, and the modified expert
for the metrics (`interplan_route`). Tokens of neither kind are listed as skipped.
"""
from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.atomic_io import atomic_write_json
from rapid_planner.data.interplan_special import SCENARIO_S, SpecialScenario
from rapid_planner.data.scenarios import ExtractionInfo, ScenarioRef
from rapid_planner.sim.interplan_metrics import SORTS_METRIC, interplan_columns, multiplier_metrics, suite_score
from rapid_planner.sim.interplan_objects import SpecialObjects, pedestrian_activations, special_from_entry
from rapid_planner.sim.interplan_traffic import LaneChangeSpec, LaneChangeTraffic, lane_change_spec
from rapid_planner.sim.metrics import MapQueries, scenario_metrics
from rapid_planner.sim.runner import SimulationConfig, run_scenario

SPECIAL_TOKEN = re.compile(r"^([0-9a-f]+)-s(\d+)$")  # interPlan's special scenario token
INTERPLAN_EXTRACTION = ExtractionInfo(duration_s=SCENARIO_S, offset_s=0.0, subsample_ratio=0.5)  # interPlan's


@dataclass(frozen=True)
class NativeScenario:
    """One scenario of a filter, ready to simulate: a special one (`item`) or a lane-change one (`spec`)."""

    token: str  # interPlan's token
    ref: ScenarioRef  # the base scenario cut to interPlan's 30 s, with interPlan's scenario type
    item: Optional[SpecialScenario] = None  # a special scenario's objects
    activation: Tuple[Optional[int], ...] = ()  # per pedestrian: the iteration it walks from, None: by distance
    spec: Optional[LaneChangeSpec] = None  # a lane-change scenario's traffic and goal

    @property
    def kind(self) -> str:
        return self.ref.scenario_type

    def world(self, builder, state: np.ndarray):
        """The scenario's world for `run_scenario(world=…)`."""
        if self.spec is not None:
            return LaneChangeTraffic(builder, state, self.spec)
        return SpecialObjects(builder, state, self.item, self.activation)


def read_filter(path: Path) -> Dict[str, object]:
    """An interPlan scenario filter yaml (tokens and `modifications.modification_details_dictionary`)."""
    import yaml

    path = Path(path)
    try:
        content = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"interPlan filter {path}: cannot be read ({error})") from error
    if not isinstance(content, dict) or "scenario_tokens" not in content:
        raise ValueError(f"interPlan filter {path}: no scenario_tokens (is it a scenario_filter yaml?)")
    return content


def native_scenarios(dataset, content: Dict[str, object], source: str = "the filter",
                     parts: Sequence[str] = ("special", "lane_change")) -> Tuple[List[NativeScenario], List[str]]:
    """(the filter's scenarios of `parts` found in `dataset`, in filter order; the tokens it skips)."""
    modifications = content.get("modifications") or {}
    details = modifications.get("modification_details_dictionary") or {}
    found, skipped = [], []
    for token in content["scenario_tokens"]:
        token = str(token)
        match = SPECIAL_TOKEN.match(token)
        try:
            spec = None if match else lane_change_spec(token, details, modifications)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
        if match is not None and "special" in parts:
            base, number = match.groups()
            try:
                entry = details[base]["special_scenario"][number]
            except (KeyError, TypeError):
                raise ValueError(f"{source}: {token} has no special_scenario entry {number} in "
                                 f"modification_details_dictionary[{base}]") from None
            ref = dataset.scenario(base)  # NuPlanDataError naming the logs when the token is in none
            ref = dataclasses.replace(ref, scenario_type=str(entry["type"]), extraction=INTERPLAN_EXTRACTION)
            found.append(NativeScenario(token, ref, special_from_entry(ref, entry), pedestrian_activations(entry)))
        elif spec is not None and "lane_change" in parts:
            ref = dataclasses.replace(dataset.scenario(spec.base), scenario_type=spec.scenario_type,
                                      extraction=INTERPLAN_EXTRACTION)
            found.append(NativeScenario(token, ref, spec=spec))
        else:
            skipped.append(token)
    return found, skipped


def run_one(dataset, scenario: NativeScenario, planner) -> Dict[str, object]:
    """Simulate one scenario and return its aggregator row (interPlan's columns and `score`)."""
    result = run_scenario(dataset, scenario.ref, planner, SimulationConfig(agents="log", duration_s=None),
                          world=scenario.world)
    vector_map = dataset.map(result.map_name)
    metrics = scenario_metrics(result, vector_map)
    columns = interplan_columns(result, metrics, vector_map, scenario.kind, scenario.item, MapQueries(vector_map))
    return {"scenario": scenario.token, "log_name": result.log_name, "scenario_type": scenario.kind,
            "planner_name": result.planner_name, **columns, "steps": result.num_steps,
            "planner_ms_mean": 1e3 * float(np.mean(result.planner_times_s))}


def run_suite(dataset, scenarios: Sequence[NativeScenario], planner_factory: Callable[[], object], out: Path,
              progress: bool = True) -> List[Dict[str, object]]:
    """Every scenario not yet in `out/scenarios/` (resumable), then all rows in filter order. A scenario that raises
    is recorded with status 'failed' and its error, and the run goes on."""
    from tqdm import tqdm

    out = Path(out)
    rows = []
    for scenario in tqdm(scenarios, desc="interplan-native", unit="scenario", disable=not progress):
        path = out / "scenarios" / f"{scenario.token}.json"
        if path.exists():
            rows.append(json.loads(path.read_text()))
            continue
        try:
            row = {**run_one(dataset, scenario, planner_factory()), "status": "ok"}
        except Exception as error:  # one failing scenario is recorded and does not stop the suite
            row = {"scenario": scenario.token, "scenario_type": scenario.kind, "status": "failed",
                   "error": f"{type(error).__name__}: {error}"}
        atomic_write_json(path, row, default=float)
        rows.append(row)
    return rows


def summary(rows: Sequence[Dict[str, object]], title: str) -> str:
    """Markdown: the score per scenario type and overall (× 100), and the failures."""
    ok = [r for r in rows if r.get("status", "ok") == "ok"]
    scores = suite_score(ok)
    lines = [f"# {title}", "", "| scenario type | scenarios | interPlan score | passes the obstacle |", "|---|---|---|---|"]
    for kind in sorted({str(r["scenario_type"]) for r in ok}):
        these = [r for r in ok if r["scenario_type"] == kind]
        passes = sum(int(r.get(SORTS_METRIC[kind]) == 1.0) for r in these) if kind in SORTS_METRIC else 0
        lines.append(f"| {kind} | {len(these)} | {100 * scores[kind]:.1f} | {passes} / {len(these)} |")
    lines.append(f"| all | {len(ok)} | {100 * scores['final_score']:.1f} | |")
    failed = [r for r in rows if r.get("status") == "failed"]
    if failed:
        lines += ["", f"{len(failed)} failed:"] + [f"- {r['scenario']}: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def write_outputs(rows: Sequence[Dict[str, object]], out: Path, title: str) -> str:
    """`aggregator.parquet` (the scored rows) and `summary.md`; returns the summary."""
    import pandas as pd

    out = Path(out)
    ok = [r for r in rows if r.get("status", "ok") == "ok"]
    pd.DataFrame(ok).to_parquet(out / "aggregator.parquet", index=False)
    text = summary(rows, title)
    (out / "summary.md").write_text(text)
    return text


# ------------------------------------------------------------------------------------------------ agreement
def agreement(native, interplan) -> Dict[str, object]:
    """Our rows against interPlan's aggregator rows (DataFrames) for the same scenarios: per scenario whether every
    multiplier metric of its type agrees, the score difference, and the suite scores of both (× 100)."""
    theirs = interplan[interplan["scenario_type"] != "final_score"].dropna(subset=["log_name"])
    theirs = theirs.set_index("scenario")
    ours = native.set_index("scenario")
    common = [s for s in ours.index if s in theirs.index]
    per: List[Dict[str, object]] = []
    for token in common:
        kind = str(ours.loc[token, "scenario_type"])
        mult = multiplier_metrics(kind)
        differ = [m for m in mult if not np.isclose(float(ours.loc[token, m]), float(theirs.loc[token, m]))]
        per.append({"scenario": token, "scenario_type": kind, "multipliers_agree": not differ,
                    "differing": differ, "score_native": float(ours.loc[token, "score"]),
                    "score_interplan": float(theirs.loc[token, "score"]),
                    "ep_native": float(ours.loc[token, "ego_progress_along_expert_route"]),
                    "ep_interplan": float(theirs.loc[token, "ego_progress_along_expert_route"])})
    ours_rows = [{"scenario_type": p["scenario_type"], "score": p["score_native"]} for p in per]
    theirs_rows = [{"scenario_type": p["scenario_type"], "score": p["score_interplan"]} for p in per]
    native_suite, interplan_suite = suite_score(ours_rows), suite_score(theirs_rows)
    deltas = np.array([p["score_native"] - p["score_interplan"] for p in per])
    return {
        "scenarios": len(per), "only_native": sorted(set(ours.index) - set(common)),
        "only_interplan": sorted(set(theirs.index) - set(common)),
        "multipliers_agree": int(sum(p["multipliers_agree"] for p in per)),
        "multipliers_agree_fraction": float(np.mean([p["multipliers_agree"] for p in per])) if per else float("nan"),
        "score_native": 100 * native_suite["final_score"], "score_interplan": 100 * interplan_suite["final_score"],
        "score_delta": 100 * (native_suite["final_score"] - interplan_suite["final_score"]),
        "per_type": {k: {"native": 100 * native_suite[k], "interplan": 100 * interplan_suite[k]}
                     for k in native_suite if k != "final_score"},
        "scenario_delta_abs_mean": 100 * float(np.abs(deltas).mean()) if len(deltas) else float("nan"),
        "scenario_delta_abs_max": 100 * float(np.abs(deltas).max()) if len(deltas) else float("nan"),
        "per_scenario": per}


__all__ = ["NativeScenario", "read_filter", "native_scenarios", "run_one", "run_suite", "summary",
           "write_outputs", "agreement", "INTERPLAN_EXTRACTION"]
