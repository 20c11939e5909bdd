"""`rapid bench latency` (alias `rapid bench rapid`): one complete planning step of RAPiD beside the teacher's, per
stage, measured in one run.

Both planners start from the same raw features (batch 1, every neighbour, static-object, lane and route slot occupied:
the encoder's worst case) and end with the ego plan in metres in the ego frame:
- teacher: normalise -> encoder -> official sampling (DPM-Solver++(2M), 10 steps + denoise-to-zero = 11 DiT calls on
  all 1 + predicted_neighbor_num agents) -> ego plan;
- RAPiD: normalise -> encoder (+ the student's per-scene cross-attention keys / values) -> K candidates, NFE student
  calls on the ego token only -> critic Q̄ of the K candidates, argmax, ego plan (`RAPiDPolicy.plan`, K = 32, NFE = 2).
Feature building (`Scene` -> raw tensors on the device) is the same code for both; it is timed in the same loop on the
busy scene of `rapid bench features` (`features` column) and added to the model stages in `step` (the complete step).

The teacher and RAPiD steps are interleaved (teacher, RAPiD, teacher, …) so that background load on a shared machine
hits both alike. Reported: medians (ms) of every stage and of the whole step, the teacher / RAPiD ratio of the whole step and of the
decoder alone (teacher sampling vs RAPiD sampler), the decoder latency for NFE 1 / 2 / 4 / 8 (K = 32), and a K sweep
(sampler + critic, NFE = 2). Weights are random unless checkpoints are given (latency does not depend on their values).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

from rapid_planner.benchmarks.features import busy_scene
from rapid_planner.benchmarks.teacher import synthetic_inputs
from rapid_planner.cli_options import checkpoint_paths, config_from_args, resolve_device
from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.models.critic import Critic, CriticConfig, load_critic
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.models.student import ConsistencyStudent, load_student
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.teacher import Teacher

NFE_SWEEP = (1, 2, 4, 8)
K_SWEEP = (1, 4, 8, 16, 32, 64, 128)


def _sync(device: torch.device) -> Callable[[], None]:
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def teacher_step(teacher, raw, noise) -> Dict[str, float]:
    """One teacher planning step (the `Teacher.plan` path) -> ms of normalise / encoder / sampler and the total."""
    sync = _sync(teacher.device)
    with torch.inference_mode():
        sync()
        t0 = time.perf_counter()
        inputs = teacher.normalize(raw)
        sync()
        t1 = time.perf_counter()
        encoded = teacher.encode(inputs)
        sync()
        t2 = time.perf_counter()
        ego = teacher.sample(inputs, noise=noise, encoded=encoded)["prediction"][:, 0]
        plan = torch.cat([ego[..., :2], torch.atan2(ego[..., 3], ego[..., 2]).unsqueeze(-1)], dim=-1)
        sync()
        t3 = time.perf_counter()
    del plan
    return {"normalize": (t1 - t0) * 1e3, "encoder": (t2 - t1) * 1e3, "sampler": (t3 - t2) * 1e3,
            "total": (t3 - t0) * 1e3}


def rapid_step(policy, raw) -> Dict[str, float]:
    """One `RAPiDPolicy.plan` step -> its own (CUDA-safe) stage timings plus the wall time around the call."""
    sync = _sync(policy.device)
    sync()
    t0 = time.perf_counter()
    out = policy.plan(raw)
    sync()
    return {**out.timings, "wall": (time.perf_counter() - t0) * 1e3}


def _medians(rows: List[Dict[str, float]]) -> Dict[str, float]:
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def feature_step(scene, feature_config, device: torch.device) -> float:
    """ms to build the raw features of one `Scene` and move them to the device."""
    sync = _sync(device)
    t0 = time.perf_counter()
    raw = build_features(scene, feature_config)
    to_torch({k: v[None] for k, v in raw.items()}, device)
    sync()
    return (time.perf_counter() - t0) * 1e3


def side_by_side(teacher, policy, raw, repeats: int, warmup: int) -> Tuple[Dict[str, float], Dict[str, float]]:
    """Teacher and RAPiD steps interleaved (teacher, RAPiD, teacher, …) so that background load hits both alike;
    medians per stage of each, `step` = features + the model stages."""
    scene, fc = busy_scene(), FeatureConfig.from_model_config(teacher.config)
    noise = teacher.noise(1).to(teacher.device)
    t_rows, r_rows = [], []
    for i in range(warmup + repeats):
        tf = feature_step(scene, fc, teacher.device)
        t = teacher_step(teacher, raw, noise)
        rf = feature_step(scene, fc, teacher.device)
        r = rapid_step(policy, raw)
        t.update(features=tf, step=tf + t["total"])
        r.update(features=rf, step=rf + r["total"])
        if i >= warmup:
            t_rows.append(t)
            r_rows.append(r)
    return _medians(t_rows), _medians(r_rows)


def rapid_stages(policy, raw, repeats: int, warmup: int) -> Dict[str, float]:
    """Median ms of every stage of `RAPiDPolicy.plan` and of the whole step."""
    rows = [rapid_step(policy, raw) for _ in range(warmup + repeats)][warmup:]
    return _medians(rows)


def build(config_name: str, device: str, teacher_path: Optional[str] = None, student_path: Optional[str] = None,
          critic_path: Optional[str] = None):
    """(teacher, student, critic) from checkpoints, or untrained on the preset (student from the teacher's DiT)."""
    if teacher_path:
        teacher = Teacher.from_checkpoint(teacher_path, device=device)
    else:
        teacher = Teacher.untrained(PRESETS[config_name](), device=device, seed=0)
    student = load_student(student_path, device) if student_path else ConsistencyStudent.from_teacher(teacher)
    if critic_path:
        critic = load_critic(critic_path, device)
    else:
        state = teacher.state_normalizer
        critic = Critic(CriticConfig.for_teacher(teacher.config.hidden_dim, state.mean[0, 0].tolist(),
                                                 state.std[0, 0].tolist())).to(device)
    return teacher, student.to(device).eval(), critic.eval()


def run(config_name: str = "default", repeats: int = 20, warmup: int = 3, device: str = "cpu",
        threads: Optional[int] = None, num_candidates: int = DeployConfig.num_candidates,
        nfe: int = DeployConfig.nfe,
        nfe_sweep: Sequence[int] = NFE_SWEEP, k_sweep: Sequence[int] = K_SWEEP,
        teacher_path: Optional[str] = None, student_path: Optional[str] = None, critic_path: Optional[str] = None,
        print_fn: Callable[[str], None] = print) -> Dict[str, object]:
    """Run the benchmark; returns every median (ms) and the ratios."""
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        dev = torch.device(device)
        teacher, student, critic = build(config_name, device, teacher_path, student_path, critic_path)
        raw = {k: v.to(dev) for k, v in synthetic_inputs(teacher.config).items()}
        where = f"cuda ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else \
            f"cpu, {torch.get_num_threads()} threads"
        print_fn(f"rapid bench latency: config {teacher_path or config_name}, teacher {teacher.model.num_parameters():,} "
                 f"params, student {student.num_parameters():,}, critic {critic.num_parameters():,}; batch 1, {where}; "
                 f"median of {repeats} after {warmup} warm-up; torch {torch.__version__}")

        def policy(**over):
            return RAPiDPolicy(teacher, student, critic, DeployConfig(**{"num_candidates": num_candidates,
                                                                       "nfe": nfe, **over}))

        t, r = side_by_side(teacher, policy(), raw, repeats, warmup)
        result: Dict[str, object] = {"device": where, "config": teacher_path or config_name,
                                     "num_candidates": num_candidates, "nfe": nfe, "teacher": t, "rapid": r,
                                     "ratio_step": t["step"] / r["step"],
                                     "ratio_model": t["total"] / r["total"],
                                     "ratio_decoder": t["sampler"] / r["sampler"]}
        print_fn(f"  {'stage':<10} {'teacher':>10} {'RAPiD':>10}   (RAPiD: K={num_candidates}, NFE={nfe}, critic)")
        for stage in ("features", "normalize", "encoder", "sampler", "critic", "total", "step"):
            tv = f"{t[stage]:10.2f}" if stage in t else f"{'-':>10}"
            label = {"total": "model", "step": "step"}.get(stage, stage)
            print_fn(f"  {label:<10} {tv} {r[stage]:10.2f}")
        print_fn(f"  complete step (features + model): teacher / RAPiD = {result['ratio_step']:.2f}x;  model only "
                 f"{result['ratio_model']:.2f}x;  decoder only (11 joint DiT calls vs {nfe} batched student calls): "
                 f"{result['ratio_decoder']:.2f}x")

        sweep_nfe = {}
        for n in nfe_sweep:
            sweep_nfe[n] = rapid_stages(policy(nfe=n), raw, repeats, warmup)["sampler"]
        result["nfe_sampler_ms"] = sweep_nfe
        print_fn("  decoder (sampler) by NFE, K=%d: " % num_candidates +
                 "  ".join(f"NFE {n}: {v:.2f} ms" for n, v in sweep_nfe.items()))
        sweep_k = {}
        for k in k_sweep:
            s = rapid_stages(policy(num_candidates=k), raw, repeats, warmup)
            sweep_k[k] = {"sampler": s["sampler"], "critic": s["critic"], "total": s["total"]}
        result["k_sweep_ms"] = sweep_k
        print_fn(f"  K sweep (NFE={nfe}): " + "  ".join(
            f"K {k}: {v['sampler']:.1f}+{v['critic']:.1f} ({v['total']:.1f})" for k, v in sweep_k.items())
                 + "   [sampler+critic (step) ms]")
        return result
    finally:
        torch.set_num_threads(previous)


def _main(args: argparse.Namespace) -> int:
    paths = checkpoint_paths("bench latency", args.checkpoint, {r: getattr(args, r) for r in ("teacher", "student",
                                                                                              "critic")})
    sampler = config_from_args(DeployConfig, args, "bench latency")
    result = run(args.model, repeats=args.repeats, warmup=args.warmup, device=resolve_device(args.device),
                 threads=args.threads, num_candidates=sampler.num_candidates, nfe=sampler.nfe,
                 teacher_path=paths["teacher"], student_path=paths["student"], critic_path=paths["critic"],
                 nfe_sweep=NFE_SWEEP if args.nfe_sweep is None else args.nfe_sweep,
                 k_sweep=K_SWEEP if args.k_sweep is None else args.k_sweep)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0
