"""`rapid bench scorer`: median time to track + score K candidates of one busy scene, on one core.

Scene: the feature benchmark's busy grid of two-way roads in UTM-sized coordinates (120 agents, 20 static objects,
a route through it). Candidates: a fan of 8 s rear-axle trajectories (speed and lateral-offset variations). Reported
separately: building the observation (once per planning step, shared by all candidates; with the map polygons'
triangles cached, as at every step of a scenario after its first, and with the cache cleared before each build, as at
a scenario's first step), tracking (LQR + bicycle, 40 steps) and scoring. Target: track + score ≤ 20 ms for K = 32
on the CPU.
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, List

import torch


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times: List[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def run(args: argparse.Namespace) -> int:
    from rapid_planner.benchmarks.features import busy_scene
    from rapid_planner.cli_options import resolve_device
    from rapid_planner.scoring.config import SCORERS
    from rapid_planner.scoring.observation import build_observation
    from rapid_planner.scoring.pdm_scorer import score_states, simulate_candidates
    from rapid_planner.scoring.synthetic import candidate_fan

    torch.set_num_threads(args.threads)
    device = torch.device(resolve_device(args.device))
    config = SCORERS[args.scorer]()
    scene = busy_scene()
    from rapid_planner.geometry.polygon_index import clear_triangulation_cache

    def cold():
        clear_triangulation_cache()
        return build_observation(scene, config, device)

    cold_ms = _median_ms(cold, args.repeats)
    obs_ms = _median_ms(lambda: build_observation(scene, config, device), args.repeats)
    obs = build_observation(scene, config, device)
    print(f"scene: {len(scene.agents)} agents, {len(scene.static_objects)} static objects, {len(scene.map.lanes)} "
          f"lanes; kept {len(obs.object_ids)} objects; device {device}, {torch.get_num_threads()} thread(s)")
    print(f"scorer {args.scorer}; observation build: {obs_ms:.2f} ms (once per scene; {cold_ms:.2f} ms with the map "
          f"triangulated anew, ratio {cold_ms / obs_ms:.1f})")
    print(f"{'K':>5} {'track ms':>10} {'score ms':>10} {'track+score ms':>15}")
    for k in args.k:
        cands = torch.as_tensor(candidate_fan(scene, k), device=device)

        def track():
            return simulate_candidates(scene, cands, config)

        states = track()

        def scored():
            out = score_states(states, obs, config)
            if device.type == "cuda":
                torch.cuda.synchronize()
            return out

        def both():
            out = score_states(simulate_candidates(scene, cands, config), obs, config)
            if device.type == "cuda":
                torch.cuda.synchronize()
            return out

        print(f"{k:>5} {_median_ms(track, args.repeats):>10.2f} {_median_ms(scored, args.repeats):>10.2f} "
              f"{_median_ms(both, args.repeats):>15.2f}")
    return 0
