"""The settings of `rapid train-teacher` (torch-free: the command line reads them without loading torch)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TeacherTrainConfig:
    """How `rapid train-teacher` trains (official values unless noted)."""

    model: str = "small"  # model size: preset default | medium | small | tiny, or an official args.json / checkpoint folder
    init_checkpoint: str = ""  # start from these teacher weights (official folder or ours; sets size + normalisers)
    epochs: int = 20  # passes over the cache (official: 500 over ~1M samples)
    schedule_steps: int = 0  # optimiser steps of the run and its LR schedule instead of epochs (0 = epochs); below an epoch a seeded random part of the cache
    batch_size: int = 64  # samples per optimiser step (official: 2048 on 8 GPUs)
    learning_rate: float = 5e-4  # AdamW peak learning rate
    weight_decay: float = 0.01  # AdamW weight decay (the torch default the official script uses)
    warmup_epochs: float = 1.0  # linear warm-up from 0.1 x lr over this many epochs (official: 5 of 500)
    lr_schedule: str = "cosine"  # after warm-up: "cosine" decay to 0, or "constant" (what the official code does)
    ema_decay: float = 0.999  # EMA of the weights, updated every step; the saved teacher holds the EMA weights
    ema_warmup: bool = False  # decay min(ema_decay, (1 + n) / (10 + n)) at step n, for short runs (official: off)
    grad_clip: float = 5.0  # maximum global gradient norm
    alpha_planning_loss: float = 1.0  # weight of the ego loss (the neighbour loss has weight 1)
    augment: bool = True  # the state-perturbation augmentation
    augment_probability: float = 0.5  # chance that a sample is perturbed
    seed: int = 3407  # seeds initialisation, data order, noise, augmentation and dropout
    device: str = "cpu"  # torch device ("cpu", "cuda", "cuda:1", ...)
    num_threads: int = 0  # torch CPU threads (0: torch's default)
    max_steps: int = 0  # stop (resumably) after this many optimiser steps in all (0: no limit)
    max_minutes: float = 0.0  # stop (resumably) after this much wall time in this run (0: no limit)
    log_every: int = 10  # optimiser steps per point of the loss curve
    val_samples: int = 256  # validation steps scored each evaluation (ego ADE / FDE, loss); 0: none
    val_batch_size: int = 64  # batch of the validation sampling
    val_every: int = 1  # epochs between validations (the last epoch is always validated)
    val_every_steps: int = 0  # also validate every this many optimiser steps (0: only at epoch ends)
    export: str = "ema"  # weights written to teacher.pt: "ema" or "model" (the raw optimised weights)
    resume: bool = True  # continue from out_dir/last.pt when it exists
    save_every_steps: int = 500  # optimiser steps between last.pt writes (besides every epoch end and the stop)

    def __post_init__(self) -> None:
        if self.lr_schedule not in ("cosine", "constant"):
            raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}")
        if self.export not in ("ema", "model"):
            raise ValueError(f"export must be 'ema' or 'model', got {self.export!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.schedule_steps < 0 or not 0.0 <= self.ema_decay <= 1.0:
            raise ValueError(f"invalid TeacherTrainConfig: {self}")
