"""interPlan (issue 19): `planner=rapid` and `planner=diffusion_planner` under interPlan's own runner
(`nuplan interplan_simulation`, interPlan's configs on the search path), on a modified scenario of the tiny synthetic
dataset written in interPlan's own scenario filter format.

interPlan is a devkit plugin installed by hand (never vendored); without it (or without the devkit) these tests skip
with the reason.
"""
from __future__ import annotations

import importlib.util
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import REPO_ROOT

HAS_DEVKIT = importlib.util.find_spec("nuplan") is not None
HAS_INTERPLAN = HAS_DEVKIT and importlib.util.find_spec("interplan") is not None
needs_interplan = pytest.mark.skipif(not HAS_INTERPLAN, reason="nuplan-devkit and interPlan are not both installed "
                                                               "(run in the devkit venv with interPlan installed)")
BUNDLE = REPO_ROOT / "checkpoints" / "synthetic-small"
SCENARIO_SECONDS = 30.0  # interPlan simulates every modified scenario for 30 s


def test_interplan_compat_restores_the_removed_collections_alias():
    code = ("import collections, collections.abc\n"
            "assert not hasattr(collections, 'Generator')\n"
            "from rapid_planner.nuplan.run_simulation import interplan_compat\n"
            "interplan_compat(); interplan_compat()\n"
            "assert collections.Generator is collections.abc.Generator\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


@pytest.mark.skipif(not HAS_DEVKIT, reason="nuplan-devkit is not installed (run in the devkit venv)")
def test_a_missing_interplan_says_what_to_install(tmp_path):
    code = ("import sys; sys.modules['interplan'] = None\n"
            "from rapid_planner.nuplan.run_simulation import main\n"
            "sys.exit(main(['interplan_simulation', 'planner=rapid']))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2
    assert "interPlan is not installed" in out.stderr and "pip install --no-deps -e ./interPlan" in out.stderr


def _scenario_token(root: Path) -> tuple:
    """(db file, token) of the first tagged scenario of the test split with 30 s of log after it."""
    for db in sorted((root / "nuplan-v1.1" / "splits" / "test").glob("*.db")):
        with sqlite3.connect(db) as con:
            end = con.execute("SELECT max(timestamp) FROM lidar_pc").fetchone()[0]
            row = con.execute("SELECT lower(hex(lp.token)) FROM scenario_tag st JOIN lidar_pc lp ON "
                              "lp.token = st.lidar_pc_token WHERE lp.timestamp <= ? ORDER BY lp.timestamp LIMIT 1",
                              (end - int((SCENARIO_SECONDS + 1.0) * 1e6),)).fetchone()
        if row:
            return db, row[0]
    pytest.fail(f"no scenario of {root} has {SCENARIO_SECONDS} s of log after it")


def _filter_dir(tmp_path: Path, token: str, modification: str) -> Path:
    """A config dir holding scenario_filter/synthetic_one.yaml in interPlan's format: one token with one
    modification string (e.g. `dlgsoc`: low density, goal straight, conservative agents) and its details entry."""
    folder = tmp_path / "config" / "scenario_filter"
    folder.mkdir(parents=True)
    content = {
        "_target_": "interplan.planning.scenario_builder.benchmark_scenario_filter.BenchmarkScenarioFilter",
        "_convert_": "all", "scenario_types": None, "scenario_tokens": [f"{token}-{modification}"],
        "log_names": None, "map_names": None, "num_scenarios_per_type": None, "limit_total_scenarios": None,
        "timestamp_threshold_s": None, "ego_displacement_minimum_m": None, "ego_start_speed_threshold": None,
        "ego_stop_speed_threshold": None, "speed_noise_tolerance": None, "expand_scenarios": False,
        "remove_invalid_goals": False, "shuffle": False,
        "modifications": {"accel_max": 1, "decel_max": 2, "scenario_specifics": None,
                          "modification_details_dictionary": {token: {
                              "extra_agents_to_spawn": [], "roadblock_locations_to_spawn_agents": [],
                              "goal": {"left": None, "right": None, "straight": None}}}},
    }
    (folder / "synthetic_one.yaml").write_text(yaml.safe_dump(content, sort_keys=False))
    return tmp_path / "config"


def _run(tmp_path: Path, root: Path, overrides, timeout: int = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, NUPLAN_DATA_ROOT=str(root), NUPLAN_MAPS_ROOT=str(root / "maps"),
               NUPLAN_EXP_ROOT=str(tmp_path / "exp"), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "rapid_planner.nuplan.run_simulation", "interplan_simulation",
                           "+simulation=default_interplan_benchmark", *overrides],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path, env=env)


def _run_idm_suite(tmp_path: Path, root: Path, name: str, split: str, tokens) -> Path:
    """The devkit's IDM on filter `name` (in tmp_path/config) in interPlan's runner: every token ran and succeeded;
    returns its aggregator parquet."""
    import pandas as pd

    out = _run(tmp_path, root, [
        "planner=idm_planner", f"scenario_filter={name}",
        f"scenario_builder.data_root={root / 'nuplan-v1.1' / 'splits' / split}", "worker=sequential",
        "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]", f"experiment_name={name}",
        "--config-dir", str(tmp_path / "config")], timeout=1800)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (report_file,) = (tmp_path / "exp").rglob("runner_report.parquet")
    report = pd.read_parquet(report_file)
    assert sorted(report.scenario_name) == list(tokens)
    assert report.succeeded.all(), report.error_message.tolist()
    (aggregate_file,) = (report_file.parent / "aggregator_metric").glob("*.parquet")
    return aggregate_file


@needs_interplan
@pytest.mark.nuplan
def test_both_planners_resolve_in_interplans_runner(synthetic_tiny, tmp_path):
    out = _run(tmp_path, synthetic_tiny, ["planner=diffusion_planner",
                                          f"planner.diffusion_planner.checkpoint_path={BUNDLE / 'teacher.pt'}",
                                          "--cfg", "job"], timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    cfg = yaml.safe_load(out.stdout[out.stdout.index("group:"):])
    assert cfg["planner"]["diffusion_planner"]["_target_"] == "rapid_planner.nuplan.planners.DiffusionPlannerPlanner"
    assert cfg["scenario_builder"]["_target_"].endswith("NuPlanModifiedScenarioBuilder")  # interPlan's, not ours
    (aggregator,) = cfg["metric_aggregator"].values()
    assert aggregator["_target_"].endswith("InterplanWeightedAverageMetricAggregator")


@needs_interplan
@pytest.mark.nuplan
@pytest.mark.slow
def test_rapid_runs_a_modified_synthetic_scenario_in_interplans_runner(synthetic_tiny, tmp_path):
    import pandas as pd

    db, token = _scenario_token(synthetic_tiny)
    config_dir = _filter_dir(tmp_path, token, "dlgsoc")
    out = _run(tmp_path, synthetic_tiny, [
        "planner=rapid", f"planner.rapid.checkpoint={BUNDLE}", "scenario_filter=synthetic_one",
        f"scenario_builder.db_files=[{db}]", f"scenario_builder.data_root={db.parent}", "worker=sequential",
        "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]", "experiment_name=ip",
        "--config-dir", str(config_dir)])
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (report_file,) = (tmp_path / "exp").rglob("runner_report.parquet")
    report = pd.read_parquet(report_file)
    assert report.scenario_name.tolist() == [f"{token}-dlgsoc"]
    assert report.succeeded.all(), report.error_message.tolist()
    assert (report.planner_name == "RAPiDPlanner").all()
    run_dir = report_file.parent
    assert (run_dir / "metrics" / "lane_changes_to_goal.parquet").exists()  # interPlan's own metric
    (aggregate_file,) = (run_dir / "aggregator_metric").glob("*.parquet")
    aggregate = pd.read_parquet(aggregate_file)
    row = aggregate[aggregate.scenario == f"{token}-dlgsoc"]
    assert row.scenario_type.tolist() == ["low_traffic_density"]  # the modification decides the type
    final = aggregate[aggregate.scenario == "final_score"]
    assert len(final) == 1 and 0.0 <= final.score.iloc[0] <= 1.0


@needs_interplan
@pytest.mark.nuplan
@pytest.mark.slow
def test_interplan_spawns_our_special_scenarios_and_scores_them_by_their_type(synthetic_tiny, tmp_path):
    """One scenario of each special type, written by `rapid interplan-suite`, run with the devkit's IDM in interPlan's
    runner: interPlan reads each entry (its `ego_sorts_*` metric fails on a scenario without its obstacle)."""
    import pandas as pd

    from rapid_planner.data import interplan_suite as suite

    written = suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", "train", tmp_path / "config",
                                 name="special_one", categories=list(suite.SPECIAL), per_category=1)
    expected = {t: category for category, ts in written["tokens"].items() for t in ts}
    assert len(expected) == len(suite.SPECIAL)
    aggregate_file = _run_idm_suite(tmp_path, synthetic_tiny, "special_one", "train", sorted(expected))
    aggregate = pd.read_parquet(aggregate_file).set_index("scenario")
    for token, category in expected.items():
        assert aggregate.loc[token, "scenario_type"] == category
    sorts = {"approaching_construction_zone": "ego_sorts_construction_zone",
             "jaywalking_pedestrian": "ego_sorts_jaywalking_pedestrian"}
    for token, category in expected.items():
        metric = sorts.get(category, "ego_sorts_stopped_vehicle")
        assert aggregate.loc[token, metric] in (0.0, 1.0), (token, metric)  # computed: its obstacle exists

    # the same five scenarios in our harness without interPlan (`rapid interplan-native`, our IDM port): the same
    # multiplier metrics on every scenario, and the suite score within 3 points (issue 19's agreement bar)
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.sim.interplan_native import agreement, native_scenarios, read_filter, run_suite
    from rapid_planner.sim.planners import build_planner

    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "train")
    scenarios, _ = native_scenarios(dataset, read_filter(tmp_path / "config" / "scenario_filter" / "special_one.yaml"))
    rows = run_suite(dataset, scenarios, lambda: build_planner("idm"), tmp_path / "native", progress=False)
    assert all(r["status"] == "ok" for r in rows), rows
    found = agreement(pd.DataFrame(rows), pd.read_parquet(aggregate_file))
    assert found["scenarios"] == len(expected)
    assert found["multipliers_agree"] == len(expected), [p for p in found["per_scenario"] if not p["multipliers_agree"]]
    assert abs(found["score_delta"]) <= 3.0, found


