"""The deployment settings of RAPiD (paper Alg. 2): K, NFE, the selection rule, the clip, the sampler's noise.

Torch-free at import (the command line reads these defaults without loading torch); `deploy.py` holds the sampler.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

if TYPE_CHECKING:
    import torch
    from torch import Tensor

SELECTIONS = ("critic", "random", "pdm", "cascade", "none")
# selections the policy cannot make on features alone: the caller that holds the scenes picks (`policy_step.RAPiDStep`)
SCENE_SELECTIONS = ("pdm", "cascade")
CRITIC_SELECTIONS = ("critic", "cascade")  # selections that evaluate the critic (and need one)
PDM_RULES = ("run_time", "reward")  # the scorer's rules of selection "pdm" (`scoring.pdm_selection.SCORER_RULES`)


# The paper clips actions to ±1 in the normalised space. With DiffusionPlanner's state normaliser (x = 10 + 20 a) that
# bound is x <= 30 m, which cuts off the 8 s plans of any ego faster than ~3.75 m/s and stalls the closed loop. We keep
# the clip as a guard against outlier readouts and set it where no real plan reaches: ±10 is x in [-190, 210] m,
# y in ±200 m. `clip=1` is the paper's value (an ablation; results/ has its closed-loop effect).
ACTION_CLIP = 10.0

# The student's output is f = s(t) x_t + (network term), s(t) = c_skip / α_t. After a re-noise x_t = α_t a + σ_t z the
# skip path copies s(t) σ_t z into the readout, white noise per pose that the network has to cancel. DiffusionPlanner's
# DiT reads a whole trajectory as one token, so it cannot reproduce per-pose noise and the copy stays in the plan.
# "cancel" subtracts the known copy, x0 = f(x_t, t) - s(t) σ_t z; the readout from pure noise is unchanged. "keep" is
# the paper's Alg. 2 and stays available as the ablation (results/ compares the two closed loop).
SKIP_NOISE = ("keep", "cancel")


@dataclass
class DeployConfig:
    """The deployment sampler and selection rule (defaults: the paper's deployment, K = 32, NFE = 2)."""

    num_candidates: int = 32  # K, candidates drawn per planning step (ignored by selection "none": K = 1)
    nfe: int = 2  # student calls per candidate: readout at T, then NFE - 1 re-noise + readout steps
    selection: str = "critic"  # "critic" (argmax Q̄), "random" (uniform pick), "pdm" (argmax modified PDM score), "cascade" (the critic's top, re-ranked by PDM), "none" (K = 1)
    pdm_rules: str = "run_time"  # selections "pdm" / "cascade" score by "run_time" (config.run_time_selection) or "reward" rules
    cascade_top: int = 4  # selection "cascade": the critic's this many best candidates are scored by the PDM scorer
    clip: float = ACTION_CLIP  # final readout clamped to [-clip, clip] (normalised action space; see ACTION_CLIP)
    seed: int = 0  # seed of the policy's noise generator (same seed and inputs -> same plan)
    t_max: float = 0.98  # T, the time of the first readout (the student's maximum time)
    t_floor: float = 1e-3  # the floor of linspace(T, t_floor, NFE + 1); it is never evaluated
    noise_scale: float = 1.0  # z ~ N(0, noise_scale² I); 1 is the paper's (the teacher's own sampler uses 0.5)
    skip_noise: str = "cancel"  # re-noise copied by the student's skip path: "cancel" (ours) or "keep" (Alg. 2); SKIP_NOISE
    check_finite: bool = True  # raise on NaN / inf inputs (one host sync per step, before the encoder)
    measure_time: bool = True  # fill `PlanOutput.timings` (reading the timers syncs once, at the end)
    compile_student: bool = False  # torch.compile the student's per-call network, warmed up when the policy is built
    compile_critic: bool = False  # torch.compile the critic's scoring of the candidates, warmed up likewise

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        if int(self.num_candidates) < 1 or int(self.nfe) < 1:
            raise ValueError(f"num_candidates and nfe must be >= 1, got {self.num_candidates}, {self.nfe}")
        if not (0.0 <= self.t_floor < self.t_max <= 1.0):
            raise ValueError(f"need 0 <= t_floor < t_max <= 1, got t_floor={self.t_floor}, t_max={self.t_max}")
        if int(self.cascade_top) < 1:
            raise ValueError(f"cascade_top must be >= 1, got {self.cascade_top}")
        if self.pdm_rules not in PDM_RULES:
            raise ValueError(f"pdm_rules must be one of {PDM_RULES}, got {self.pdm_rules!r}")
        if self.skip_noise not in SKIP_NOISE:
            raise ValueError(f"skip_noise must be one of {SKIP_NOISE}, got {self.skip_noise!r}")
        if self.clip <= 0:
            raise ValueError(f"clip must be positive, got {self.clip}")

    @property
    def uses_critic(self) -> bool:
        """Whether the selection evaluates the critic (`CRITIC_SELECTIONS`)."""
        return self.selection in CRITIC_SELECTIONS

    @property
    def candidates(self) -> int:
        """K actually decoded."""
        return 1 if self.selection == "none" else int(self.num_candidates)

    def time_grid(self, device: Optional[torch.device] = None) -> Tensor:
        """linspace(T, t_floor, NFE + 1): the NFE readout times are the first NFE nodes (float64)."""
        import torch

        return torch.linspace(self.t_max, self.t_floor, int(self.nfe) + 1, dtype=torch.float64, device=device)
