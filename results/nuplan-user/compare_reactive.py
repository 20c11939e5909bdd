"""Per-scenario devkit-vs-harness comparison of one planner with reactive (IDM) agents, with agent traces.

Usage (with nuplan-devkit installed): python compare_reactive.py DATA_ROOT SPLIT {idm,teacher,rapid} N [TOKEN ...]
Prints, per scenario: harness and devkit CLS, the metrics that differ, the largest ego gap and the first step where
an observed agent differs by more than 5 cm (or is observed by only one side)."""
import sys, warnings, numpy as np
warnings.filterwarnings("ignore")
from pathlib import Path
from rapid_planner.benchmarks.simulate import devkit_metrics, devkit_scenarios, devkit_simulate, writable_maps, METRIC_NAMES
from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES, ScenarioFilter
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.sim.metrics import scenario_metrics
from rapid_planner.sim.planners import build_planner
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from rapid_planner.nuplan.planners import RAPiDPlanner as DK_RAPiD, DiffusionPlannerPlanner as DK_DP


root = Path(sys.argv[1]); split = sys.argv[2]; which = sys.argv[3]; n = int(sys.argv[4])
only = sys.argv[5:]
bundle = "checkpoints/synthetic-small"
flt = ScenarioFilter(scenario_types=list(DEVKIT_MAPPED_TYPES), timestamp_threshold_s=15.0)
ds = NuPlanDataset(root, root / "maps", split, flt)
tokens = [s.token for s in ds.scenarios][:n]
if only: tokens = [t for t in tokens if t in only]
maps = writable_maps(root / "maps")
dk = devkit_scenarios(root, maps, ds.log_files, tokens)

for tok in tokens:
    sc = dk[tok]
    if which == "rapid":
        dkp = DK_RAPiD(checkpoint=bundle, device="cpu", seed=0)
        ours_p = build_planner("rapid", checkpoints=dict(teacher=f"{bundle}/teacher.pt", student=f"{bundle}/student.pt", critic=f"{bundle}/critic.pt"), device="cpu", options=dict(seed=0))
    elif which == "teacher":
        dkp = DK_DP(checkpoint_path=f"{bundle}/teacher.pt", device="cpu", seed=0)
        ours_p = build_planner("teacher", checkpoint=f"{bundle}/teacher.pt", device="cpu", options=dict(seed=0))
    else:
        dkp = which; ours_p = build_planner(which)
    hist, _ = devkit_simulate(sc, dkp, "idm")
    theirs = devkit_metrics(hist, sc)
    res = run_scenario(ds, tok, ours_p, SimulationConfig(agents="idm", duration_s=None))
    ours = scenario_metrics(res, ds.map(res.map_name)).as_dict()
    ego = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in hist.data])
    m = min(len(ego), len(res.ego_states))
    egap = np.hypot(*(ego[:m] - res.ego_states[:m, :2]).T)
    # agents: first divergence
    first_bad = None; worst = (0, None, None)
    for i in range(m):
        dko = {o.track_token: (o.center.x, o.center.y) for o in hist.data[i].observation.tracked_objects.tracked_objects}
        fr = res.observations[i]
        ou = {t: p[:2] for t, p in zip(fr.track_ids, fr.pose)}
        missing = set(dko) ^ set(ou)
        gaps = [np.hypot(dko[t][0]-ou[t][0], dko[t][1]-ou[t][1]) for t in set(dko) & set(ou)]
        g = max(gaps) if gaps else 0
        if g > worst[0]: worst = (g, i, None)
        if first_bad is None and (missing or g > 0.05):
            first_bad = (i, sorted(missing)[:3], round(g, 3))
    differ = [k for k in METRIC_NAMES if abs(ours[k]-theirs[k]) > 1e-3]
    print(tok, res.scenario_type, f"ours {ours['score']:.3f} devkit {theirs['score']:.3f}", "differ", differ,
          f"ego gap max {egap.max():.3f} @ {int(egap.argmax())}", "agents first divergence", first_bad, "worst", round(worst[0],3), worst[1], flush=True)
