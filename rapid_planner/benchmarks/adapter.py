"""`rapid bench adapter`: per-step cost of the devkit planners' input conversion, beside the reader path.

With nuplan-devkit installed, each scenario runs as a devkit log-playback `Simulation` (the simulator builds every
`PlannerInput` as `run_simulation` does; the ego follows the log, so the reader's Scene of the same iteration is the
same scene). Every step times, interleaved in one process on one core:

- adapter: `SceneAdapter.build` (PlannerInput → Scene) as the devkit planners run it (caches on);
- adapter uncached: the same with `SceneAdapterConfig(cache=False)` (every map query and conversion every step);
- features: `build_features` on the adapter's Scene;
- reader: `ScenarioSceneBuilder.build` of the same iteration (the harness's devkit-free path; its log is read once
  before the loop) and `build_features` on that Scene;
- official (when `import diffusion_planner` works): the official planner's feature building,
  `DataProcessor.observation_adapter(history, traffic_light_data, map_api, route_roadblock_ids)` as its planner
  calls it, on the same planner input.

Medians over the timed steps (each scenario's first steps warm up: map layers, caches), the ratios of the medians,
and the largest difference between the adapter's and the reader's feature tensors.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

STAGES = ("adapter", "adapter_uncached", "features", "reader", "reader_features", "official")


def _planner_inputs(scenario, steps: int) -> Iterator[Tuple[object, object]]:
    """(PlannerInitialization, PlannerInput) of the first `steps` iterations of a devkit log-playback simulation
    (the history buffer is updated in place: use each input before asking for the next)."""
    from nuplan.planning.simulation.callback.multi_callback import MultiCallback
    from nuplan.planning.simulation.controller.log_playback import LogPlaybackController
    from nuplan.planning.simulation.observation.tracks_observation import TracksObservation
    from nuplan.planning.simulation.simulation import Simulation
    from nuplan.planning.simulation.simulation_setup import SimulationSetup
    from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
        StepSimulationTimeController)
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

    setup = SimulationSetup(StepSimulationTimeController(scenario), TracksObservation(scenario),
                            LogPlaybackController(scenario), scenario)
    simulation = Simulation(setup, MultiCallback([]), simulation_history_buffer_duration=2.0)
    initialization = simulation.initialize()
    for step in range(min(steps, scenario.get_number_of_iterations() - 1)):
        planner_input = simulation.get_planner_input()
        yield initialization, planner_input
        state = planner_input.history.current_state[0]
        simulation.propagate(InterpolatedTrajectory([state, scenario.get_ego_state_at_iteration(step + 1)]))


def official_processor(feature_config) -> Tuple[Optional[object], str]:
    """(the official `DataProcessor` sized like `feature_config`, "") or (None, why it is unavailable)."""
    try:
        from diffusion_planner.data_process.data_processor import DataProcessor
    except Exception as error:  # not installed, or it fails to import: skip that stage
        return None, f"`import diffusion_planner` failed ({type(error).__name__}: {error})"
    sizes = SimpleNamespace(agent_num=feature_config.agent_num, static_objects_num=feature_config.static_objects_num,
                            lane_num=feature_config.lane_num, route_num=feature_config.route_num,
                            lane_len=feature_config.lane_len, route_len=feature_config.lane_len)
    return DataProcessor(sizes), ""


def _official_features(processor, initialization, planner_input):
    """The official planner's feature building of one input (the devkit's map lookups it uses warn on every lane
    connector: "invalid value encountered in cast"; silenced here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return processor.observation_adapter(planner_input.history, planner_input.traffic_light_data,
                                             initialization.map_api, initialization.route_roadblock_ids, "cpu")


def _timed(times: Dict[str, List[float]], stage: str, fn: Callable[[], object], record: bool) -> object:
    start = time.perf_counter()
    out = fn()
    if record:
        times[stage].append(time.perf_counter() - start)
    return out


def _max_feature_gap(ours: Dict[str, np.ndarray], theirs: Dict[str, np.ndarray]) -> float:
    return max(float(np.max(np.abs(ours[k].astype(np.float64) - theirs[k].astype(np.float64)), initial=0.0))
               for k in ours)


