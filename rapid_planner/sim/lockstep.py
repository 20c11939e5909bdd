"""The lock-step batched closed loop: B scenarios advance together, one batched planner call a step for all of them.

    for token, outcome in run_lockstep(dataset, tokens, planner_factory, config, batch_scenarios=8):
        ...  # outcome: the scenario's `ScenarioResult`, or the exception that ended it

Every scenario is a `runner.ScenarioRollout` with a planner of its own (`planner_factory()`), so its state, tracking,
agents and metrics are exactly those of `runner.run_scenario`. At each step the loop collects the current Scene of
every active scenario and hands the scenes of planners that share a `Planner.batch_key` to ONE
`Planner.plan_batch` call (the learned planners: one `PolicyStep.plan` — encoder batch B, B × K candidates, critic
B × K) and tracks their plans in one batched controller call; planners without a key (log replay, IDM) plan and
are tracked one by one as in `run_scenario`. A learned planner's noise comes
from its scenario's own generator, so a scenario's plans do not depend on which scenarios share its batch.

A scenario that ends leaves the batch and the next pending one takes its slot. A scenario whose Scene, plan or update
raises is reported with its exception and leaves the batch; when a batched call raises, the generators are restored
and each scenario of the call plans alone, so only the scenario that caused it fails.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Callable, Dict, Hashable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from rapid_planner.dynamics.tracking import track_trajectories
from rapid_planner.sim.planner import Planner
from rapid_planner.sim.runner import ScenarioResult, ScenarioRollout, SimulationConfig

Outcome = Union[ScenarioResult, Exception]


def default_batch_scenarios(device: Optional[Union[str, torch.device]] = None) -> int:
    """Scenarios per lock-step batch when none is given: 8 on the CPU (the encoder's cost per scene is flat in the
    batch there, the decoder / critic batch and the per-step Python are what gain), 64 on CUDA (fills the GPU)."""
    kind = torch.device(device).type if device is not None else ("cuda" if torch.cuda.is_available() else "cpu")
    return 64 if kind == "cuda" else 8


def _plan_group(planners: Sequence[Planner], scenes: Sequence) -> List[Tuple[object, float]]:
    """(plan or exception, planner seconds) per member: one `plan_batch` call; if it raises, each member alone from
    the same noise state, so that the error lands on the scenario that raised it."""
    kind = type(planners[0])
    states = [p.noise_state() for p in planners]
    start = time.perf_counter()
    try:
        plans = kind.plan_batch(planners, scenes)
        share = (time.perf_counter() - start) / len(planners)
        return [(plan, share) for plan in plans]
    except Exception as error:
        if len(planners) == 1:
            return [(error, time.perf_counter() - start)]
    for planner, state in zip(planners, states):
        planner.set_noise_state(state)
    out: List[Tuple[object, float]] = []
    for planner, scene in zip(planners, scenes):
        start = time.perf_counter()
        try:
            out.append((kind.plan_batch([planner], [scene])[0], time.perf_counter() - start))
        except Exception as error:
            out.append((error, time.perf_counter() - start))
    return out


def _track_group(rollouts: Sequence[ScenarioRollout], references: Sequence) -> Dict[int, Tuple[object, float]]:
    """{member: (next ego state, seconds)} of one batched `track_trajectories` call for a planner group's references
    (the same planner kind: equal lengths and start convention), each member charged an equal share. The batched
    controller agrees with one call per scenario to float64 rounding; rule-based planners plan alone and are tracked
    one by one, so their histories stay those of `run_scenario` to the last digit. {} when the call raises (the
    members then track alone, and the error lands on the scenario that raised it)."""
    if len(rollouts) < 2 or len({len(r) for r in references}) != 1:
        return {}
    first = rollouts[0].plan_starts_at_current_pose
    start = time.perf_counter()
    try:
        states = track_trajectories(np.stack([r.state for r in rollouts]), np.stack(references),
                                    rollouts[0].config.dt, horizon=1, includes_current=first)[:, 1].numpy()
    except Exception:
        return {}
    share = (time.perf_counter() - start) / len(rollouts)
    return {n: (states[n], share) for n in range(len(rollouts))}


def run_lockstep(dataset, scenarios: Sequence, planner_factory: Callable[[], Planner],
                 config: Optional[SimulationConfig] = None, batch_scenarios: int = 8,
                 labels: Optional[Sequence[Hashable]] = None) -> Iterator[Tuple[Hashable, Outcome]]:
    """Simulate `scenarios` (tokens or `ScenarioRef`s) closed loop, `batch_scenarios` at a time in lock step; yields
    (token, ScenarioResult or exception) as each scenario ends, in the order they end.

    :param planner_factory: a fresh `Planner` per scenario, called once per scenario in the order given (learned
        planners share their networks through the process-wide model cache, hence one `batch_key`).
    :param labels: what to yield instead of the token, one per scenario (a scenario may then appear more than once,
        each time with a planner of its own).
    """
    if batch_scenarios < 1:
        raise ValueError(f"batch_scenarios must be ≥ 1, got {batch_scenarios}")
    if labels is not None and len(labels) != len(scenarios):
        raise ValueError(f"{len(labels)} labels for {len(scenarios)} scenarios")
    config = config or SimulationConfig()

    def token_of(scenario) -> str:
        return scenario if isinstance(scenario, str) else scenario.token

    names = list(labels) if labels is not None else [token_of(s) for s in scenarios]
    queue = deque(zip(names, scenarios))
    active: List[Tuple[Hashable, ScenarioRollout]] = []

    while queue or active:
        while queue and len(active) < batch_scenarios:
            name, scenario = queue.popleft()
            try:
                rollout = ScenarioRollout(dataset, scenario, planner_factory(), config)
            except Exception as error:
                yield name, error
                continue
            if rollout.done:
                yield name, rollout.result()
            else:
                active.append((name, rollout))
        if not active:
            continue
        ended: Dict[int, Outcome] = {}
        scenes: Dict[int, object] = {}
        for i, (_, rollout) in enumerate(active):
            try:
                scenes[i] = rollout.scene()
            except Exception as error:
                ended[i] = error
        groups: Dict[Hashable, List[int]] = {}
        for i in scenes:
            key = active[i][1].planner.batch_key()
            groups.setdefault(("alone", i) if key is None else key, []).append(i)
        for key, members in groups.items():
            planned = _plan_group([active[i][1].planner for i in members], [scenes[i] for i in members])
            checked: Dict[int, Tuple[object, float]] = {}
            for i, (plan, seconds) in zip(members, planned):
                try:
                    if isinstance(plan, Exception):
                        raise plan
                    checked[i] = (active[i][1].check_plan(plan), seconds)
                except Exception as error:
                    ended[i] = error
            tracked = _track_group([active[i][1] for i in checked], [checked[i][0] for i in checked]) \
                if key[0] != "alone" else {}
            for n, i in enumerate(checked):
                rollout = active[i][1]
                try:
                    rollout.advance(checked[i][0], checked[i][1], *tracked.get(n, (None, 0.0)))
                    if rollout.done:
                        ended[i] = rollout.result()
                except Exception as error:
                    ended[i] = error
        for i in sorted(ended):
            yield active[i][0], ended[i]
        active = [a for i, a in enumerate(active) if i not in ended]
