"""`rapid bench latency` (alias `rapid bench rapid`): one complete planning step of RAPiD beside the teacher's, per
stage, measured in one run.

Both planners start from the same raw features (batch 1, every neighbour, static-object, lane and route slot occupied:
the encoder's worst case) and end with the ego plan in metres in the ego frame:
- teacher: normalise -> encoder -> official sampling (DPM-Solver++(2M), 10 steps + denoise-to-zero = 11 DiT calls on
  all 1 + predicted_neighbor_num agents) -> ego plan;
- RAPiD: normalise -> encoder (+ the student's per-scene cross-attention keys / values) -> K candidates, NFE student
  calls on the ego token only -> critic Q̄ of the K candidates, argmax, ego plan (`RAPiDPolicy.plan`, K = 32, NFE = 2).
Feature building (`Scene` -> raw tensors on the device) is the same code for every planner; it is timed in the same
loop on the busy scene of `rapid bench features` (`features` column) and added to the model stages in `step` (the
complete step).

Beside them, where asked and possible:
- official (`--official`, on by default; skipped with the reason printed where the official DiffusionPlanner code is
  not importable): the official planner's own per-step path on the same raw features and the teacher's weights
  (`benchmarks/official.py`: its normaliser, `Diffusion_Planner.forward` with autograd as the planner leaves it, its
  output handling);
- RAPiD compiled (`--compile-student`, `--compile-critic`: `DeployConfig.compile_student` / `compile_critic`, the
  student's network and / or the critic's scoring compiled and warmed up before the timed loop; a part whose
  compilation fails runs eagerly, with the warning printed, and the row says which parts compiled).

The steps are interleaved (teacher, RAPiD, [RAPiD compiled], [official], teacher, …) so that background load on a
shared machine hits all alike. Reported: medians (ms) of every stage and of the whole step, the ratios of the whole step
(teacher / RAPiD, official / RAPiD, official / teacher, eager / compiled RAPiD) and of the decoder alone (teacher
sampling vs RAPiD sampler), the decoder latency for NFE 1 / 2 / 4 / 8 (K = 32), and a K sweep (sampler + critic,
NFE = 2), plus which allocator the process runs on (`rapid_planner.allocator`: tuned glibc malloc, or a preloaded tcmalloc). Weights are random unless
checkpoints are given (latency does not depend on their values); compare ratios from one run, not absolute times
across runs on a shared machine.
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Callable, Dict, List, Optional, Sequence

import torch

from rapid_planner.allocator import tune_malloc
from rapid_planner.benchmarks.features import busy_scene
from rapid_planner.benchmarks.official import OfficialUnavailable, official_planner, official_step
from rapid_planner.benchmarks.teacher import synthetic_inputs
from rapid_planner.benchmarks.timing import device_sync, medians
from rapid_planner.cli_options import checkpoint_paths, config_from_args, resolve_device
from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM
from rapid_planner.models.critic import Critic, CriticConfig, load_critic
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.models.student import ConsistencyStudent, load_student
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.teacher import Teacher

NFE_SWEEP = (1, 2, 4, 8)
K_SWEEP = (1, 4, 8, 16, 32, 64, 128)


def teacher_step(teacher, raw, noise) -> Dict[str, float]:
    """One teacher planning step (the `Teacher.plan` path) -> ms of normalise / encoder / sampler and the total."""
    sync = device_sync(teacher.device)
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


def still_ego(policy, raw) -> Optional[torch.Tensor]:
    """Ego dynamics [B, 6] of a standing ego for a critic that reads them (the values do not change the work), else
    None."""
    if not policy.needs_ego_dynamics:
        return None
    return torch.zeros(next(iter(raw.values())).shape[0], EGO_DYNAMICS_DIM, device=policy.device)


def rapid_step(policy, raw) -> Dict[str, float]:
    """One `RAPiDPolicy.plan` step -> its own (CUDA-safe) stage timings plus the wall time around the call."""
    sync = device_sync(policy.device)
    sync()
    t0 = time.perf_counter()
    out = policy.plan(raw, ego_dynamics=still_ego(policy, raw))
    sync()
    return {**out.timings, "wall": (time.perf_counter() - t0) * 1e3}


def feature_step(scene, feature_config, device: torch.device) -> float:
    """ms to build the raw features of one `Scene` and move them to the device."""
    sync = device_sync(device)
    t0 = time.perf_counter()
    raw = build_features(scene, feature_config)
    to_torch({k: v[None] for k, v in raw.items()}, device)
    sync()
    return (time.perf_counter() - t0) * 1e3


def side_by_side(steps: Dict[str, Callable[[], Dict[str, float]]], config, device: torch.device, repeats: int,
                 warmup: int) -> Dict[str, Dict[str, float]]:
    """The planners' steps interleaved (one of each in turn) so that background load hits all alike; per planner the
    medians of every stage, with `features` (building the busy scene's features) and `step` = features + the model
    stages."""
    scene, fc = busy_scene(), FeatureConfig.from_model_config(config)
    rows: Dict[str, List[Dict[str, float]]] = {name: [] for name in steps}
    for i in range(warmup + repeats):
        for name, step in steps.items():
            features = feature_step(scene, fc, device)
            row = step()
            row.update(features=features, step=features + row["total"])
            if i >= warmup:
                rows[name].append(row)
    return {name: medians(r) for name, r in rows.items()}


def rapid_stages(policy, raw, repeats: int, warmup: int) -> Dict[str, float]:
    """Median ms of every stage of `RAPiDPolicy.plan` and of the whole step."""
    rows = [rapid_step(policy, raw) for _ in range(warmup + repeats)][warmup:]
    return medians(rows)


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


COLUMNS = {"teacher": "teacher", "rapid": "RAPiD", "rapid_compiled": "RAPiD comp", "official": "official"}
TABLE_STAGES = ("features", "normalize", "encoder", "sampler", "critic", "output", "total", "step")


def run(config_name: str = "default", repeats: int = 20, warmup: int = 3, device: str = "cpu",
        threads: Optional[int] = None, num_candidates: int = DeployConfig.num_candidates,
        nfe: int = DeployConfig.nfe,
        nfe_sweep: Sequence[int] = NFE_SWEEP, k_sweep: Sequence[int] = K_SWEEP,
        teacher_path: Optional[str] = None, student_path: Optional[str] = None, critic_path: Optional[str] = None,
        official: bool = True, compile_student: bool = False, compile_critic: bool = False,
        print_fn: Callable[[str], None] = print) -> Dict[str, object]:
    """Run the benchmark; returns every median (ms) and the ratios."""
    previous = torch.get_num_threads()
    allocator = tune_malloc()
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
        print_fn(f"  allocator: {allocator}")
        result: Dict[str, object] = {"device": where, "config": teacher_path or config_name,
                                     "num_candidates": num_candidates, "nfe": nfe, "allocator": allocator}

        def policy(**over):
            return RAPiDPolicy(teacher, student, critic, DeployConfig(**{"num_candidates": num_candidates,
                                                                       "nfe": nfe, **over}))

        noise = teacher.noise(1).to(dev)
        eager = policy()
        steps: Dict[str, Callable[[], Dict[str, float]]] = {
            "teacher": lambda: teacher_step(teacher, raw, noise), "rapid": lambda: rapid_step(eager, raw)}
        if compile_student or compile_critic:
            t0 = time.perf_counter()
            compiled = policy(compile_student=compile_student, compile_critic=compile_critic)
            parts = [p for p, ok in (("student", compiled.student_compiled), ("critic", compiled.critic_compiled))
                     if ok]
            if parts:
                result["compile_warmup_s"] = time.perf_counter() - t0
                result["compiled_parts"] = parts
                steps["rapid_compiled"] = lambda: rapid_step(compiled, raw)
                print_fn(f"  compiled (torch.compile): {' and '.join(parts)}, warmed up in "
                         f"{result['compile_warmup_s']:.1f} s, before the timed loop")
            else:
                result["rapid_compiled_skipped"] = "torch.compile failed (see the warnings)"
                print_fn(f"  RAPiD compiled: skipped: {result['rapid_compiled_skipped']}")
        if official:
            try:
                planner = official_planner(teacher)
                steps["official"] = lambda: official_step(planner, raw)
                print_fn("  official: Diffusion_Planner of the official code with the teacher's weights, its own "
                         "normaliser, forward (autograd on, as its planner runs) and output handling; features ours")
            except OfficialUnavailable as e:
                result["official_skipped"] = str(e)
                print_fn(f"  official planner path: skipped: {e}")

        medians_by = side_by_side(steps, teacher.config, dev, repeats, warmup)
        result.update(medians_by)
        t, r = medians_by["teacher"], medians_by["rapid"]
        result.update(ratio_step=t["step"] / r["step"], ratio_model=t["total"] / r["total"],
                      ratio_decoder=t["sampler"] / r["sampler"])
        if "official" in medians_by:
            o = medians_by["official"]
            result.update(ratio_official_rapid=o["step"] / r["step"], ratio_official_teacher=o["step"] / t["step"])
        if "rapid_compiled" in medians_by:
            result["ratio_rapid_compiled"] = r["step"] / medians_by["rapid_compiled"]["step"]
        names = list(medians_by)
        print_fn(f"  {'stage':<10} " + " ".join(f"{COLUMNS[n]:>10}" for n in names)
                 + f"   (RAPiD: K={num_candidates}, NFE={nfe}, critic)")
        for stage in TABLE_STAGES:
            if not any(stage in medians_by[n] for n in names):
                continue
            cells = [f"{medians_by[n][stage]:10.2f}" if stage in medians_by[n] else f"{'-':>10}" for n in names]
            print_fn(f"  {({'total': 'model'}).get(stage, stage):<10} " + " ".join(cells))
        print_fn(f"  complete step (features + model): teacher / RAPiD = {result['ratio_step']:.2f}x;  model only "
                 f"{result['ratio_model']:.2f}x;  decoder only (11 joint DiT calls vs {nfe} batched student calls): "
                 f"{result['ratio_decoder']:.2f}x")
        if "official" in medians_by:
            print_fn(f"  complete step: official / RAPiD = {result['ratio_official_rapid']:.2f}x;  official / teacher "
                     f"= {result['ratio_official_teacher']:.2f}x")
        if "rapid_compiled" in medians_by:
            print_fn(f"  complete step: RAPiD eager / compiled ({' and '.join(result['compiled_parts'])}) = "
                     f"{result['ratio_rapid_compiled']:.2f}x")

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
                 k_sweep=K_SWEEP if args.k_sweep is None else args.k_sweep,
                 official=args.official, compile_student=sampler.compile_student,
                 compile_critic=sampler.compile_critic)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0
