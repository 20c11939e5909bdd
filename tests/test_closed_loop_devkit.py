"""With nuplan-devkit installed: the harness and the devkit's own closed loop agree, scenario by scenario.

The devkit side is `Simulation` + `SimulationRunner` (what `run_simulation` runs per scenario) with LogFuturePlanner
or IDMPlanner, TracksObservation or IDMAgents, the default two-stage controller, scored by the devkit's metric
classes with the `simulation_closed_loop_*_agents` settings. Whole scenarios (15 s), so this takes about a minute.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (run in the devkit venv for the parity tests)")
pytestmark = pytest.mark.nuplan

from rapid_planner.benchmarks.simulate import (  # noqa: E402
    METRIC_NAMES, devkit_metrics, devkit_scenarios, devkit_simulate, writable_maps)
from rapid_planner.data.scene_builder import NuPlanDataset  # noqa: E402
from rapid_planner.sim.metrics import scenario_metrics  # noqa: E402
from rapid_planner.sim.planner import build_planner  # noqa: E402
from rapid_planner.sim.runner import SimulationConfig, run_scenario  # noqa: E402


@pytest.fixture(scope="module")
def setup():
    data = require_path(OFFICIAL_FEATURES / "data")
    maps = writable_maps(data / "maps")
    dataset = NuPlanDataset(data, maps, "mini")
    tokens = [s.token for s in dataset.scenarios if s.scenario_type != "unknown"][:2]
    return dataset, devkit_scenarios(data, maps, dataset.log_files, tokens), tokens


@pytest.mark.parametrize("planner,agents", [("log_replay", "log"), ("idm", "log"), ("idm", "idm")])
def test_harness_agrees_with_the_devkit(setup, planner, agents):
    dataset, devkit, tokens = setup
    for token in tokens:
        history, _ = devkit_simulate(devkit[token], planner, agents)
        theirs = devkit_metrics(history, devkit[token])
        result = run_scenario(dataset, token, build_planner(planner), SimulationConfig(agents=agents, duration_s=None))
        ours = scenario_metrics(result, dataset.map(result.map_name)).as_dict()
        assert result.num_steps == len(history.data)
        ego = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in history.data])
        assert np.hypot(*(ego - result.ego_states[:, :2]).T).max() < 0.2, token
        for name in METRIC_NAMES[:4]:  # the multipliers: identical
            assert ours[name] == theirs[name], (token, name, ours[name], theirs[name])
        for name in METRIC_NAMES[4:]:
            assert ours[name] == pytest.approx(theirs[name], abs=0.02), (token, name)
        assert ours["score"] == pytest.approx(theirs["score"], abs=0.03), token
