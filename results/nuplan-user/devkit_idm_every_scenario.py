"""The devkit's IDMPlanner initialised and stepped on every scenario of a split (the route assertion lives there)."""
import sys, warnings, collections
warnings.filterwarnings("ignore")
from pathlib import Path
from rapid_planner.benchmarks.simulate import writable_maps
from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
from nuplan.planning.utils.multithreading.worker_sequential import Sequential
from nuplan.planning.simulation.planner.idm_planner import IDMPlanner
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer
root = Path(sys.argv[1]); split = sys.argv[2]
maps = writable_maps(root / "maps")
logs = sorted((root / "nuplan-v1.1" / "splits" / split).glob("*.db"))
b = NuPlanScenarioBuilder(str(root), str(maps), str(root), [str(p) for p in logs], "nuplan-maps-v1.0")
flt = ScenarioFilter(None, None, None, None, None, None, None, None, False, True, False)
scenarios = b.get_scenarios(flt, Sequential())
ok, failed = 0, collections.Counter()
for sc in scenarios:
    p = IDMPlanner(10.0, 1.0, 1.5, 1.0, 3.0, 16, 0.5, 40.0)
    try:
        p.initialize(PlannerInitialization(route_roadblock_ids=sc.get_route_roadblock_ids(), mission_goal=sc.get_mission_goal(), map_api=sc.map_api))
        buf = SimulationHistoryBuffer.initialize_from_list(2, [sc.initial_ego_state]*2, [sc.initial_tracked_objects]*2, sc.database_interval)
        p.compute_trajectory(PlannerInput(SimulationIteration(sc.get_time_point(0), 0), buf, list(sc.get_traffic_light_status_at_iteration(0))))
        ok += 1
    except Exception as e:
        failed[f"{type(e).__name__}: {str(e)[:80]}"] += 1
print(f"{root.name}/{split}: {len(scenarios)} scenarios, devkit IDMPlanner ran on {ok}, failed on {sum(failed.values())}: {dict(failed)}")
