"""What each candidate does to the closed loop: the outcome a within-state ranking is meant to predict (issue 18).

    rapid diagnose critic --checkpoint B --data-root D --maps-root D/maps --split val --per-type 2 \
        --closed-loop log --commit-steps 10 --closed-loop-duration 8 --out O

`rapid diagnose critic` ranks each scene's candidates against the open-loop PDM score. Whether that ranking is the
one closed loop needs is measured here. For each diagnosed scene (a scenario at its first iteration) and each plan
of its full candidate set (`critic_ranking.candidate_sets`), the scenario is simulated closed loop
(`sim.lockstep.run_lockstep`; the runner's tracker, agents and metrics) with a `CommittedPlanner`:
- for the first `commit_steps` iterations the ego drives that plan (at iteration i the plan from its pose i on,
  tracked as any plan is: a choice held, where the deployed planner re-chooses every 0.1 s);
- then the deployed planner takes over (`continuation`, the bundle's RAPiD as shipped) until `duration_s`.
The plan's outcome is the run's closed-loop score (CLS, nuPlan's metrics, `sim.metrics.scenario_metrics`) and its
sub-metrics. Every run of a scene starts from the same state, and its continuation draws the same noise stream (the
planner re-seeds per scenario), so the runs of one scene differ only by the committed plan.

The outcomes depend on the plans and the continuation, not on the critic being diagnosed: they are computed once,
written to `outcomes-<agents>.json` with the plans they belong to, and reused (`--outcomes FILE`) for any critic
of the same bundle; a file whose plans differ from the scene's is refused.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Hashable, List, Optional, Sequence

import numpy as np

from rapid_planner.atomic_io import atomic_write_json
from rapid_planner.data.scene import Scene
from rapid_planner.sim.lockstep import default_batch_scenarios, run_lockstep
from rapid_planner.sim.metrics import scenario_metrics
from rapid_planner.sim.planner import Planner, PlannerInitialization
from rapid_planner.sim.runner import SimulationConfig

OUTCOME_METRICS = ("score", "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                   "ego_progress_along_expert_route", "time_to_collision_within_bound", "ego_is_comfortable")
PLAN_CHECK_ATOL = 1e-6  # [m, rad] a stored plan and the scene's must agree to this (same bundle, seed and data)


@dataclass
class OutcomeConfig:
    """How each candidate's closed-loop outcome is measured."""

    agents: str = "log"  # the closed loop's agents: log (non-reactive) or idm (reactive)
    commit_steps: int = 10  # iterations (0.1 s each) the ego drives the candidate before the deployed planner
    duration_s: float = 8.0  # [s] simulated time of each run (capped at the scenario's length)
    batch_scenarios: Optional[int] = None  # runs advanced in lock step (None: the device's default)


class CommittedPlanner(Planner):
    """Drives a fixed global plan [F, 3] (poses at t = 0.1 … F·0.1 s from the first iteration) for `commit_steps`
    iterations, then plans as `then` (a planner whose plans start at t = dt, as RAPiD's do)."""

    def __init__(self, plan: np.ndarray, commit_steps: int, then: Planner) -> None:
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] != 3 or len(plan) < commit_steps + 2:
            raise ValueError(f"a committed plan must be [F ≥ commit_steps + 2, 3], got {plan.shape} for "
                             f"commit_steps {commit_steps}")
        if then.includes_current_pose:
            raise ValueError(f"CommittedPlanner: the continuation {then.name()} plans from t = 0; only planners "
                             f"whose plans start at t = dt are supported")
        self.plan, self.commit_steps, self.then = plan, int(commit_steps), then
        self.iteration = 0

    def name(self) -> str:
        return f"committed-{self.then.name()}"

    def initialize(self, initialization: PlannerInitialization) -> None:
        self.then.initialize(initialization)
        self.iteration = 0

    @property
    def committed(self) -> bool:
        """Whether the next plan is the committed one."""
        return self.iteration < self.commit_steps

    def _committed_plan(self) -> np.ndarray:
        i = self.iteration
        return np.concatenate([self.plan[i:], np.repeat(self.plan[-1:], i, axis=0)])  # F poses, the last held

    def compute_plan(self, scene: Scene) -> np.ndarray:
        return self.plan_batch([self], [scene])[0]

    def report(self) -> Dict[str, float]:
        """The continuation's timings of the last step, none for a committed one (`iteration` counts the steps
        planned so far)."""
        return {} if self.iteration <= self.commit_steps else self.then.report()

    def noise_state(self):
        return self.then.noise_state()

    def set_noise_state(self, state) -> None:
        self.then.set_noise_state(state)

    def batch_key(self) -> Optional[Hashable]:
        """Committed: alone (nothing to batch); afterwards: with the continuation's batch."""
        key = self.then.batch_key()
        return None if self.committed or key is None else ("committed", key)

    @classmethod
    def plan_batch(cls, planners: Sequence["CommittedPlanner"], scenes: Sequence[Scene]) -> List[np.ndarray]:
        out: List[Optional[np.ndarray]] = [None] * len(planners)
        live = [i for i, p in enumerate(planners) if not p.committed]
        for i, p in enumerate(planners):
            if p.committed:
                out[i] = p._committed_plan()
        if live:
            inner = [planners[i].then for i in live]
            for i, plan in zip(live, type(inner[0]).plan_batch(inner, [scenes[i] for i in live])):
                out[i] = plan
        for p in planners:
            p.iteration += 1
        return out  # type: ignore[return-value]


