"""`rapid train-teacher`: DiffusionPlanner's own training objective on a feature cache.

The objective (official `loss.py` / `train_epoch.py`, method.md "Teacher"): with the joint trajectory of the ego and the
predicted neighbours in the normalised state space, x0 = [current states, normalised future] ([B, P, 1 + F, 4]; empty
neighbour slots and unobserved future steps set to 0),

    t ~ U[1e-3, 1],   ε ~ N(0, I),   x_t = [current, α_t x0_future + σ_t ε]             (VP-SDE, β 0.1 → 20)
    e[b, p, k] = Σ_{4 features} (D_θ(x_t, t, scene)[b, p, 1 + k] - x0[b, p, 1 + k])²   (x0 target)
    L = mean_{valid neighbour steps} e[:, 1:] + α_plan · mean e[:, 0]                     (α_plan = 1)

AdamW (lr 5e-4, the torch-default weight decay 0.01), linear warm-up from 0.1 × lr, then cosine decay (the official
script's scheduler, despite its name, keeps the rate constant after warm-up: `lr_schedule="constant"`), gradient
clipping at norm 5, an EMA of the weights with decay 0.999 (timm `ModelEma`: e ← d e + (1 - d) θ, every step), and the
state-perturbation augmentation (`augmentation.py`) on half the samples.

Normalisers: the defaults of the official args.json (state mean [10, 0, 0, 0], std [20, 20, 1, 1]; the observation
statistics of `ObservationNormalizer.default()`), not fitted to the data: the synthetic town has nuPlan's scales, and a
teacher trained with them can be swapped for the released one. With `init_checkpoint` the normalisers (and the model
size) come from that checkpoint instead.

Outputs in `out_dir`: `teacher.pt` (our checkpoint format, `Teacher.from_checkpoint` loads it; EMA weights by default,
with the model config, normalisers and metadata: command, seed, data, steps, losses), `last.pt` (everything needed to
continue: model, EMA, optimiser, scheduler, epoch / step, RNG states; written atomically at the end of every epoch and
when a step or time limit stops the run), `history.json` and `loss_curve.png`. A rerun with the same configuration
continues from `last.pt` and ends with the same weights and loss curve as a run that was never interrupted; a rerun
with another configuration is refused. The loop, snapshots, resume and data parallelism are `trainer.Trainer`'s.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE, VPSchedule, append_dims
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.figures import pyplot, save_figure
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
from rapid_planner.teacher import Teacher
from rapid_planner.training.augmentation import StatePerturbationConfig, perturb_state
from rapid_planner.training.feature_cache import FeatureCache, resolve_model_config
from rapid_planner.training.teacher_training_config import TeacherTrainConfig
from rapid_planner.training.trainer import Distributed, Stage, Trainer, ema_update

PathLike = Union[str, os.PathLike]
LAST_FILE = "last.pt"
TEACHER_FILE = "teacher.pt"
HISTORY_FILE = "history.json"
CURVE_FILE = "loss_curve.png"
TRAIN_KEYS = FEATURE_KEYS + ("ego_dynamics", "future", "future_valid")


# Fields that may differ when a run is continued from last.pt (everything else must match).
RESUMABLE_FIELDS = frozenset({"epochs", "device", "num_threads", "max_steps", "max_minutes", "log_every",
                              "val_samples", "val_batch_size", "val_every", "val_every_steps", "export",
                              "resume", "save_every_steps"})


# ---------------------------------------------------------------------------------------------------- the objective
def teacher_loss(model: DiffusionPlanner, inputs: Mapping[str, Tensor], future: Tensor, future_valid: Tensor,
                 state_normalizer: StateNormalizer, schedule: VPSchedule = DEFAULT_SCHEDULE,
                 t: Optional[Tensor] = None, noise: Optional[Tensor] = None, alpha_planning_loss: float = 1.0,
                 eps: float = 1e-3, generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
    """DiffusionPlanner's training loss (module docstring) on one batch.

    :param model: the network (train or eval mode).
    :param inputs: normalised features [B, ...].
    :param future: raw ego-frame futures [B, P, F, 4] (x, y, cos, sin), slot 0 the ego.
    :param future_valid: [B, P, F] observed steps.
    :param t: diffusion times [B] (drawn from U[eps, 1] when None); `noise`: ε [B, P, F, 4] (drawn when None).
    :return: {"loss", "ego_planning_loss", "neighbor_prediction_loss"} (scalars).
    """
    if model.config.diffusion_model_type != "x_start":
        raise NotImplementedError("only the x_start (x0-prediction) objective is implemented")
    current, empty_now = model.current_states(dict(inputs))  # [B, P, 4], [B, P-1]
    P = current.shape[1]
    future, future_valid = future[:, :P], future_valid[:, :P]
    B = future.shape[0]
    target = state_normalizer.normalize(future) * future_valid.unsqueeze(-1).to(future.dtype)
    x0 = torch.cat([current.unsqueeze(2), target], dim=2)
    if t is None:
        t = eps + (1.0 - eps) * torch.rand(B, device=future.device, dtype=future.dtype, generator=generator)
    if noise is None:
        noise = torch.randn(target.shape, device=future.device, dtype=future.dtype, generator=generator)
    alpha = append_dims(schedule.alpha(t), target.dim()).to(target.dtype)
    sigma = append_dims(schedule.sigma(t), target.dim()).to(target.dtype)
    x_t = torch.cat([x0[:, :, :1], alpha * target + sigma * noise], dim=2)
    prediction = model(dict(inputs), x_t, t)
    error = (prediction[:, :, 1:] - target).pow(2).sum(-1)  # [B, P, F]
    neighbor_valid = future_valid[:, 1:] & ~empty_now.unsqueeze(-1)
    neighbor_error = error[:, 1:][neighbor_valid]
    neighbor = neighbor_error.mean() if neighbor_error.numel() else error.new_zeros(())
    ego = error[:, 0].mean()
    return {"loss": neighbor + alpha_planning_loss * ego, "ego_planning_loss": ego,
            "neighbor_prediction_loss": neighbor}


def lr_factor(step: int, warmup_steps: int, total_steps: int, schedule: str = "cosine",
              start_factor: float = 0.1) -> float:
    """Learning-rate multiplier at optimiser step `step` (0-based): linear warm-up from `start_factor` to 1 over
    `warmup_steps`, then cosine decay to 0 at `total_steps` (or constant)."""
    if step < warmup_steps:
        return start_factor + (1.0 - start_factor) * step / max(warmup_steps, 1)
    if schedule == "constant":
        return 1.0
    progress = (step - warmup_steps) / max(total_steps - warmup_steps, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


# ---------------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model: DiffusionPlanner, cache: FeatureCache, observation_normalizer: ObservationNormalizer,
             state_normalizer: StateNormalizer, num_samples: int, batch_size: int = 64, seed: int = 0,
             device: Union[str, torch.device] = "cpu") -> Dict[str, float]:
    """Ego ADE / FDE (m) of the official 10-step sampling and the training loss (fixed t and ε) on `num_samples`
    steps spread evenly over `cache` (every log, not one log's first seconds); every draw comes from generators
    seeded with `seed` (the global RNG is untouched)."""
    was_training = model.training
    teacher = Teacher(model, observation_normalizer, state_normalizer, device)
    n = min(num_samples, len(cache))
    chosen = torch.linspace(0, len(cache) - 1, n).round().long() if n > 1 else torch.zeros(n, dtype=torch.long)
    gen = torch.Generator().manual_seed(seed)
    ade = fde = loss = 0.0
    for start in range(0, n, batch_size):
        idx = chosen[start:start + batch_size]
        batch = {k: v.to(teacher.device) for k, v in cache.batch(idx, TRAIN_KEYS).items()}
        inputs = teacher.normalize({k: batch[k] for k in FEATURE_KEYS})
        P = teacher.config.num_decoded_agents
        noise = teacher.noise(len(idx), gen)
        plan = teacher.sample(inputs, noise=noise)["prediction"][:, 0, :, :2]
        err = torch.linalg.vector_norm(plan - batch["future"][:, 0, :, :2], dim=-1)  # [B, F]
        ade += float(err.mean(-1).sum())
        fde += float(err[:, -1].sum())
        t = 1e-3 + (1 - 1e-3) * torch.rand(len(idx), generator=gen)
        eps = torch.randn((len(idx), P) + batch["future"].shape[2:], generator=gen)
        losses = teacher_loss(model, inputs, batch["future"], batch["future_valid"], state_normalizer,
                              t=t.to(teacher.device), noise=eps.to(teacher.device))
        loss += float(losses["loss"]) * len(idx)
    model.train(was_training)
    return {"val_ade": ade / max(n, 1), "val_fde": fde / max(n, 1), "val_loss": loss / max(n, 1), "val_steps": n}


def plot_history(history: Mapping[str, List[Dict[str, Any]]], path: PathLike) -> Path:
    """Loss curve (train loss per logged step, val loss per evaluation), val ego ADE, and val loss against the
    training's wall time, as a PNG."""
    steps = history.get("steps", [])
    evals = history.get("evals", [])
    fig, axes = pyplot().subplots(1, 3, figsize=(16, 4))
    ax = axes[0]
    if steps:
        x = [s["step"] for s in steps]
        ax.plot(x, [s["loss"] for s in steps], label="train loss", lw=1)
        ax.plot(x, [s["ego_planning_loss"] for s in steps], label="train ego loss", lw=1, alpha=0.7)
        ax.plot(x, [s["neighbor_prediction_loss"] for s in steps], label="train neighbour loss", lw=1, alpha=0.7)
    if evals:
        ax.plot([e["step"] for e in evals], [e["val_loss"] for e in evals], "o-", label="val loss (EMA)")
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.legend()
    ax.grid(alpha=0.3)
    ax = axes[1]
    if evals:
        ax.plot([e["step"] for e in evals], [e["val_ade"] for e in evals], "o-", label="ego ADE")
        ax.plot([e["step"] for e in evals], [e["val_fde"] for e in evals], "s--", label="ego FDE (8 s)")
        ax.legend()
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("m (10-step sampling, EMA weights)")
    ax.grid(alpha=0.3)
    ax = axes[2]
    timed = [e for e in evals if "hours" in e]
    if timed:
        ax.plot([e["hours"] for e in timed], [e["val_loss"] for e in timed], "o-", label="val loss (EMA)")
        ax.set_yscale("log")
        ax.legend()
    ax.set_xlabel("training wall time (h, every resumed run)")
    ax.set_ylabel("val loss")
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=110)


