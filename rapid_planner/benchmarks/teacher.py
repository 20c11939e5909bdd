"""`rapid bench teacher`: median latency of the DiffusionPlanner teacher at batch 1.

Measures, without gradients: the encoder (`model.encode`), one DiT denoiser call, the full official sampling
(11 DiT calls, encoder excluded) and the whole forward (encoder + sampling), on CPU for each requested thread count
and on CUDA when available. Inputs are a synthetic scene with every neighbour, static-object, lane and route slot
occupied (the worst case for the encoder, which skips padded slots). Weights are random unless `--checkpoint` is given
(latency does not depend on their values).
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, Dict, List, Optional

import torch

from rapid_planner.cli_options import checkpoint_paths
from rapid_planner.models.diffusion_planner.config import PRESETS, DiffusionPlannerConfig

STAGES = ("encoder", "denoiser_call", "sampling_11_calls", "forward")


def synthetic_inputs(config: DiffusionPlannerConfig, batch: int = 1, seed: int = 0) -> Dict[str, torch.Tensor]:
    """Normalised-scale random features with every slot occupied."""
    g = torch.Generator().manual_seed(seed)
    c = config

    def rnd(*shape):
        return torch.randn(*shape, generator=g)

    return {
        "ego_current_state": torch.tensor([[-0.5, 0.0, 1.0, 0.0] + [0.0] * 6]).repeat(batch, 1),
        "neighbor_agents_past": rnd(batch, c.agent_num, c.time_len, c.agent_state_dim),
        "static_objects": rnd(batch, c.static_objects_num, c.static_objects_state_dim),
        "lanes": rnd(batch, c.lane_num, c.lane_len, c.lane_state_dim),
        "lanes_speed_limit": rnd(batch, c.lane_num, 1),
        "lanes_has_speed_limit": torch.ones(batch, c.lane_num, 1, dtype=torch.bool),
        "route_lanes": rnd(batch, c.route_num, c.lane_len, c.route_state_dim),
        "route_lanes_speed_limit": rnd(batch, c.route_num, 1),
        "route_lanes_has_speed_limit": torch.ones(batch, c.route_num, 1, dtype=torch.bool),
    }


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int, device: torch.device) -> float:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def measure(teacher, repeats: int = 20, warmup: int = 3) -> Dict[str, float]:
    """Median milliseconds of each stage for one teacher (batch 1, no gradients)."""
    dev = teacher.device
    inputs = {k: v.to(dev) for k, v in synthetic_inputs(teacher.config).items()}
    model = teacher.model
    with torch.inference_mode():
        encoded = teacher.encode(inputs)
        c = teacher.config
        x = torch.randn(1, c.num_decoded_agents, c.trajectory_dim, device=dev)
        t = torch.full((1,), 0.5, device=dev)
        noise = teacher.noise(1).to(dev)
        return {
            "encoder": _median_ms(lambda: model.encode(inputs), repeats, warmup, dev),
            "denoiser_call": _median_ms(
                lambda: model.denoise(x, t, encoded["encoding"], inputs["route_lanes"],
                                      encoded["neighbor_current_mask"]), repeats, warmup, dev),
            "sampling_11_calls": _median_ms(lambda: teacher.sample(inputs, noise=noise, encoded=encoded),
                                            repeats, warmup, dev),
            "forward": _median_ms(lambda: teacher.sample(inputs, noise=noise), repeats, warmup, dev),
        }


def run(config_name: str = "default", repeats: int = 20, threads: Optional[List[int]] = None,
        devices: Optional[List[str]] = None, checkpoint: Optional[str] = None, warmup: int = 3,
        print_fn: Callable[[str], None] = print) -> List[Dict[str, object]]:
    """Run the benchmark; returns one row per (device, threads) with the median milliseconds of every stage."""
    from rapid_planner.teacher import Teacher

    if devices is None:
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    threads = threads or [torch.get_num_threads()]
    if checkpoint:
        base = Teacher.from_checkpoint(checkpoint)
        label = f"checkpoint {checkpoint}"
    else:
        base = Teacher.untrained(PRESETS[config_name](), seed=0)
        label = f"config {config_name} (random weights)"
    print_fn(f"rapid bench teacher: {label}, {base.model.num_parameters():,} parameters, batch 1, "
             f"median of {repeats} after {warmup} warm-up, torch {torch.__version__}")
    rows = []
    previous = torch.get_num_threads()
    try:
        for device in devices:
            teacher = Teacher(base.model, base.observation_normalizer, base.state_normalizer, device)
            for n in (threads if device == "cpu" else [previous]):
                torch.set_num_threads(n)
                ms = measure(teacher, repeats=repeats, warmup=warmup)
                row = {"device": device, "threads": torch.get_num_threads(), **ms}
                if device == "cuda":
                    row["gpu"] = torch.cuda.get_device_name()
                rows.append(row)
                where = f"{device} ({row['gpu']})" if device == "cuda" else f"cpu, {row['threads']} threads"
                print_fn(f"  {where:<28} " + "  ".join(f"{s} {ms[s]:7.2f} ms" for s in STAGES))
            base.model.to("cpu")
    finally:
        torch.set_num_threads(previous)
    return rows


def _main(args: argparse.Namespace) -> int:
    teacher = checkpoint_paths("bench teacher", args.checkpoint, {"teacher": args.teacher})["teacher"]
    run(args.model, repeats=args.repeats, threads=args.threads, devices=args.devices, checkpoint=teacher,
        warmup=args.warmup)
    return 0
