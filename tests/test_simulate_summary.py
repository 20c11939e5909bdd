"""`rapid simulate`'s summary (`summarize`, `write_outputs`): a failed scenario counts as 0 in every mean, CLS
included (nuPlan-style), and is listed with its error."""
from __future__ import annotations

import math
from typing import List

import numpy as np
import pandas as pd

from rapid_planner.sim.simulate import METRIC_COLUMNS, scenario_value, summarize, write_outputs


def ok_record(token: str, score: float, scenario_type: str = "following_lane_with_lead") -> dict:
    metrics = {c: 0.8 for c in METRIC_COLUMNS}
    metrics["score"] = score
    return {"token": token, "scenario_type": scenario_type, "log_name": "l", "map_name": "m", "status": "ok",
            "steps": 150, "simulation_s": 3.0, "metrics_s": 0.1, "planner_ms_mean": 4.0, "step_ms_mean": 5.0,
            **metrics}


def failed_record(token: str, scenario_type: str = "changing_lane") -> dict:
    return {"token": token, "scenario_type": scenario_type, "log_name": "l", "map_name": "m", "status": "failed",
            "error": "RuntimeError: planner exploded", "traceback": "Traceback ...", "simulation_s": 1.0}


def records() -> List[dict]:
    return [ok_record("a", 0.9), ok_record("b", 0.6), ok_record("c", 0.9, "changing_lane"), failed_record("d")]


def test_a_failed_scenario_counts_as_zero_in_every_mean():
    summary = summarize(records())
    assert (summary["scenarios"], summary["finished"], summary["failed"]) == (4, 3, 1)
    assert math.isclose(summary["score"], (0.9 + 0.6 + 0.9 + 0.0) / 4)  # not the 0.8 of the finished ones
    for column in METRIC_COLUMNS:
        if column != "score":
            assert math.isclose(summary[column], 3 * 0.8 / 4), column
    # timings stay over the scenarios that ran
    assert math.isclose(summary["steps_per_s"], 450 / 9.0) and summary["planner_ms_mean"] == 4.0
    assert scenario_value(failed_record("x"), "score") == 0.0 and scenario_value(ok_record("y", 0.7), "score") == 0.7


def test_summary_counts_all_scenarios_and_lists_the_failures(tmp_path):
    text = write_outputs(records(), tmp_path, "one failure")
    lines = text.splitlines()
    header = [c.strip() for c in lines[2].strip("|").split("|")]
    row = [c.strip() for c in lines[4].strip("|").split("|")]
    assert row[header.index("CLS")] == f"{0.6:.4f}"
    assert row[header.index("scenarios")] == "4" and row[header.index("failed")] == "1"
    assert "| changing_lane | 2 | 1 | 0.4500 |" in text  # the per-type mean counts the failure as 0 too
    assert "| following_lane_with_lead | 2 | 0 | 0.7500 |" in text
    failures = text[text.index("## Failed scenarios"):]
    assert "- `d` (changing_lane): RuntimeError: planner exploded" in failures
    assert "1 of 4 scenarios failed" in failures
    assert "Traceback" not in text
    assert math.isclose(float(pd.read_csv(tmp_path / "summary.csv")["score"][0]), 0.6)
    # the parquet rows read back (NaN metrics on the failed row) summarize the same way
    again = summarize(pd.read_parquet(tmp_path / "results.parquet").to_dict("records"))
    assert math.isclose(again["score"], 0.6) and again["failed"] == 1


def test_without_failures_the_summary_has_no_failure_list(tmp_path):
    text = write_outputs([ok_record("a", 0.5), ok_record("b", 0.7)], tmp_path)
    assert "Failed scenarios" not in text
    assert math.isclose(summarize([ok_record("a", 0.5), ok_record("b", 0.7)])["score"], np.mean([0.5, 0.7]))
