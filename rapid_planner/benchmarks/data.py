"""`rapid bench reader`: Scenes per second from nuPlan logs on one core, beside the devkit when it is importable.

Ours: `NuPlanDataset.builder(scenario).build(i)` for every iteration of each scenario (one read of each table per
scenario, maps cached). Devkit (when `nuplan` imports): a log-playback `Simulation` stepped over the same
iterations with every planner input converted by `rapid_planner.nuplan.scene_adapter.SceneAdapter` — what a devkit
planner pays to obtain the same `Scene`. Both include opening the scenario; map loading is warmed up first.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import List, Optional

from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES
from rapid_planner.nuplan.scene_adapter import SceneAdapter

DEFAULT_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "official_features" / "data"


def _ours(dataset, scenarios, max_iterations: Optional[int]) -> tuple:
    scenes, start = 0, time.perf_counter()
    for ref in scenarios:
        builder = dataset.builder(ref)
        count = builder.num_iterations if max_iterations is None else min(max_iterations, builder.num_iterations)
        for i in range(count):
            builder.build(i)
            scenes += 1
    return scenes, time.perf_counter() - start


def _devkit(dataset, data_root: Path, maps_root: Path, tokens: List[str], max_iterations: Optional[int]) -> tuple:
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.simulation.callback.multi_callback import MultiCallback
    from nuplan.planning.simulation.controller.log_playback import LogPlaybackController
    from nuplan.planning.simulation.observation.tracks_observation import TracksObservation
    from nuplan.planning.simulation.simulation import Simulation
    from nuplan.planning.simulation.simulation_setup import SimulationSetup
    from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
        StepSimulationTimeController,
    )
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    mapping = ScenarioMapping({name: (15.0, -3.0) for name in DEVKIT_MAPPED_TYPES}, 0.5)
    builder = NuPlanScenarioBuilder(str(data_root), str(maps_root), str(data_root),
                                    [str(p) for p in dataset.log_files], "nuplan-maps-v1.0", scenario_mapping=mapping)
    flt = ScenarioFilter(None, list(tokens), None, None, None, None, None, None, False, True, False)
    scenarios = builder.get_scenarios(flt, Sequential())
    scenarios[0].map_api.initialize_all_layers()  # warm the map like ours
    scenes, start = 0, time.perf_counter()
    for scenario in scenarios:
        setup = SimulationSetup(StepSimulationTimeController(scenario), TracksObservation(scenario),
                                LogPlaybackController(scenario), scenario)
        simulation = Simulation(setup, MultiCallback([]), simulation_history_buffer_duration=2.0)
        adapter = SceneAdapter(simulation.initialize())
        count = scenario.get_number_of_iterations()
        count = count if max_iterations is None else min(count, max_iterations)
        for step in range(count):
            if not simulation.is_simulation_running():  # the devkit plans iterations 0..n-2
                break
            planner_input = simulation.get_planner_input()
            adapter.build(planner_input)
            scenes += 1
            if step + 1 < count:
                state = planner_input.history.current_state[0]
                simulation.propagate(InterpolatedTrajectory([state, scenario.get_ego_state_at_iteration(step + 1)]))
    return scenes, time.perf_counter() - start


def run(args: argparse.Namespace) -> int:
    from rapid_planner.data.scene_builder import NuPlanDataset

    data_root = Path(args.data_root or DEFAULT_DATA)
    maps_root = Path(args.maps_root) if args.maps_root else data_root / "maps"
    dataset = NuPlanDataset(data_root, maps_root, args.split)
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"]
    others = [s for s in dataset.scenarios if s.scenario_type == "unknown"]
    scenarios = (tagged + others[::max(1, len(others) // max(1, args.scenarios))])[:args.scenarios]
    dataset.map(scenarios[0].map_name)  # warm the map cache
    dataset.builder(scenarios[0], [0]).build(0)
    scenes, seconds = _ours(dataset, scenarios, args.max_iterations)
    print(f"reader   : {scenes} scenes in {seconds:.2f} s -> {scenes / seconds:.0f} scenes/s "
          f"({len(scenarios)} scenarios, one core)")
    try:
        import nuplan  # noqa: F401
    except ImportError:
        print("devkit   : nuplan not importable, skipped")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        writable_maps = Path(tmp) / "maps"  # the devkit writes `.maplocks/` into the maps root
        shutil.copytree(maps_root, writable_maps)
        for path in writable_maps.rglob("*"):
            path.chmod(0o755 if path.is_dir() else 0o644)
        scenes, seconds = _devkit(dataset, data_root, writable_maps, [s.token for s in scenarios],
                                  args.max_iterations)
    print(f"devkit   : {scenes} scenes in {seconds:.2f} s -> {scenes / seconds:.0f} scenes/s "
          "(log-playback Simulation + SceneAdapter)")
    return 0
