"""The lock-step batched closed loop (`rapid_planner.sim.lockstep`, `rapid simulate --batch-scenarios`): every planner
kind gives each scenario the history `run_scenario` gives it (rule-based planners to the last digit, learned ones to
float32 rounding of the batched networks), a scenario's plans do not depend on its batch mates, a failing scenario
leaves the batch without touching the others, and the records `simulate_scenarios` writes match batch 1's."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.policy import model_cache
from rapid_planner.sim.learned_planner import RAPiDPlanner, TeacherPlanner
from rapid_planner.sim.lockstep import default_batch_scenarios, run_lockstep
from rapid_planner.sim.metrics import scenario_metrics
from rapid_planner.sim.planners import build_planner
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from rapid_planner.sim.simulate import DatasetSpec, PlannerSpec, simulate_scenarios, summarize

SHORT = SimulationConfig(duration_s=0.6)


def assert_poses_close(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """x, y within `atol`, headings within `atol` modulo 2π (an untrained network's headings sit near ±π too)."""
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    assert np.abs(wrap_angle(a[..., 2] - b[..., 2])).max() <= atol


@pytest.fixture(scope="module")
def tiny(synthetic_tiny):
    return NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "test")


@pytest.fixture(scope="module")
def tokens(tiny):
    """22 scenarios of the tiny test split, of several types and both of its logs."""
    tagged = [s.token for s in tiny.scenarios if s.scenario_type != "unknown"]
    assert len(tagged) >= 22
    return tagged[::max(1, len(tagged) // 22)][:22]


@pytest.fixture(scope="module")
def bundle():
    """The shipped trained small bundle: its plans are smooth functions of the scene (an untrained network's are not,
    and amplify float32 rounding into metres within a few closed-loop steps)."""
    folder = Path(__file__).resolve().parents[1] / "checkpoints" / "synthetic-small"
    if not (folder / "critic.pt").exists():
        pytest.skip(f"the shipped bundle {folder} is absent")
    return folder


@pytest.fixture(autouse=True)
def fresh_cache():
    model_cache.clear()
    yield
    model_cache.clear()


def _factory(kind: str, bundle):
    if kind == "teacher":
        return lambda: TeacherPlanner(checkpoint=str(bundle / "teacher.pt"), device="cpu", seed=3)
    if kind == "rapid":
        return lambda: RAPiDPlanner(str(bundle / "teacher.pt"), str(bundle / "student.pt"), str(bundle / "critic.pt"),
                                    device="cpu", seed=3, num_candidates=8)
    return lambda: build_planner(kind)


@pytest.mark.parametrize("agents", ["log", "idm"])
@pytest.mark.parametrize("kind", ["log_replay", "idm"])
def test_rule_based_planners_match_run_scenario_to_the_last_digit(tiny, tokens, kind, agents):
    config = SimulationConfig(agents=agents, duration_s=0.6)
    lock = dict(run_lockstep(tiny, tokens, _factory(kind, None), config, batch_scenarios=5))
    assert sorted(lock) == sorted(tokens)
    for token in tokens:
        alone = run_scenario(tiny, token, _factory(kind, None)(), config)
        np.testing.assert_array_equal(lock[token].ego_states, alone.ego_states)
        np.testing.assert_array_equal(lock[token].plans, alone.plans)
        assert [f.track_ids for f in lock[token].observations] == [f.track_ids for f in alone.observations]
        np.testing.assert_array_equal(np.concatenate([f.pose for f in lock[token].observations]),
                                      np.concatenate([f.pose for f in alone.observations]))


@pytest.mark.parametrize("kind", ["teacher", "rapid"])
def test_learned_planners_match_run_scenario(tiny, tokens, bundle, kind):
    """One batched model call a step for 5 scenarios gives each the closed loop it has alone (float32 rounding of
    the batched matmuls apart), and batch 1 is `run_scenario` exactly."""
    factory = _factory(kind, bundle)
    lock = dict(run_lockstep(tiny, tokens, factory, SHORT, batch_scenarios=5))
    assert all(r.planner_reports[0]["batch"] == 5.0 for r in list(lock.values())[:5])
    for token in tokens:
        alone = run_scenario(tiny, token, factory(), SHORT)
        assert_poses_close(lock[token].plans, alone.plans, 1e-3)
        np.testing.assert_allclose(lock[token].ego_states[:, :2], alone.ego_states[:, :2], atol=1e-3)
        ours, theirs = (scenario_metrics(r, tiny.map(r.map_name)).as_dict() for r in (lock[token], alone))
        assert ours["score"] == pytest.approx(theirs["score"], abs=1e-6)
    one = dict(run_lockstep(tiny, tokens[:3], factory, SHORT, batch_scenarios=1))
    for token in tokens[:3]:
        np.testing.assert_array_equal(one[token].plans, run_scenario(tiny, token, factory(), SHORT).plans)


def test_a_scenarios_plans_do_not_depend_on_its_batch_mates(tiny, tokens, bundle):
    factory = _factory("rapid", bundle)
    first = dict(run_lockstep(tiny, [tokens[0]] + tokens[1:4], factory, SHORT, batch_scenarios=4))
    second = dict(run_lockstep(tiny, tokens[10:13] + [tokens[0]], factory, SHORT, batch_scenarios=4))
    assert_poses_close(first[tokens[0]].plans, second[tokens[0]].plans, 1e-4)
    # and another seed does change them (the noise stream is the scenario's, not a shared one)
    other = dict(run_lockstep(tiny, [tokens[0]], lambda: RAPiDPlanner(
        str(bundle / "teacher.pt"), str(bundle / "student.pt"), str(bundle / "critic.pt"), device="cpu", seed=4,
        num_candidates=8), SHORT))
    assert np.abs(other[tokens[0]].plans - first[tokens[0]].plans).max() > 1e-4


class _FailingOn(RAPiDPlanner):
    """RAPiD whose features fail for one scenario (a corrupt scene in a batch)."""

    bad: str = ""

    @classmethod
    def plan_batch(cls, planners, scenes):
        for scene in scenes:
            if scene.scenario_token == cls.bad and scene.iteration == 2:
                raise ValueError(f"scene of {cls.bad} has NaN features")
        return super().plan_batch(planners, scenes)


def test_a_failing_scenario_leaves_the_batch_without_disturbing_the_others(tiny, tokens, bundle):
    _FailingOn.bad = tokens[1]
    factory = lambda: _FailingOn(str(bundle / "teacher.pt"), str(bundle / "student.pt"),  # noqa: E731
                                 str(bundle / "critic.pt"), device="cpu", seed=3, num_candidates=8)
    lock = dict(run_lockstep(tiny, tokens[:4], factory, SHORT, batch_scenarios=4))
    assert isinstance(lock[tokens[1]], ValueError) and "NaN features" in str(lock[tokens[1]])
    healthy = dict(run_lockstep(tiny, [tokens[0], tokens[2], tokens[3]], _factory("rapid", bundle), SHORT,
                                batch_scenarios=3))
    for token in (tokens[0], tokens[2], tokens[3]):
        assert_poses_close(lock[token].plans, healthy[token].plans, 1e-4)


def test_simulate_scenarios_batched_writes_the_records_of_batch_one(tiny, tokens, bundle, synthetic_tiny, tmp_path):
    spec = DatasetSpec(str(synthetic_tiny), str(synthetic_tiny / "maps"), "test")
    factory = PlannerSpec("rapid", checkpoints={r: str(bundle / f"{r}.pt") for r in ("teacher", "student", "critic")},
                          device="cpu", options={"seed": 1, "num_candidates": 8})
    chosen = tokens[:6]
    one = simulate_scenarios(spec, chosen, factory, SHORT, tmp_path / "b1", progress=False)
    # a resumed batched run: two scenarios already done, the other four in one lock-step batch
    for token in chosen[:2]:
        (tmp_path / "b4" / "scenarios").mkdir(parents=True, exist_ok=True)
        (tmp_path / "b4" / "scenarios" / f"{token}.json").write_text(
            (tmp_path / "b1" / "scenarios" / f"{token}.json").read_text())
    four = simulate_scenarios(spec, chosen, factory, SHORT, tmp_path / "b4", progress=False, batch_scenarios=4)
    assert [r["token"] for r in four] == chosen and all(r["status"] == "ok" for r in four)
    for a, b in zip(one, four):
        assert b["score"] == pytest.approx(a["score"], abs=1e-6)
        assert {"scene_ms_mean", "tracking_ms_mean", "agents_ms_mean", "encoder_mean"} <= set(b)
    assert json.loads((tmp_path / "b4" / "scenarios" / f"{chosen[3]}.json").read_text())["batch_mean"] == 4.0
    assert summarize(four)["score"] == pytest.approx(summarize(one)["score"], abs=1e-6)


def test_default_batch_and_bad_batch():
    assert default_batch_scenarios("cpu") == 8 and default_batch_scenarios("cuda") == 64
    with pytest.raises(ValueError, match="batch_scenarios must be ≥ 1"):
        list(run_lockstep(None, ["x"], lambda: None, SHORT, batch_scenarios=0))


def test_bench_simulate_times_every_stage(tiny, tokens):
    """`rapid bench simulate`'s pass: steps/s and ms per scenario-step of each stage, metrics apart."""
    from rapid_planner.benchmarks.lockstep import time_batch

    row = time_batch(tiny, tokens[:3], _factory("log_replay", None), SHORT, batch=2)
    assert row["batch"] == 2 and row["steps"] == 3 * 6 and row["steps_per_s"] > 0
    assert row["scene"] > 0 and row["tracking"] > 0 and row["metrics"] > 0 and row["network"] == 0.0


def test_batched_workers_write_every_record(tokens, synthetic_tiny, tmp_path):
    """`--workers 2 --batch-scenarios 2`: shards of lock-step batches in two processes, the records of batch 1."""
    spec = DatasetSpec(str(synthetic_tiny), str(synthetic_tiny / "maps"), "test")
    factory = PlannerSpec("idm")
    chosen = tokens[:6]
    one = simulate_scenarios(spec, chosen, factory, SHORT, tmp_path / "one", progress=False)
    two = simulate_scenarios(spec, chosen, factory, SHORT, tmp_path / "two", workers=2, progress=False,
                             batch_scenarios=2)
    assert [r["token"] for r in two] == chosen
    assert [r["score"] for r in two] == [r["score"] for r in one]
    assert sorted(p.stem for p in (tmp_path / "two" / "scenarios").glob("*.json")) == sorted(chosen)
