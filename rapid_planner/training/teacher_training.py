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
continues from `last.pt` and ends with the same weights as a run that was never interrupted.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Union

import torch
from torch import Tensor, nn

from rapid_planner.atomic_io import atomic_torch_save, atomic_write_text
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE, VPSchedule, append_dims
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
from rapid_planner.training.augmentation import StatePerturbationConfig, perturb_state
from rapid_planner.training.feature_cache import FeatureCache, resolve_model_config
from rapid_planner.training.teacher_training_config import TeacherTrainConfig

PathLike = Union[str, os.PathLike]
LAST_FILE = "last.pt"
TEACHER_FILE = "teacher.pt"
HISTORY_FILE = "history.json"
CURVE_FILE = "loss_curve.png"
STATE_FORMAT = "rapid-teacher-training-state"
TRAIN_KEYS = FEATURE_KEYS + ("ego_dynamics", "future", "future_valid")


# Fields that may differ when a run is continued from last.pt (everything else must match).
RESUMABLE_FIELDS = frozenset({"epochs", "device", "num_threads", "max_steps", "max_minutes", "log_every",
                              "val_samples", "val_batch_size", "val_every", "val_every_steps", "export",
                              "resume"})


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


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """e ← decay · e + (1 - decay) · θ for every parameter and floating buffer (timm `ModelEma`)."""
    for e, p in zip(ema.state_dict().values(), model.state_dict().values()):
        if e.is_floating_point():
            e.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        else:
            e.copy_(p)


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
    from rapid_planner.teacher import Teacher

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
    """Loss curve (train loss per logged step, val loss per evaluation) and val ego ADE, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = history.get("steps", [])
    evals = history.get("evals", [])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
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
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------------- state files
def _rng_state(device: torch.device) -> Dict[str, Any]:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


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
def train_teacher(config: TeacherTrainConfig, cache_dir: PathLike, out_dir: PathLike,
                  val_cache_dir: Optional[PathLike] = None, progress: bool = True,
                  command: Optional[str] = None) -> TrainResult:
    """Train (or continue training) a DiffusionPlanner teacher on a feature cache; see the module docstring."""
    from tqdm import tqdm

    from rapid_planner.teacher import Teacher

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = torch.device(config.device)
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    cache = FeatureCache(cache_dir)
    val_cache = FeatureCache(val_cache_dir) if val_cache_dir is not None and config.val_samples > 0 else None

    # model size and normalisers
    init = Teacher.from_checkpoint(config.init_checkpoint) if config.init_checkpoint else None
    if init is not None:
        model_config = init.config
        observation_normalizer, state_normalizer = init.observation_normalizer, init.state_normalizer
    else:
        model_config = resolve_model_config(config.model)
        observation_normalizer = ObservationNormalizer.default()
        state_normalizer = StateNormalizer.default(model_config.predicted_neighbor_num)
    cache.check_compatible(model_config)
    if val_cache is not None:
        val_cache.check_compatible(model_config)

    torch.manual_seed(config.seed)
    model = DiffusionPlanner(model_config)
    if init is not None:
        model.load_state_dict(init.model.state_dict())
    model.to(device).train()
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)

    n = len(cache)
    batch_size = min(config.batch_size, n)
    steps_per_epoch = n // batch_size
    total_steps = config.epochs * steps_per_epoch
    warmup_steps = int(round(config.warmup_epochs * steps_per_epoch))
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, warmup_steps, total_steps, config.lr_schedule))
    augmentation = StatePerturbationConfig(probability=config.augment_probability)

    epoch, step_in_epoch, global_step = 0, 0, 0
    history: Dict[str, List[Dict[str, Any]]] = {"steps": [], "epochs": [], "evals": []}
    epoch_losses: List[float] = []  # train losses of the current epoch's logged steps
    last_path = out_dir / LAST_FILE
    if config.resume and last_path.is_file():
        state = torch.load(last_path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise RuntimeError(f"{last_path}: not a teacher-training state file")
        old = state["config"]
        changed = [k for k, v in dataclasses.asdict(config).items()
                   if k not in RESUMABLE_FIELDS and old.get(k) != v]
        if changed:
            raise RuntimeError(f"{last_path}: was written with another configuration ({', '.join(changed)} differ); "
                               f"use another --out, or --no-resume to start over")
        if state["model_config"] != model_config.to_dict() or state["train_steps"] != n:
            raise RuntimeError(f"{last_path}: was written for another model size or cache")
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        epoch, step_in_epoch, global_step = state["epoch"], state["step_in_epoch"], state["global_step"]
        history = json.loads(state["history"])
        epoch_losses = list(state["epoch_losses"])
        _set_rng_state(state["rng"], device)

    def save_state() -> None:
        atomic_torch_save({
            "format": STATE_FORMAT, "config": dataclasses.asdict(config), "model_config": model_config.to_dict(),
            "train_steps": n, "model": model.state_dict(), "ema": ema.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch,
            "step_in_epoch": step_in_epoch, "global_step": global_step, "rng": _rng_state(device),
            "history": json.dumps(history), "epoch_losses": list(epoch_losses),
        }, last_path)
        atomic_write_text(out_dir / HISTORY_FILE, json.dumps(history, indent=1))

    def flush() -> Dict[str, float]:
        """Move the losses of the steps since the last point onto the loss curve."""
        means = {k: float(torch.stack([p[k] for p in pending]).mean()) for k in pending[0]}
        epoch_losses.extend(float(p["loss"]) for p in pending)
        history["steps"].append({"step": global_step, "epoch": epoch, "lr": optimizer.param_groups[0]["lr"],
                                 **means})
        pending.clear()
        return means

    def validate() -> Dict[str, Any]:
        """Score the EMA weights on the val cache; the result goes onto the curve."""
        result = {"step": global_step, "epoch": epoch + step_in_epoch / steps_per_epoch,
                  **evaluate(ema, val_cache, observation_normalizer, state_normalizer, config.val_samples,
                             config.val_batch_size, seed=config.seed, device=device)}
        history.setdefault("evals", []).append(result)
        bar.write(f"step {global_step} (epoch {result['epoch']:.2f}): val loss {result['val_loss']:.4f}, "
                  f"val ego ADE {result['val_ade']:.2f} m, FDE {result['val_fde']:.2f} m")
        plot_history(history, out_dir / CURVE_FILE)
        return result

    bar = tqdm(total=total_steps, initial=global_step, unit="step", desc="train-teacher", disable=not progress,
               dynamic_ncols=True)
    run_steps = 0
    stopped = False
    pending: List[Dict[str, Tensor]] = []
    t_loop = time.perf_counter()
    try:
        while epoch < config.epochs and not stopped:
            order = torch.randperm(n, generator=torch.Generator().manual_seed(config.seed + 1000003 * epoch))
            while step_in_epoch < steps_per_epoch:
                if (config.max_steps and global_step >= config.max_steps) or \
                        (config.max_minutes and time.perf_counter() - t_start >= 60.0 * config.max_minutes):
                    stopped = True
                    break
                idx = order[step_in_epoch * batch_size:(step_in_epoch + 1) * batch_size]
                batch = {k: v.to(device, non_blocking=True) for k, v in cache.batch(idx, TRAIN_KEYS).items()}
                if config.augment:
                    batch = perturb_state(batch, augmentation)
                inputs = observation_normalizer.normalize({k: batch[k] for k in FEATURE_KEYS})
                losses = teacher_loss(model, inputs, batch["future"], batch["future_valid"], state_normalizer,
                                      alpha_planning_loss=config.alpha_planning_loss)
                optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optimizer.step()
                scheduler.step()
                decay = config.ema_decay
                if config.ema_warmup:
                    decay = min(decay, (1.0 + global_step) / (10.0 + global_step))
                ema_update(ema, model, decay)
                global_step += 1
                step_in_epoch += 1
                run_steps += 1
                pending.append({k: v.detach() for k, v in losses.items()})
                if len(pending) >= config.log_every or step_in_epoch == steps_per_epoch:
                    means = flush()
                    bar.set_postfix(loss=f"{means['loss']:.4f}", ego=f"{means['ego_planning_loss']:.4f}")
                bar.update(1)
                if val_cache is not None and config.val_every_steps and global_step % config.val_every_steps == 0 \
                        and step_in_epoch < steps_per_epoch:
                    validate()
            if step_in_epoch < steps_per_epoch:
                break
            record: Dict[str, Any] = {"epoch": epoch + 1, "step": global_step,
                                      "train_loss": sum(epoch_losses) / max(len(epoch_losses), 1),
                                      "seconds": time.perf_counter() - t_start}
            epoch_losses = []
            if val_cache is not None and ((epoch + 1) % config.val_every == 0 or epoch + 1 == config.epochs):
                record.update({k: v for k, v in validate().items() if k.startswith("val_")})
            history["epochs"].append(record)
            epoch += 1
            step_in_epoch = 0
            save_state()
            plot_history(history, out_dir / CURVE_FILE)
    except KeyboardInterrupt:
        if pending:
            flush()
        save_state()
        bar.close()
        raise
    bar.close()
    if pending:
        flush()
    if stopped or step_in_epoch:
        save_state()
    if history["steps"]:
        plot_history(history, out_dir / CURVE_FILE)
    loop_s = time.perf_counter() - t_loop
    finished = epoch >= config.epochs

    exported = ema if config.export == "ema" else model
    last_eval = history["evals"][-1] if history.get("evals") else {}
    manifest = cache.manifest
    metadata = {
        "stage": "teacher", "command": command or "", "seed": config.seed, "finished": finished,
        "train_config": dataclasses.asdict(config), "weights": config.export, "epochs_done": epoch,
        "global_step": global_step, "steps_per_epoch": steps_per_epoch,
        "data": {"cache": str(cache.path), "split": manifest["plan"].get("split"), "steps": n,
                 "data_root": manifest.get("data_root"), "counts": manifest.get("counts"),
                 "val_cache": str(val_cache.path) if val_cache is not None else None},
        "normalizers": "official args.json defaults" if init is None else f"from {config.init_checkpoint}",
        "final": {"train_loss": history["steps"][-1]["loss"] if history["steps"] else None,
                  **{k: v for k, v in last_eval.items() if k.startswith("val_") or k == "step"}},
        "torch": torch.__version__,
    }
    teacher = Teacher(copy.deepcopy(exported).cpu(), observation_normalizer, state_normalizer, "cpu",
                      metadata=metadata)
    teacher_path = teacher.save(out_dir / TEACHER_FILE)
    return TrainResult(teacher_path=teacher_path, last_path=last_path, finished=finished, global_step=global_step,
                       history=history, seconds=time.perf_counter() - t_start,
                       steps_per_s=run_steps / loop_s if loop_s > 0 else 0.0)


__all__ = ["TeacherTrainConfig", "TrainResult", "train_teacher", "teacher_loss", "ema_update", "lr_factor",
           "evaluate", "plot_history"]
