"""`rapid bench lockstep`: closed-loop throughput of the lock-step batched loop against one scenario at a time.

    rapid bench lockstep --data-root D --maps-root D/maps --split test --checkpoint BUNDLE \\
        --planners rapid teacher idm log_replay --batches 1 8 --scenarios 8 --duration 5 --json out.json

For every planner, the same scenarios (non-overlapping, of the benchmark types) run closed loop in one process, one
torch thread, at each batch size, the batch sizes alternating over `--repeats` rounds (the minimum over rounds is
kept: shared machines only ever add time). Reported per planner and batch: scenario-steps per second of the loop and
the per-stage milliseconds per scenario-step — scene (building the Scene from the simulation), features, network
(every model call; for RAPiD split into encoder, decoder = the sampler, critic), tracking, agents — and, apart from the loop, the metrics; then the throughput ratio
of each batch to batch 1. One warm-up pass (maps, networks, caches) before the rounds.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from rapid_planner.allocator import tune_malloc

STAGES = ("scene", "feature_ms", "inference_ms", "encoder", "sampler", "critic", "tracking", "agents")
STAGE_NAMES = {"scene": "scene", "feature_ms": "features", "inference_ms": "network", "encoder": "encoder",
               "sampler": "decoder",
               "critic": "critic", "tracking": "tracking", "agents": "agents_ms"}


def _factory(kind: str, paths: Dict[str, str]):
    from rapid_planner.sim.planners import build_planner

    if kind == "teacher":
        return lambda: build_planner("teacher", paths["teacher"], device="cpu")
    if kind == "rapid":
        return lambda: build_planner("rapid", checkpoints=paths, device="cpu")
    return lambda: build_planner(kind)


def time_batch(dataset, tokens: List[str], factory, config, batch: int) -> Dict[str, float]:
    """One pass of `tokens` through `run_lockstep` at `batch`: steps/s and ms per scenario-step by stage."""
    from rapid_planner.sim.lockstep import run_lockstep
    from rapid_planner.sim.metrics import scenario_metrics

    start = time.perf_counter()
    results = dict(run_lockstep(dataset, tokens, factory, config, batch))
    loop_s = time.perf_counter() - start
    failed = [t for t, r in results.items() if isinstance(r, Exception)]
    if failed:
        raise RuntimeError(f"scenarios failed in the benchmark: {failed}: {results[failed[0]]}")
    steps = sum(r.num_steps for r in results.values())
    stage: Dict[str, float] = {}
    for name in STAGES:
        total = 0.0
        for r in results.values():
            if name in r.stage_times_s:
                total += float(np.sum(r.stage_times_s[name]))
            else:
                total += sum(float(rep.get(name, 0.0)) for rep in r.planner_reports) / 1e3
        stage[STAGE_NAMES[name]] = 1e3 * total / steps
    start = time.perf_counter()
    for r in results.values():
        scenario_metrics(r, dataset.map(r.map_name))
    stage["metrics"] = 1e3 * (time.perf_counter() - start) / steps
    return dict(batch=batch, steps=steps, loop_s=loop_s, steps_per_s=steps / loop_s, **stage)


def run(args: argparse.Namespace) -> int:
    from rapid_planner.cli_options import checkpoint_paths
    from rapid_planner.data.scenarios import ScenarioFilter
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.sim.runner import SimulationConfig

    tune_malloc()
    torch.set_num_threads(1)
    learned = [p for p in args.planners if p in ("teacher", "rapid")]
    paths = checkpoint_paths("bench lockstep", args.checkpoint,
                             {r: getattr(args, r) for r in ("teacher", "student", "critic")},
                             ("teacher", "student", "critic") if "rapid" in learned else
                             ("teacher",) if learned else (), must_exist=True)
    paths = {k: v for k, v in paths.items() if v is not None}
    flt = ScenarioFilter(timestamp_threshold_s=15.0)
    dataset = NuPlanDataset(args.data_root, args.maps_root or str(Path(args.data_root) / "maps"), args.split,
                            scenario_filter=flt)
    tokens = [s.token for s in dataset.scenarios if s.scenario_type != "unknown"][:args.scenarios]
    if len(tokens) < args.scenarios:
        raise SystemExit(f"{args.data_root} split {args.split!r} has {len(tokens)} typed non-overlapping scenarios; "
                         f"--scenarios asks for {args.scenarios}")
    rows: List[Dict[str, float]] = []
    for planner in args.planners:
        factory = _factory(planner, paths)
        for agents in args.agents:
            config = SimulationConfig(agents=agents, duration_s=args.duration)
            time_batch(dataset, tokens[:2], factory, config, max(args.batches))  # warm-up
            best: Dict[int, Dict[str, float]] = {}
            for _ in range(args.repeats):
                for batch in args.batches:
                    row = time_batch(dataset, tokens, factory, config, batch)
                    if batch not in best or row["loop_s"] < best[batch]["loop_s"]:
                        best[batch] = row
            base = best[min(args.batches)]["steps_per_s"]
            for batch in args.batches:
                row = dict(planner=planner, closed_loop_agents=agents, **best[batch],
                           speedup=best[batch]["steps_per_s"] / base)
                rows.append(row)
                print(f"{planner:10s} {agents:3s} B={batch:3d}: {row['steps_per_s']:7.1f} steps/s "
                      f"(×{row['speedup']:.2f})  " + "  ".join(f"{STAGE_NAMES[s]} {row[STAGE_NAMES[s]]:.1f}"
                                                            for s in STAGES) + f"  metrics {row['metrics']:.1f} ms",
                      flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        info = dict(scenarios=len(tokens), duration_s=args.duration, repeats=args.repeats, threads=1,
                    data_root=Path(args.data_root).name, split=args.split, torch=torch.__version__)
        Path(args.json).write_text(json.dumps(dict(info=info, rows=rows), indent=1))
    return 0
