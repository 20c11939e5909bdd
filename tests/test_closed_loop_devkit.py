"""With nuplan-devkit installed: the harness and the devkit's own closed loop agree, scenario by scenario.

The devkit side is `Simulation` + `SimulationRunner` (what `run_simulation` runs per scenario) with LogFuturePlanner
or IDMPlanner, TracksObservation or IDMAgents, the default two-stage controller, scored by the devkit's metric
classes with the `simulation_closed_loop_*_agents` settings. Whole scenarios (15 s) on two data sources:
`official` (two tagged scenarios of the official_features logs, real nuPlan data) and `synthetic` (8 benchmark-type
scenarios, 15 s apart, of a tiny generated synthetic dataset). The bar on each: identical multiplier metrics on
>= 95 % of the scenarios and mean |ΔCLS| <= 0.03; where the multipliers agree, the ego paths are within 0.2 m
(0.5 m with reactive agents) and the weighted metrics within 0.02. About a minute for `official`, several for
`synthetic` (marked slow).
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (run in the devkit venv for the parity tests)")
pytestmark = pytest.mark.nuplan

from rapid_planner.benchmarks.simulate import (  # noqa: E402
    METRIC_NAMES, devkit_metrics, devkit_scenarios, devkit_simulate, writable_maps)
from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES, ScenarioFilter  # noqa: E402
from rapid_planner.data.scene_builder import NuPlanDataset  # noqa: E402
from rapid_planner.sim.metrics import scenario_metrics  # noqa: E402
from rapid_planner.sim.planners import build_planner  # noqa: E402
from rapid_planner.sim.runner import SimulationConfig, run_scenario  # noqa: E402

SYNTHETIC_SCENARIOS = 8  # scenarios of the synthetic comparison
# The synthetic town's train split: every benchmark-type scenario of its tiny preset has a route of >= 2 roadblocks,
# which the devkit's IDMPlanner asserts (about a third of the tiny val / test scenarios have a one-roadblock route).
SYNTHETIC_SPLIT = "train"


@pytest.fixture(scope="module")
def official():
    data = require_path(OFFICIAL_FEATURES / "data")
    maps = writable_maps(data / "maps")
    dataset = NuPlanDataset(data, maps, "mini")
    tokens = [s.token for s in dataset.scenarios if s.scenario_type != "unknown"][:2]
    return dataset, devkit_scenarios(data, maps, dataset.log_files, tokens), tokens


@pytest.fixture(scope="module")
def synthetic(synthetic_tiny):
    flt = ScenarioFilter(scenario_types=list(DEVKIT_MAPPED_TYPES), timestamp_threshold_s=15.0)
    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", SYNTHETIC_SPLIT, flt)
    tokens = [s.token for s in dataset.scenarios][:SYNTHETIC_SCENARIOS]
    assert len(tokens) == SYNTHETIC_SCENARIOS, f"the tiny synthetic {SYNTHETIC_SPLIT} split has {len(tokens)} scenarios"
    return dataset, devkit_scenarios(synthetic_tiny, synthetic_tiny / "maps", dataset.log_files, tokens), tokens


def _compare(dataset, scenario, token, planner, agents):
    """(harness metrics, devkit metrics, max ego position gap [m], harness steps, devkit steps) of one scenario."""
    history, _ = devkit_simulate(scenario, planner, agents)
    theirs = devkit_metrics(history, scenario)
    result = run_scenario(dataset, token, build_planner(planner), SimulationConfig(agents=agents, duration_s=None))
    ours = scenario_metrics(result, dataset.map(result.map_name)).as_dict()
    ego = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in history.data])
    n = min(len(ego), len(result.ego_states))
    gap = float(np.hypot(*(ego[:n] - result.ego_states[:n, :2]).T).max())
    return ours, theirs, gap, result.num_steps, len(history.data)


CASES = [("log_replay", "log"), ("idm", "log"), ("idm", "idm")]  # (planner, agents)
# [m] largest ego position gap over a scenario where the multipliers agree. With reactive agents the two IDM
# implementations feed back into each other: behind a braking reactive lead the ego's speed differs by ~0.03 m/s and
# the gap grows smoothly to 0.24 m over 15 s on one synthetic scenario (0.013 m on the official ones).
EGO_GAP_M = {"log": 0.2, "idm": 0.5}


@pytest.mark.slow
@pytest.mark.parametrize("source", ["official", "synthetic"])
@pytest.mark.parametrize("planner,agents", CASES)
def test_harness_agrees_with_the_devkit(request, source, planner, agents):
    dataset, devkit, tokens = request.getfixturevalue(source)
    same_multipliers, cls_gaps, report = [], [], []
    for token in tokens:
        ours, theirs, gap, steps, devkit_steps = _compare(dataset, devkit[token], token, planner, agents)
        assert steps == devkit_steps, token  # same scenario length: the same scenario was simulated
        differ = [name for name in METRIC_NAMES[:4] if ours[name] != theirs[name]]
        same_multipliers.append(not differ)
        cls_gaps.append(abs(ours["score"] - theirs["score"]))
        report.append((token, round(ours["score"], 3), round(theirs["score"], 3), round(gap, 3), differ))
        if not differ:  # same multipliers: the ego drove the same way, so the weighted metrics are close too
            assert gap < EGO_GAP_M[agents], (token, gap)
            for name in METRIC_NAMES[4:]:
                assert ours[name] == pytest.approx(theirs[name], abs=0.02), (token, name, ours[name], theirs[name])
    print(f"{source} {planner}/{agents}: identical multipliers on {np.mean(same_multipliers):.0%} of {len(tokens)}, "
          f"mean |dCLS| {np.mean(cls_gaps):.4f}; (token, harness CLS, devkit CLS, max ego gap m, differing): {report}")
    # The bar: identical multiplier metrics on >= 95 % of the scenarios and mean |ΔCLS| <= 0.03.
    assert np.mean(same_multipliers) >= 0.95, report
    assert np.mean(cls_gaps) <= 0.03, report
