"""Does the student fit its distillation targets? Each Stage-3 loss term beside its noise floor, on held-out samples.

    rapid diagnose student --checkpoint B --data-root D --maps-root D/maps --split val --cache C/val --out …

For `num_samples` samples of a feature cache (held-out: the val cache), with the student in eval mode and its EMA
target θ⁻ = θ (what the target is at convergence), every term of the distillation loss (`training.distillation`) is
evaluated on fixed, seeded draws: L_CD (one grid pair per sample), the data anchor L_DSM and the warm-start term
L_init, each next to its noise floor on the same draws (`Distiller.noise_floor`).

The floor is the loss of a student whose network term were exact but blind to the per-pose noise ε of its input:
what is left is the noise the skip paths copy, d((c(t_online) - c(t_target)) ε, 0) with c = c_skip σ̃. A loss at its
floor means the network learned nothing a noise-blind one could not; a loss well below it, that the network does
cancel per-pose noise; a floor near 0 (the boundary preconditioning) means the targets hold no noise to fit. The
ratio loss / floor is reported with both. The sCM student (TrigFlow) adds its velocity anchor L_diff beside its
floor (`Distiller.loss_scm`): the paper's velocity output must reproduce cos t · z pose by pose, the x0 output only
the boundary skip's copy.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from rapid_planner.training.distillation import Distiller, StepBatches
from rapid_planner.training.distillation_config import DistillConfig
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS

TERMS = ("cd", "anchor", "init")


def distillation_fit(teacher: Any, student: Any, cache: Any, config: Optional[DistillConfig] = None,
                     num_samples: int = 256, batch_size: int = 32, seed: int = 0,
                     progress: bool = False) -> Dict[str, Dict[str, float]]:
    """{term: {loss, floor, ratio, loss_se, floor_se, n}} over `num_samples` samples of `cache` (a `FeatureCache` or
    any map-style dataset of feature dicts with "future")."""
    from tqdm import tqdm

    cfg = replace(config or DistillConfig(), student=student.parameterization, init_steps=0, device="cpu",
                  scm_output=student.scm_output)
    terms = TERMS + (("diff",) if student.parameterization == "scm" else ())
    distiller = Distiller(teacher, student, cfg)
    distiller.target = student  # θ⁻ = θ
    student.eval()
    n = min(int(num_samples), len(cache))
    batches = list(StepBatches(len(cache), batch_size, seed, 0, math.ceil(n / batch_size)))
    values: Dict[str, List[float]] = {f"{t}{s}": [] for t in terms for s in ("", "_floor")}
    weights: List[int] = []
    keys = tuple(k for k in FEATURE_KEYS + ("future",) if k in cache[0])
    with torch.no_grad():
        for i, indices in enumerate(tqdm(batches, desc="loss floors", unit="batch", disable=not progress)):
            batch = cache.batch(indices, keys) if hasattr(cache, "batch") else _stack([cache[j] for j in indices])
            g = torch.Generator(device=distiller.device).manual_seed(seed * 1_000_003 + i)
            inputs, encoded, a0 = distiller.prepare(batch)
            ctx = student.context(encoded)
            floors: Dict[str, torch.Tensor] = {}
            losses = {"cd": distiller.loss_cd(ctx, ctx, encoded, inputs, a0, g, floors),
                      "anchor": distiller.loss_anchor(ctx, a0[:, :1], g, floors),
                      "init": distiller.loss_init(ctx, encoded, inputs, a0, g, floors)}
            if "diff" in terms:
                losses["diff"] = distiller.loss_scm(ctx, encoded, inputs, a0, g, floors)[1]
            for term in terms:
                values[term].append(float(losses[term]))
                values[f"{term}_floor"].append(float(floors[term]))
            weights.append(len(indices))
    w = np.asarray(weights, dtype=np.float64)
    out: Dict[str, Dict[str, float]] = {}
    for term in terms:
        loss, floor = np.asarray(values[term]), np.asarray(values[f"{term}_floor"])
        out[term] = {"loss": _mean(loss, w), "floor": _mean(floor, w), "loss_se": _se(loss, w),
                     "floor_se": _se(floor, w), "n": int(w.sum())}
        out[term]["ratio"] = out[term]["loss"] / out[term]["floor"] if out[term]["floor"] > 0 else float("inf")
    return out


def _stack(samples: List[Dict[str, Any]]) -> Dict[str, torch.Tensor]:
    from rapid_planner.training.distillation import collate

    return collate(samples)


def _mean(v: np.ndarray, w: np.ndarray) -> float:
    return float((v * w).sum() / w.sum())


def _se(v: np.ndarray, w: np.ndarray) -> float:
    """Standard error of the batch means (batches of equal size but the last)."""
    if len(v) < 2:
        return 0.0
    return float(np.sqrt(np.average((v - _mean(v, w)) ** 2, weights=w) / (len(v) - 1)))


def markdown(fit: Dict[str, Dict[str, float]], title: str = "Distillation losses beside their noise floors") -> str:
    lines = [f"## {title}", "",
             "The floor is what a network blind to per-pose noise reaches (`rapid_planner/diagnostics/student_fit.py`).",
             "", "| term | samples | loss | noise floor | loss / floor |", "|---|---|---|---|---|"]
    names = {"cd": "L_CD (consistency)", "anchor": "L_DSM (data anchor)", "init": "L_init (teacher denoiser)",
             "diff": "L_diff (sCM velocity anchor)"}
    for term, v in fit.items():
        ratio = f"{v['ratio']:.3f}" if math.isfinite(v["ratio"]) else "—"
        lines.append(f"| {names.get(term, term)} | {v['n']} | {v['loss']:.4f} ± {v['loss_se']:.4f} | "
                     f"{v['floor']:.4f} ± {v['floor_se']:.4f} | {ratio} |")
    return "\n".join(lines) + "\n"
