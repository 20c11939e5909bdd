"""The settings of `rapid build-buffer` (torch-free: the command line reads them without loading torch)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from rapid_planner.geometry.plan_perturbations import PERTURBATIONS
from rapid_planner.scoring.config import SCORERS

SOURCES = ("log", "teacher")  # source ids are the positions in this tuple
ALT_KINDS = ("teacher", "student", *PERTURBATIONS)  # kinds of alternative actions; ids are the positions


@dataclass
class BufferConfig:
    """What `rapid build-buffer` builds."""

    data_root: str  # NUPLAN_DATA_ROOT-style folder (with nuplan-v1.1/splits/<split>/) or a folder of .db files
    maps_root: str  # maps folder with nuplan-maps-v1.0.json
    teacher: str  # teacher checkpoint (official folder / .pth, or ours), or "untrained:<preset>" for smoke tests
    out: str  # output folder
    split: Optional[str] = None  # split folder name ("mini", "train", ...); None = data_root holds the .db files
    sources: Tuple[str, ...] = SOURCES  # which sources to record: "log", "teacher"
    max_scenarios: Optional[int] = None  # a seeded random subset of this many scenarios (None = all)
    scenario_tokens: Optional[List[str]] = None  # only these scenarios (applied before max_scenarios)
    scenarios_per_shard: int = 1  # scenarios per shard file (the unit of parallel work and of resuming)
    step_stride: int = 1  # keep every n-th planning step of each source
    balance: bool = True  # equal step counts per source and scenario (50/50 buffer)
    seed: int = 0  # seed of the scenario subset and of the teacher's sampling noise
    workers: int = 1  # parallel processes (1 = in this process)
    device: str = "cpu"  # device of the teacher (encoder and rollout sampling); scoring runs on CPU
    state_dtype: str = "float16"  # storage dtype of s and s' ("float16" halves the buffer, "float32")
    encode_batch: int = 64  # scenes per encoder call
    sim_agents: str = "log"  # teacher rollouts: "log" (non-reactive) or "idm" agents
    sim_duration_s: Optional[float] = None  # teacher rollout length (None = the simulation's default)
    scorer: str = "diffusion_es"  # reward, a name of `scoring.config.SCORERS` ("diffusion_es": the paper's)
    progress_reference: str = "log"  # progress normalised against the expert's plan ("log") or not at all ("none")
    teacher_samples: int = 0  # extra teacher plans per kept state, scored but not executed (0: the paper's one action)
    student: Optional[str] = None  # student checkpoint whose candidates join each kept state's action set
    student_samples: int = 0  # student candidates per kept state (K of one deployed pass; needs `student`)
    perturbations: bool = False  # the structured perturbations of the executed action join the set

    def __post_init__(self) -> None:
        self.sources = tuple(self.sources)
        bad = [s for s in self.sources if s not in SOURCES]
        if bad or not self.sources:
            raise ValueError(f"sources must be a non-empty subset of {SOURCES}, got {self.sources}")
        if self.step_stride < 1 or self.scenarios_per_shard < 1 or self.workers < 1 or self.encode_batch < 1:
            raise ValueError("step_stride, scenarios_per_shard, workers and encode_batch must be >= 1")
        if self.state_dtype not in ("float16", "float32"):
            raise ValueError(f"state_dtype must be 'float16' or 'float32', got {self.state_dtype!r}")
        if self.progress_reference not in ("log", "none"):
            raise ValueError(f"progress_reference must be 'log' or 'none', got {self.progress_reference!r}")
        if self.teacher_samples < 0 or self.student_samples < 0:
            raise ValueError("teacher_samples and student_samples must be >= 0")
        if self.student_samples and not self.student:
            raise ValueError("student_samples needs a student checkpoint (student=...)")
        if self.scorer not in SCORERS:
            raise ValueError(f"scorer must be one of {sorted(SCORERS)}, got {self.scorer!r}")

    @property
    def alternatives(self) -> int:
        """A, the actions scored beside the executed one at every kept state."""
        return self.teacher_samples + self.student_samples + (len(PERTURBATIONS) if self.perturbations else 0)

    def alternative_kinds(self) -> List[str]:
        """The kind of each of the A alternatives, in their order in a shard."""
        return (["teacher"] * self.teacher_samples + ["student"] * self.student_samples
                + (list(PERTURBATIONS) if self.perturbations else []))

    def identity(self) -> Dict[str, Any]:
        """The fields that decide the buffer's content (resuming requires them to be equal)."""
        d = dataclasses.asdict(self)
        for k in ("out", "workers", "device", "encode_batch"):
            d.pop(k)
        d["sources"] = list(self.sources)
        return d
