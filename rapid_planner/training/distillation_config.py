"""The settings of `rapid distill` (torch-free: the command line reads them without loading torch)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Optional

from rapid_planner.policy.deploy_config import ACTION_CLIP

DISTANCES = ("huber", "squared", "pseudo_huber")
WEIGHTINGS = ("uniform", "snr")
GUIDANCE_READOUTS = ("one_step", "two_step")


DEFAULT_OUTPUT_BASIS = 16  # spline control points of the student's plan (results/student/README.md: the spline head)


@dataclass
class DistillConfig:
    """Stage 3 settings (defaults: the paper's where it states them, ours otherwise)."""

    # --- inputs / outputs
    teacher: str = ""  # teacher checkpoint (official folder or our .pt)
    cache: str = ""  # feature-cache folder (`rapid cache-features`)
    critic: Optional[str] = None  # critic checkpoint (`rapid train-critic`); None = no guidance
    out: str = "runs/distill"  # output folder: last.pt, student.pt, loss_curves.png, history.json
    student: str = "discrete"  # "discrete" (deployed) or "scm" (TrigFlow sibling)
    preconditioning: str = "boundary"  # discrete student: "boundary" (skip confined to t_ε) or "edm" (the paper's)
    skip_sigma: float = 0.05  # σ_b of the boundary preconditioning (models.student.boundary_coefficients)
    output_basis: Optional[int] = None  # spline control points of the plan; 0: poses free; None: 16 (0 if velocity)
    # --- discrete consistency distillation
    num_intervals: int = 20  # N, grid intervals (N + 1 nodes)
    grid: str = "logSNR"  # grid spacing: "logSNR" (default) or "uniform" (in t; the ablation)
    t_max: float = 0.98  # T, the largest student time
    t_eps: float = 1e-3  # t_ε, the smallest grid time
    ema_decay: float = 0.999  # μ of the EMA target θ⁻
    weighting: str = "uniform"  # w(t_n): "uniform" (1) or "snr" (α_n² / σ_n²)
    distance: str = "huber"  # d: "huber" (summed), "squared" (summed), "pseudo_huber"
    huber_delta: float = 1.0  # δ of the Huber distance
    pseudo_huber_c: Optional[float] = None  # c of the pseudo-Huber distance; None = 0.00054 sqrt(dims) (iCT)
    anchor_t_max: float = 0.1  # t_max of the low-noise data anchor: t_d ~ U(t_ε, anchor_t_max)
    w_cd: float = 1.0  # λ, weight of L_CD
    w_dsm: float = 1.0  # w_dsm (λ_anc), weight of the data anchor
    init_steps: int = 500  # warm start: the first steps regress f_θ onto the teacher's denoiser D_ψ (0 = off)
    # --- critic guidance (both students)
    w_q: float = 0.05  # w_q (β), weight of the normalised critic term (small: distillation dominates)
    readout_clip: float = ACTION_CLIP  # the guided readout is clip(f, ±readout_clip): the paper's ±1 cuts plans at x = 30 m
    q_scale_momentum: float = 0.99  # momentum of the running mean |Q| (initialised with the first batch)
    guidance_readout: str = "one_step"  # what L_Q scores: "one_step" f(σ_T z, T) (the paper's) or "two_step" (deployed)
    guidance_t_floor: float = 1e-3  # "two_step": the deployed grid linspace(T, t_floor, 3) (DeployConfig.t_floor)
    # --- sCM
    scm_p_mean: float = -1.0  # P_mean of log tan t
    scm_p_std: float = 1.4  # P_std of log tan t
    scm_tangent_c: float = 0.1  # c of the tangent normalisation g / (||g|| + c)
    scm_output: str = "x0"  # sCM F_θ: "x0" (velocity implied by the preconditioned x0 predictor) or "velocity"
    scm_warmup_steps: int = 500  # tangent warm-up: r of the tangent's second term rises 0 → 1 over these steps
    w_cons: float = 1.0  # weight of L_sCM
    w_diff: float = 1.0  # weight of the velocity anchor L_diff
    # --- optimisation
    steps: int = 20000  # optimiser steps
    batch_size: int = 64  # scenes per step
    lr: float = 1e-4  # AdamW learning rate (the student starts from the teacher's decoder)
    weight_decay: float = 0.0  # AdamW weight decay
    warmup_steps: int = 500  # linear learning-rate warm-up
    grad_clip: float = 1.0  # max global gradient norm (0 = off)
    dropout: Optional[float] = None  # student attention dropout; None = teacher's (discrete), 0 (scm)
    seed: int = 0  # master seed (data order and every noise draw)
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:1", ...
    num_workers: int = 0  # DataLoader worker processes
    log_every: int = 10  # steps between logged loss values
    save_every: int = 500  # steps between `last.pt` writes
    progress: bool = True  # tqdm progress bar

    def __post_init__(self) -> None:
        if self.student not in ("discrete", "scm"):
            raise ValueError(f"student must be 'discrete' or 'scm', got {self.student!r}")
        if self.preconditioning not in ("boundary", "edm"):
            raise ValueError(f"preconditioning must be 'boundary' or 'edm', got {self.preconditioning!r}")
        if not self.skip_sigma > 0.0:
            raise ValueError(f"skip_sigma must be positive, got {self.skip_sigma}")
        if self.scm_output not in ("x0", "velocity"):
            raise ValueError(f"scm_output must be 'x0' or 'velocity', got {self.scm_output!r}")
        if self.output_basis is not None and self.output_basis < 0:
            raise ValueError(f"output_basis must be >= 0 (0: every pose free), got {self.output_basis}")
        if self.scm_warmup_steps < 0:
            raise ValueError(f"scm_warmup_steps must be >= 0, got {self.scm_warmup_steps}")
        if self.guidance_readout not in GUIDANCE_READOUTS:
            raise ValueError(f"guidance_readout must be one of {GUIDANCE_READOUTS}, got {self.guidance_readout!r}")
        if self.grid not in ("logSNR", "uniform"):
            raise ValueError(f"grid must be 'logSNR' or 'uniform', got {self.grid!r}")
        if self.distance not in DISTANCES:
            raise ValueError(f"distance must be one of {DISTANCES}, got {self.distance!r}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        if not (0.0 < self.t_eps < self.anchor_t_max <= self.t_max <= 1.0):
            raise ValueError(f"need 0 < t_eps < anchor_t_max <= t_max <= 1, got {self.t_eps}, {self.anchor_t_max}, "
                             f"{self.t_max}")
        if self.num_intervals < 1 or not (0.0 <= self.ema_decay < 1.0):
            raise ValueError(f"need num_intervals >= 1 and 0 <= ema_decay < 1, got {self.num_intervals}, "
                             f"{self.ema_decay}")

    @property
    def student_output_basis(self) -> int:
        """The student's `output_basis`: as given, else `DEFAULT_OUTPUT_BASIS` for x0 students and 0 for the velocity
        sCM student (which has no x0 prediction to smooth)."""
        if self.output_basis is not None:
            return int(self.output_basis)
        return 0 if (self.student == "scm" and self.scm_output == "velocity") else DEFAULT_OUTPUT_BASIS

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)