@dataclass
class TrainResult:
    """What a `train_teacher` call produced."""

    teacher_path: Optional[Path]  # teacher.pt (None when the run was interrupted before exporting)
    last_path: Path  # last.pt
    finished: bool  # every epoch ran
    global_step: int  # optimiser steps done in all
    history: Dict[str, List[Dict[str, Any]]] = field(default_factory=dict)  # loss curve and evaluations
    seconds: float = 0.0  # wall time of this call
    steps_per_s: float = 0.0  # optimiser steps per second in this call


# ---------------------------------------------------------------------------------------------------- training
def model_and_normalizers(config: TeacherTrainConfig
                          ) -> Tuple[DiffusionPlannerConfig, ObservationNormalizer, StateNormalizer, Optional[Teacher]]:
    """Model size and normalisers: from `init_checkpoint` (also returned, for its weights) or the official defaults."""
    init = Teacher.from_checkpoint(config.init_checkpoint) if config.init_checkpoint else None
    if init is not None:
        return init.config, init.observation_normalizer, init.state_normalizer, init
    model_config = resolve_model_config(config.model)
    return (model_config, ObservationNormalizer.default(), StateNormalizer.default(model_config.predicted_neighbor_num),
            None)


class TeacherStage(Stage):
    """DiffusionPlanner training as a `trainer.Stage`: epochs over a seeded permutation of the cache, AdamW with the
    warm-up / cosine schedule, gradient clipping, the EMA, validation of the EMA weights, epoch records."""

    name = "train-teacher"

    def __init__(self, config: TeacherTrainConfig, cache: FeatureCache, val_cache: Optional[FeatureCache],
                 model: DiffusionPlanner, observation_normalizer: ObservationNormalizer,
                 state_normalizer: StateNormalizer, out_dir: Path, device: torch.device, dist: Distributed,
                 t_start: float):
        self.config, self.cache, self.val_cache, self.out_dir = config, cache, val_cache, out_dir
        self.observation_normalizer, self.state_normalizer = observation_normalizer, state_normalizer
        self.device, self.dist, self.t_start = device, dist, t_start
        self.seconds_before = 0.0  # wall time of the runs before this one (from last.pt)
        self.model = model
        self.ema = copy.deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.n = len(cache)
        self.batch_size = min(config.batch_size, self.n)
        self.steps_per_epoch = self.n // self.batch_size
        self.total_steps = config.schedule_steps or config.epochs * self.steps_per_epoch
        warmup_steps = int(round(config.warmup_epochs * self.steps_per_epoch))
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                           weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, warmup_steps, self.total_steps, config.lr_schedule))
        self.augmentation = StatePerturbationConfig(probability=config.augment_probability)
        self.epoch = 0  # epochs done
        self.epoch_losses: List[Any] = []  # train losses of the current epoch's steps
        self.epochs: List[Dict[str, Any]] = []  # one record per epoch
        self.evals: List[Dict[str, Any]] = []  # validations
        self.step = 0  # global step of the batch in hand
        self._order: Tuple[int, Optional[Tensor]] = (-1, None)

    # -------------------------------------------------------------- one step
    def batch(self, step: int) -> Dict[str, Tensor]:
        epoch, k = divmod(step, self.steps_per_epoch)
        if self._order[0] != epoch:
            gen = torch.Generator().manual_seed(self.config.seed + 1000003 * epoch)
            self._order = (epoch, torch.randperm(self.n, generator=gen))
        idx = self.dist.share(self._order[1][k * self.batch_size:(k + 1) * self.batch_size])
        self.step = step
        batch = {key: v.to(self.device, non_blocking=True) for key, v in self.cache.batch(idx, TRAIN_KEYS).items()}
        return perturb_state(batch, self.augmentation) if self.config.augment else batch

    def train_step(self, batch: Mapping[str, Tensor]) -> Dict[str, Tensor]:
        config = self.config
        inputs = self.observation_normalizer.normalize({k: batch[k] for k in FEATURE_KEYS})
        losses = teacher_loss(self.model, inputs, batch["future"], batch["future_valid"], self.state_normalizer,
                              alpha_planning_loss=config.alpha_planning_loss)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.dist.average_gradients(self.model.parameters())
        nn.utils.clip_grad_norm_(self.model.parameters(), config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        decay = config.ema_decay
        if config.ema_warmup:
            decay = min(decay, (1.0 + self.step) / (10.0 + self.step))
        ema_update(self.ema, self.model, decay)
        losses = {k: v.detach() for k, v in losses.items()}
        self.epoch_losses.append(losses["loss"])
        return losses

    # -------------------------------------------------------------- the curve, validation, epochs
    def _step_in_epoch(self, step: int) -> int:
        return step - self.epoch * self.steps_per_epoch

    def log_due(self, step: int, log_every: int, total_steps: int) -> bool:
        k = self._step_in_epoch(step)  # every log_every steps of an epoch, and its last step
        return k % log_every == 0 or k == self.steps_per_epoch

    def log_fields(self, step: int) -> Dict[str, Any]:
        return {"epoch": self.epoch, "lr": self.optimizer.param_groups[0]["lr"]}

    def postfix(self, means: Mapping[str, float]) -> Dict[str, str]:
        return {"loss": f"{means['loss']:.4f}", "ego": f"{means['ego_planning_loss']:.4f}"}

    def validate(self, step: int, trainer: Trainer) -> Dict[str, Any]:
        """Score the EMA weights on the val cache; the result goes onto the curve."""
        config = self.config
        result = {"step": step, "epoch": self.epoch + self._step_in_epoch(step) / self.steps_per_epoch,
                  "hours": self.hours(),
                  **evaluate(self.ema, self.val_cache, self.observation_normalizer, self.state_normalizer,
                             config.val_samples, config.val_batch_size, seed=config.seed, device=self.device)}
        self.evals.append(result)
        trainer.log(f"step {step} (epoch {result['epoch']:.2f}): val loss {result['val_loss']:.4f}, "
                    f"val ego ADE {result['val_ade']:.2f} m, FDE {result['val_fde']:.2f} m")
        self.plot(trainer.points)
        return result

    def after_step(self, step: int, trainer: Trainer) -> None:
        config = self.config
        validating = self.val_cache is not None and self.dist.main
        k = self._step_in_epoch(step)
        if validating and config.val_every_steps and step % config.val_every_steps == 0 and k < self.steps_per_epoch:
            self.validate(step, trainer)
        if validating and step == self.total_steps and k < self.steps_per_epoch and (
                not self.evals or self.evals[-1]["step"] != step):  # a schedule that ends inside an epoch
            self.validate(step, trainer)
        if k < self.steps_per_epoch:
            return
        record: Dict[str, Any] = {"epoch": self.epoch + 1, "step": step,
                                  "train_loss": sum(float(x) for x in self.epoch_losses) / max(len(self.epoch_losses), 1),
                                  "seconds": time.perf_counter() - self.t_start}
        self.epoch_losses = []
        if validating and ((self.epoch + 1) % config.val_every == 0 or self.epoch + 1 == config.epochs):
            record.update({key: v for key, v in self.validate(step, trainer).items() if key.startswith("val_")})
        self.epochs.append(record)
        self.epoch += 1

    def snapshot_due(self, step: int) -> bool:
        return step == self.epoch * self.steps_per_epoch  # every epoch end

    # -------------------------------------------------------------- files
    def history(self, points: List[Dict[str, Any]]) -> Dict[str, Any]:
        return {"steps": points, "epochs": self.epochs, "evals": self.evals}

    def plot(self, points: List[Dict[str, Any]]) -> None:
        plot_history(self.history(points), self.out_dir / CURVE_FILE)

    def hours(self) -> float:
        """Wall time of the whole training so far, over every resumed run (hours)."""
        return (self.seconds_before + time.perf_counter() - self.t_start) / 3600.0

    def state_dict(self) -> Dict[str, Any]:
        return {"model_config": self.model.config.to_dict(), "train_steps": self.n, "seconds": 3600.0 * self.hours(),
                "model": self.model.state_dict(), "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "epoch": self.epoch, "epoch_losses": [float(x) for x in self.epoch_losses],
                "epochs": self.epochs, "evals": self.evals}

    def load_state_dict(self, state: Mapping[str, Any], source: str) -> None:
        if state["model_config"] != self.model.config.to_dict() or state["train_steps"] != self.n:
            raise RuntimeError(f"{source}: was written for another model size or cache")
        self.model.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch = int(state["epoch"])
        self.epoch_losses = list(state["epoch_losses"])
        self.epochs, self.evals = list(state["epochs"]), list(state["evals"])
        self.seconds_before = float(state.get("seconds", 0.0))  # snapshots before the clock was kept: 0

    def metadata(self, trainer: Trainer, command: Optional[str], from_init: bool) -> Dict[str, Any]:
        """What teacher.pt records of the run."""
        config, cache, val_cache = self.config, self.cache, self.val_cache
        points = trainer.points
        last_eval = self.evals[-1] if self.evals else {}
        manifest = cache.manifest
        return {
            "stage": "teacher", "command": command or "", "seed": config.seed,
            "finished": trainer.step >= self.total_steps, "train_config": dataclasses.asdict(config),
            "weights": config.export, "epochs_done": self.epoch, "global_step": trainer.step,
            "steps_per_epoch": self.steps_per_epoch,
            "data": {"cache": str(cache.path), "split": manifest["plan"].get("split"), "steps": self.n,
                     "data_root": manifest.get("data_root"), "counts": manifest.get("counts"),
                     "val_cache": str(val_cache.path) if val_cache is not None else None},
            "normalizers": f"from {config.init_checkpoint}" if from_init else "official args.json defaults",
            "final": {"train_loss": points[-1]["loss"] if points else None,
                      **{k: v for k, v in last_eval.items() if k.startswith("val_") or k == "step"}},
            "torch": torch.__version__,
        }


def train_teacher(config: TeacherTrainConfig, cache_dir: PathLike, out_dir: PathLike,
                  val_cache_dir: Optional[PathLike] = None, progress: bool = True,
                  command: Optional[str] = None) -> TrainResult:
    """Train (or continue training) a DiffusionPlanner teacher on a feature cache; see the module docstring."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    dist = Distributed.from_env(config.device)
    device = dist.device(config.device)
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    cache = FeatureCache(cache_dir)
    val_cache = FeatureCache(val_cache_dir) if val_cache_dir is not None and config.val_samples > 0 else None
    model_config, observation_normalizer, state_normalizer, init = model_and_normalizers(config)
    cache.check_compatible(model_config)
    if val_cache is not None:
        val_cache.check_compatible(model_config)

    torch.manual_seed(config.seed)
    model = DiffusionPlanner(model_config)
    if init is not None:
        model.load_state_dict(init.model.state_dict())
    model.to(device).train()
    stage = TeacherStage(config, cache, val_cache, model, observation_normalizer, state_normalizer, out_dir, device,
                         dist, t_start)
    if dist.world_size > 1:  # the same initial weights everywhere, each process its own noise from here on
        torch.manual_seed(dist.seed(config.seed))
    trainer = Trainer(stage, out_dir, total_steps=stage.total_steps, config=dataclasses.asdict(config),
                      resumable=RESUMABLE_FIELDS, snapshot_file=LAST_FILE, history_file=HISTORY_FILE,
                      log_every=config.log_every, save_every=config.save_every_steps, max_steps=config.max_steps,
                      max_minutes=config.max_minutes, progress=progress, device=device, dist=dist,
                      restart_hint="--no-resume to start over")
    if config.resume:
        trainer.resume()
    t_loop = time.perf_counter()
    finished = trainer.run(start_time=t_start)
    loop_s = time.perf_counter() - t_loop

    teacher_path = None
    if dist.main:
        exported = stage.ema if config.export == "ema" else model
        teacher = Teacher(copy.deepcopy(exported).cpu(), observation_normalizer, state_normalizer, "cpu",
                          metadata=stage.metadata(trainer, command, init is not None))
        teacher_path = teacher.save(out_dir / TEACHER_FILE)
    return TrainResult(teacher_path=teacher_path, last_path=trainer.snapshot_path, finished=finished,
                       global_step=trainer.step, history=stage.history(trainer.points),
                       seconds=time.perf_counter() - t_start,
                       steps_per_s=trainer.run_steps / loop_s if loop_s > 0 else 0.0)


__all__ = ["TeacherTrainConfig", "TrainResult", "TeacherStage", "train_teacher", "teacher_loss", "lr_factor",
           "evaluate", "plot_history"]
