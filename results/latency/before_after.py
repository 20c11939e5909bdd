"""Interleaved per-step time of main's SceneAdapter (a copy of the file at the base commit) and this branch's.

Usage (devkit venv with this package installed, repository root): python results/latency/before_after.py MAIN_ADAPTER.py DATA_ROOT N
"""
import importlib.util, os, sys, time
import numpy as np
import torch
from rapid_planner.benchmarks.adapter import _planner_inputs
from rapid_planner.benchmarks.simulate import devkit_scenarios, writable_maps
from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES, ScenarioFilter
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features
from rapid_planner.nuplan.scene_adapter import SceneAdapter

torch.set_num_threads(1); os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
spec = importlib.util.spec_from_file_location("scene_adapter_main", sys.argv[1])
main = importlib.util.module_from_spec(spec); sys.modules["scene_adapter_main"] = main; spec.loader.exec_module(main)
root = sys.argv[2]; maps = writable_maps(os.path.join(root, "maps"))
ds = NuPlanDataset(root, maps, "test", ScenarioFilter(scenario_types=list(DEVKIT_MAPPED_TYPES), timestamp_threshold_s=15.0))
tokens = [s.token for s in ds.scenarios][:int(sys.argv[3])]
dk = devkit_scenarios(root, maps, ds.log_files, tokens)
t = {"main": [], "branch": [], "features": []}
for tok in tokens:
    a = b = None
    for step, (init, pi) in enumerate(_planner_inputs(dk[tok], 150)):
        if a is None:
            a, b = main.SceneAdapter(init), SceneAdapter(init)
        order = [("main", a), ("branch", b)] if step % 2 else [("branch", b), ("main", a)]
        for name, ad in order:
            t0 = time.perf_counter(); s = ad.build(pi); dt = time.perf_counter() - t0
            if step >= 5: t[name].append(dt)
        t0 = time.perf_counter(); build_features(s, FeatureConfig()); dt = time.perf_counter() - t0
        if step >= 5: t["features"].append(dt)
med = {k: 1e3 * np.median(v) for k, v in t.items()}
print(f"{len(tokens)} scenarios, {len(t['main'])} steps: adapter main {med['main']:.2f} ms, branch {med['branch']:.2f} ms "
      f"(main / branch {med['main'] / med['branch']:.2f}); features {med['features']:.2f} ms; "
      f"adapter + features main {med['main'] + med['features']:.2f}, branch {med['branch'] + med['features']:.2f} ms")