@needs_interplan
@pytest.mark.nuplan
@pytest.mark.slow
def test_our_lane_change_scenarios_agree_with_interplans_runner(synthetic_tiny, tmp_path):
    """One lane-change scenario per density, written by `rapid interplan-suite`, with the devkit's IDM in interPlan's
    runner and in our harness (spawned traffic, modified IDM agents, goal route, modified expert): the same multiplier
    metrics on every scenario and the suite score within 3 points (issue 19's agreement bar)."""
    import pandas as pd

    from rapid_planner.data import interplan_suite as suite
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.sim.interplan_native import agreement, native_scenarios, read_filter, run_suite
    from rapid_planner.sim.planners import build_planner

    written = suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", "test", tmp_path / "config",
                                 name="lane_change_one", categories=list(suite.DENSITIES), per_category=1)
    tokens = [t for ts in written["tokens"].values() for t in ts]
    assert len(tokens) == 3
    aggregate_file = _run_idm_suite(tmp_path, synthetic_tiny, "lane_change_one", "test", sorted(tokens))

    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "test")
    scenarios, skipped = native_scenarios(dataset, read_filter(tmp_path / "config" / "scenario_filter" /
                                                               "lane_change_one.yaml"))
    assert skipped == [] and len(scenarios) == 3
    rows = run_suite(dataset, scenarios, lambda: build_planner("idm"), tmp_path / "native", progress=False)
    assert all(r["status"] == "ok" for r in rows), rows
    found = agreement(pd.DataFrame(rows), pd.read_parquet(aggregate_file))
    assert found["scenarios"] == 3
    assert found["multipliers_agree"] == 3, [p for p in found["per_scenario"] if not p["multipliers_agree"]]
    assert abs(found["score_delta"]) <= 3.0, found