def measure(data_root, maps_root, split: Optional[str], scenarios: int, steps: int, warmup: int,
            official: bool = True) -> Dict[str, object]:
    """Per-stage step times [s] ({stage: [...]}), scenario / step counts, the largest adapter-vs-reader feature
    difference and why the official stage was skipped ("" when it ran)."""
    from rapid_planner.benchmarks.simulate import devkit_scenarios, writable_maps
    from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES, ScenarioFilter
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features
    from rapid_planner.nuplan.scene_adapter import SceneAdapter, SceneAdapterConfig

    maps = writable_maps(maps_root)
    flt = ScenarioFilter(scenario_types=list(DEVKIT_MAPPED_TYPES), timestamp_threshold_s=15.0)
    dataset = NuPlanDataset(data_root, maps, split, flt)
    tokens = [s.token for s in dataset.scenarios][:scenarios]
    if not tokens:
        raise SystemExit(f"rapid bench adapter: no scenario of a benchmark type in {data_root} (split {split})")
    devkit = devkit_scenarios(data_root, maps, dataset.log_files, tokens)
    cfg = FeatureConfig()
    processor, skipped = official_processor(cfg) if official else (None, "--no-official")
    times: Dict[str, List[float]] = {stage: [] for stage in STAGES}
    first: List[float] = []
    gap, timed_steps = 0.0, 0
    for token in tokens:
        builder = dataset.builder(token)
        adapter = uncached = None
        for step, (initialization, planner_input) in enumerate(_planner_inputs(devkit[token], steps)):
            if adapter is None:
                adapter = SceneAdapter(initialization)
                uncached = SceneAdapter(initialization, SceneAdapterConfig(cache=False))
                start = time.perf_counter()
                adapter.build(planner_input)  # the scenario's first step: map layers, lanes, graph
                first.append(time.perf_counter() - start)
            record = step >= warmup
            timed_steps += record
            iteration = int(planner_input.iteration.index)
            scene = _timed(times, "adapter", lambda: adapter.build(planner_input), record)
            _timed(times, "adapter_uncached", lambda: uncached.build(planner_input), record)
            ours = _timed(times, "features", lambda: build_features(scene, cfg), record)
            reader_scene = _timed(times, "reader", lambda: builder.build(iteration), record)
            theirs = _timed(times, "reader_features", lambda: build_features(reader_scene, cfg), record)
            gap = max(gap, _max_feature_gap(ours, theirs))
            if processor is not None:
                _timed(times, "official", lambda: _official_features(processor, initialization, planner_input), record)
    return dict(times=times, first_step=first, scenarios=len(tokens), steps=timed_steps, feature_gap=gap,
                official_skipped=skipped)


def report(result: Dict[str, object]) -> str:
    """The printed table: per-stage medians [ms] and the ratios measured in the same run."""
    times = {k: 1e3 * np.asarray(v) for k, v in result["times"].items() if v}
    med = {k: float(np.median(v)) for k, v in times.items()}
    lines = [f"{result['scenarios']} scenarios, {result['steps']} timed steps (devkit log playback, one core); "
             f"medians per step",
             f"{'stage':44s} {'median ms':>10s} {'p90 ms':>8s}"]
    names = {"adapter": "adapter (PlannerInput → Scene, cached)",
             "adapter_uncached": "adapter uncached (every query every step)",
             "features": "features (Scene → tensors)",
             "reader": "reader (ScenarioSceneBuilder.build)",
             "reader_features": "reader features",
             "official": "official DataProcessor.observation_adapter"}
    for stage in STAGES:
        if stage in times:
            lines.append(f"{names[stage]:44s} {med[stage]:10.2f} {np.percentile(times[stage], 90):8.2f}")
    devkit_path = med["adapter"] + med["features"]
    reader_path = med["reader"] + med["reader_features"]
    lines.append(f"{'devkit path: adapter + features':44s} {devkit_path:10.2f}")
    lines.append(f"{'reader path: reader + features':44s} {reader_path:10.2f}")
    lines.append(f"ratios: devkit path / reader path {devkit_path / reader_path:.2f}; "
                 f"adapter uncached / cached {med['adapter_uncached'] / med['adapter']:.2f}")
    if "official" in med:
        lines.append(f"        official / devkit path {med['official'] / devkit_path:.2f}")
    else:
        lines.append(f"official feature building skipped: {result['official_skipped']}")
    first = 1e3 * np.asarray(result["first_step"])
    lines.append(f"first step of each scenario (untimed above): median {np.median(first):.1f} ms, slowest "
                 f"{np.max(first):.1f} ms (the first on a map reads its layers and converts its lanes)")
    lines.append(f"largest |adapter − reader| feature difference: {result['feature_gap']:.2e}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        import nuplan  # noqa: F401
    except ImportError:
        print("rapid bench adapter: nuplan-devkit is not installed; this benchmark times the devkit planners' input "
              "conversion and needs it (see the README's devkit section)", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    try:  # one core
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    maps = Path(args.maps_root) if args.maps_root else Path(args.data_root) / "maps"
    result = measure(args.data_root, maps, args.split, args.scenarios, args.steps, args.warmup,
                     official=not args.no_official)
    print(report(result), flush=True)
    return 0
