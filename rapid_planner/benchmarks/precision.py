"""`rapid bench precision`: what bfloat16 autocast does to a trained RAPiD step — plan change, pick changes, time.

    rapid bench precision --checkpoint checkpoints/synthetic-small --data-root D --maps-root D/maps \
        --split test --threads 1 --json results/latency/precision.json

For each scene (`DiagnoseConfig`'s choice: iteration `iteration` of the first `per_type` scenarios of every type) one
RAPiD step (`RAPiDPolicy.plan`, K candidates, NFE, critic selection) runs in float32 and under
`torch.autocast(device, bfloat16)` (encoder, student and critic), each from the same seeded generator; the sampler's
noise is drawn in float32 both times (`RAPiDPolicy.sample`), so every difference is arithmetic. Per scene:
- `plan_change_max_m` / `plan_change_8s_m`: the executed plan's largest / last-pose xy difference (m);
- `same_candidate_max_m`: the float32 pick's candidate decoded in bfloat16 vs float32 (m): the sampler's drift alone;
- `pick_changed`: the critic's argmax is another candidate; `q_rank_corr`: Spearman correlation of the K critic values;
- `encoding_max_abs`: the largest change of an encoder token value;
- `ms_fp32` / `ms_bf16`: thread CPU time of the step, the two precisions alternated.
The summary gives mean, standard error and maximum over scenes. Whether closed-loop scores move is a separate,
paired closed-loop comparison (README, "Latency").
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from rapid_planner.allocator import tune_malloc
from rapid_planner.cli_options import checkpoint_paths, config_from_args, resolve_device
from rapid_planner.data.scene import Scene
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.diagnostics.sampler_diversity import load_scenes, summarize
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.features.ego_dynamics import ego_dynamics
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.rank_correlation import spearman

METRICS = ("plan_change_max_m", "plan_change_8s_m", "same_candidate_max_m", "pick_changed", "q_rank_corr",
           "encoding_max_abs", "ms_fp32", "ms_bf16")


def _xy_change(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per-pose xy distance of two plans [F, >=2] (m)."""
    return torch.linalg.norm(a[..., :2].double() - b[..., :2].double(), dim=-1).cpu().numpy()


def scene_row(policy, raw: Dict[str, torch.Tensor], seed: int, order: int,
              ego: Optional[torch.Tensor] = None) -> Dict[str, float]:
    """Every metric of one scene: the step in float32 and in bfloat16 (in the order given by `order`'s parity)."""
    device = policy.device
    out, ms = {}, {}
    for name in (("fp32", "bf16") if order % 2 == 0 else ("bf16", "fp32")):
        generator = torch.Generator().manual_seed(seed)
        cast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=name == "bf16")
        t0 = time.thread_time()
        with cast:
            out[name] = policy.plan(raw, generator=generator, ego_dynamics=ego)
        ms[name] = (time.thread_time() - t0) * 1e3
    a, b = out["fp32"], out["bf16"]
    i = int(a.index[0])
    with torch.inference_mode():
        normalized = policy.normalize(raw)
        enc32 = policy.teacher.encode(normalized)["encoding"]
        with torch.autocast(device.type, dtype=torch.bfloat16):
            enc16 = policy.teacher.encode(normalized)["encoding"]
    change = _xy_change(a.ego_plan[0], b.ego_plan[0].float())
    same = _xy_change(policy.to_ego_plan(a.candidates[0, i]), policy.to_ego_plan(b.candidates[0, i].float()))
    row = {"plan_change_max_m": float(change.max()), "plan_change_8s_m": float(change[-1]),
           "same_candidate_max_m": float(same.max()), "pick_changed": float(int(b.index[0]) != i),
           "encoding_max_abs": float((enc16.float() - enc32).abs().max()),
           "ms_fp32": ms["fp32"], "ms_bf16": ms["bf16"]}
    if a.q is not None and b.q is not None:
        row["q_rank_corr"] = spearman(a.q[0].float().cpu().numpy(), b.q[0].float().cpu().numpy())
    return row


def run(policy, scenes: Sequence[Scene], seed: int, print_fn: Callable[[str], None] = print,
        progress: bool = True) -> Dict[str, object]:
    """Both precisions on every scene (one warm-up step each first); rows and summary."""
    from tqdm import tqdm

    cfg = FeatureConfig.from_model_config(policy.teacher.config)
    raws = [to_torch({k: v[None] for k, v in build_features(s, cfg).items()}, policy.device) for s in scenes]
    egos = [torch.from_numpy(ego_dynamics(s)[None]).to(policy.device) for s in scenes]
    for cast in (False, True):
        with torch.autocast(policy.device.type, dtype=torch.bfloat16, enabled=cast):
            policy.plan(raws[0], generator=torch.Generator().manual_seed(seed), ego_dynamics=egos[0])
    rows: List[Dict[str, float]] = []
    for n, (scene, raw) in enumerate(tqdm(list(zip(scenes, raws)), desc="precision", unit="scene",
                                          disable=not progress)):
        row = scene_row(policy, raw, seed, n, egos[n])
        row.update({"scenario_token": scene.scenario_token, "scenario_type": scene.scenario_type})
        rows.append(row)
    summary = summarize(rows, METRICS)
    print_fn(f"rapid bench precision: {len(rows)} scenes, K={policy.config.candidates}, NFE={policy.config.nfe}, "
             f"{policy.device}, {torch.get_num_threads()} thread(s)")
    for m in METRICS:
        if m in summary:
            s = summary[m]
            print_fn(f"  {m:<22} mean {s['mean']:10.4f} ± {s['se']:.4f}   max {s['max']:10.4f}")
    if "ms_fp32" in summary:
        print_fn(f"  bf16 / fp32 step time: {summary['ms_bf16']['mean'] / summary['ms_fp32']['mean']:.2f}x")
    return {"summary": summary, "rows": rows}


def _main(args: argparse.Namespace) -> int:
    from rapid_planner.deploy import RAPiDPolicy
    tune_malloc()
    if args.threads:
        torch.set_num_threads(int(args.threads))
    paths = checkpoint_paths("bench precision", args.checkpoint, {r: getattr(args, r) for r in
                                                                 ("teacher", "student", "critic")},
                             ("teacher", "student", "critic"), must_exist=True)
    sampler = config_from_args(DeployConfig, args, "bench precision")
    config = config_from_args(DiagnoseConfig, args, "bench precision", num_samples=sampler.num_candidates)
    policy = RAPiDPolicy.from_checkpoints(teacher=paths["teacher"], student=paths["student"], critic=paths["critic"],
                                          device=resolve_device(args.device), num_candidates=sampler.num_candidates,
                                          nfe=sampler.nfe, measure_time=False)
    scenes = load_scenes(args.data_root, args.maps_root, config)
    result = run(policy, scenes, config.seed, progress=args.progress)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"config": {**vars(config), **{"num_candidates": sampler.num_candidates,
                                                                           "nfe": sampler.nfe}},
                                               "checkpoints": paths, **result}, indent=1, default=str))
    return 0
