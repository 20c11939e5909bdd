"""Each candidate's closed-loop outcome (`rapid_planner.diagnostics.closed_loop_outcomes`): the committed plan is what
the ego drives until the deployed planner takes over, the outcome separates a plan that follows the expert from one
that stops, the runs of one scenario share the continuation's noise, and a saved file is only reused for its plans."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
from rapid_planner.diagnostics import closed_loop_outcomes as clo
from rapid_planner.geometry.frames import ego_to_global, global_to_ego
from rapid_planner.sim.idm_planner import IDMPlanner
from rapid_planner.sim.lockstep import run_lockstep
from rapid_planner.sim.planner import Planner
from rapid_planner.sim.runner import SimulationConfig, run_scenario


class _Straight(Planner):
    """Plans 2 m per step straight ahead of the current pose; counts its calls (a stand-in continuation)."""

    def __init__(self):
        self.calls = 0

    def initialize(self, initialization) -> None:
        self.calls = 0

    def compute_plan(self, scene):
        self.calls += 1
        steps = np.arange(1, 81)[:, None] * np.array([0.2, 0.0, 0.0])
        return ego_to_global(steps, scene.ego.current)


@pytest.fixture(scope="module")
def tiny(synthetic_tiny):
    return NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "test",
                         config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))


@pytest.fixture(scope="module")
def scenario(tiny):
    return next(s for s in tiny.scenarios if s.scenario_type != "unknown")


def _expert_and_stop(tiny, scenario):
    scene = tiny.build_scene(scenario, 0)
    expert = scene.ego_future.rear_axle[:80]
    stop = np.repeat(scene.ego.current[None], 80, axis=0)
    return scene, expert, stop


@pytest.mark.slow
def test_committed_plan_is_driven_then_the_continuation_plans(tiny, scenario):
    scene, expert, _ = _expert_and_stop(tiny, scenario)
    then = _Straight()
    planner = clo.CommittedPlanner(expert, commit_steps=5, then=then)
    seen = []
    result = run_scenario(tiny, scenario, planner, SimulationConfig(duration_s=1.0),
                          on_step=lambda r: seen.append(r.plan))
    assert then.calls == len(seen) - 5 > 0  # the continuation plans from iteration 5 on, never before
    np.testing.assert_allclose(seen[0], expert)
    np.testing.assert_allclose(seen[3][:-3], expert[3:])  # at iteration i: the plan from its pose i on
    assert planner.batch_key() is None  # committed plans are tracked alone
    np.testing.assert_allclose(result.ego_states[0, :2], scene.ego.current[:2], atol=0.5)
    with pytest.raises(ValueError, match="plans from t = 0"):
        clo.CommittedPlanner(expert, 5, IDMPlanner())
    with pytest.raises(ValueError, match="commit_steps"):
        clo.CommittedPlanner(expert[:4], 5, then)


@pytest.mark.slow
def test_outcome_tells_the_expert_from_a_stop_and_labels_runs_of_one_scenario(tiny, scenario):
    scene, expert, stop = _expert_and_stop(tiny, scenario)
    config = clo.OutcomeConfig(commit_steps=40, duration_s=4.0, batch_scenarios=3)
    outcomes = clo.simulate_outcomes(tiny, [scenario], [np.stack([expert, stop, expert])], _Straight, config,
                                     progress=False)[0]
    assert outcomes[0] == outcomes[2]  # the same plan, the same outcome, whatever its batch slot
    assert outcomes[0]["ego_progress_along_expert_route"] > 0.9 > outcomes[1]["ego_progress_along_expert_route"]
    assert outcomes[0]["score"] > outcomes[1]["score"]
    labels = [("a", 0), ("a", 1)]
    ran = dict(run_lockstep(tiny, [scenario, scenario], iter([IDMPlanner(), IDMPlanner()]).__next__,
                            SimulationConfig(duration_s=0.3), batch_scenarios=2, labels=labels))
    assert set(ran) == set(labels)  # one scenario twice, told apart by its labels
    with pytest.raises(ValueError, match="labels"):
        list(run_lockstep(tiny, [scenario], IDMPlanner, labels=labels))


def test_saved_outcomes_are_reused_only_for_their_plans(tiny, scenario, tmp_path):
    scene, expert, stop = _expert_and_stop(tiny, scenario)
    ego = np.stack([global_to_ego(expert, scene.ego.current), global_to_ego(stop, scene.ego.current)])
    outcomes = [[{"score": 0.9}, {"score": 0.1}]]
    path = tmp_path / "outcomes-log.json"
    clo.save(path, clo.OutcomeConfig(), {"continuation": "x"}, [scene], [ego], outcomes)
    loaded = clo.load(path, [scene], [ego])
    assert loaded["outcomes"] == outcomes and loaded["config"]["agents"] == "log"
    np.testing.assert_allclose(clo.scores(loaded["outcomes"][0]), [0.9, 0.1])
    with pytest.raises(ValueError, match=f"{path}.*not the diagnose's"):
        clo.load(path, [scene], [ego + 0.5])
    with pytest.raises(ValueError, match="not the diagnose's"):
        clo.load(path, [scene], [ego[:1]])
    path.write_text(json.dumps({"scenes": [{"scenario_token": "other", "plans": [], "outcomes": []}],
                                "config": {}, "source": {}}))
    with pytest.raises(ValueError, match="has no outcomes for scenario"):
        clo.load(path, [scene], [ego])
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not a closed-loop outcomes file"):
        clo.load(path, [scene], [ego])