def simulate_outcomes(dataset, scenarios: Sequence, plans: Sequence[np.ndarray], continuation: Callable[[], Planner],
                      config: OutcomeConfig, progress: bool = True) -> List[List[Dict[str, float]]]:
    """Per scenario s and plan j of `plans[s]` ([J, F, 3], global), the closed-loop outcome of committing to it
    (module docstring): {metric: value} for `OUTCOME_METRICS`. A run that fails raises, naming the scenario and
    the plan."""
    from tqdm import tqdm

    items = [(s, j) for s, p in enumerate(plans) for j in range(len(p))]
    made = (CommittedPlanner(plans[s][j], config.commit_steps, continuation()) for s, j in items)
    sim = SimulationConfig(agents=config.agents, duration_s=config.duration_s)
    batch = config.batch_scenarios or default_batch_scenarios()
    out: List[List[Optional[Dict[str, float]]]] = [[None] * len(p) for p in plans]
    runs = run_lockstep(dataset, [scenarios[s] for s, _ in items], lambda: next(made), sim, batch_scenarios=batch,
                        labels=items)
    for (s, j), result in tqdm(runs, total=len(items), desc=f"closed-loop outcomes ({config.agents})", unit="run",
                               disable=not progress):
        if isinstance(result, BaseException):
            raise RuntimeError(f"closed-loop outcome of plan {j} of scenario {scenarios[s].token}: "
                               f"{type(result).__name__}: {result}") from result
        metrics = scenario_metrics(result, dataset.map(result.map_name)).as_dict()
        out[s][j] = {k: float(metrics[k]) for k in OUTCOME_METRICS}
    return out  # type: ignore[return-value]


def save(path: Path, config: OutcomeConfig, source: Dict[str, str], scenes: Sequence[Scene],
         plans: Sequence[np.ndarray], outcomes: Sequence[Sequence[Dict[str, float]]]) -> None:
    """The outcomes with the plans (ego frame, as the diagnose builds them) they belong to."""
    atomic_write_json(path, {"config": asdict(config), "source": dict(source), "scenes": [
        {"scenario_token": sc.scenario_token, "plans": np.round(p, 6).tolist(), "outcomes": list(o)}
        for sc, p, o in zip(scenes, plans, outcomes)]})


def load(path: Path, scenes: Sequence[Scene], plans: Sequence[np.ndarray]) -> Dict[str, Any]:
    """A saved outcomes file checked against the diagnose's scenes and ego-frame plans: {"config", "source",
    "outcomes": [per scene, per plan {metric: value}]}; a ValueError naming the file and the first mismatch."""
    try:
        data = json.loads(Path(path).read_text())
        stored = {s["scenario_token"]: s for s in data["scenes"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a closed-loop outcomes file ({type(error).__name__}: {error})") from error
    outcomes = []
    for scene, p in zip(scenes, plans):
        s = stored.get(scene.scenario_token)
        if s is None:
            raise ValueError(f"{path}: has no outcomes for scenario {scene.scenario_token!r} (it was computed on "
                             f"other scenes: same --split, --per-type, --max-scenarios?)")
        q = np.asarray(s["plans"], dtype=np.float64)
        if q.shape != p.shape or not np.allclose(q, p, atol=PLAN_CHECK_ATOL, rtol=0.0):
            worst = float(np.abs(q - p).max()) if q.shape == p.shape else float("nan")
            raise ValueError(f"{path}: its plans of scenario {scene.scenario_token!r} are not the diagnose's (shape "
                             f"{q.shape} vs {p.shape}, largest difference {worst:.3g}): another bundle, seed or K?")
        outcomes.append(s["outcomes"])
    return {"config": data["config"], "source": data["source"], "outcomes": outcomes}


def scores(outcomes: Sequence[Dict[str, float]], metric: str = "score") -> np.ndarray:
    """One scene's outcome `metric` per plan."""
    return np.array([o[metric] for o in outcomes], dtype=np.float64)


__all__ = ["OutcomeConfig", "CommittedPlanner", "simulate_outcomes", "save", "load", "scores", "OUTCOME_METRICS"]
