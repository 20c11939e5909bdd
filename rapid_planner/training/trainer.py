"""The training loop shared by the three stages (teacher, IQL critic, student), data-parallel under `torchrun`.

A stage (`Stage`) says what one optimiser step is (`batch(step)`, `train_step(batch)` -> losses) and what its state
is; `Trainer` owns everything around it:

- the loop over global steps, with resumable stops (a step limit, a time limit, Ctrl-C);
- the loss curve: the losses of the steps since the last point, averaged (over steps, then over processes), one
  point every `log_every` steps and wherever the stage asks (epoch ends); a non-finite mean stops the run;
- snapshots (every `save_every` steps, where the stage asks, and at the end): one atomic file holding the stage's
  state, the loss curve, the losses not yet on it and every process's RNG state, so that a resumed run continues
  the curve and the weights exactly as if never stopped;
- resume: from the snapshot in the output folder, refused with a message naming the configuration fields that
  differ (except those the stage declares safe to change: step counts, devices, cadences);
- the tqdm progress bar, the history JSON (atomic) and the loss plots (the stage draws them).

Data parallel (`Distributed`), started by `torchrun --nproc-per-node N --no-python rapid train-teacher ...` (likewise
`train-critic` and `distill`; `--batch-size` stays the global batch): every process builds the same model from the
same seed and takes a rank-strided share of each global batch (global batch / N), and the gradients are averaged over
the processes after each backward pass, before clipping and the optimiser step, as DDP does (an explicit all-reduce:
the stages call their networks through several methods, not one `forward` a DDP wrapper could hook). N processes so
take the steps of one process with the global batch, up to the noise the stages draw per process (`Distributed.seed`).
Backend NCCL on CUDA, gloo on CPU. Only rank 0 writes files and shows progress.

`ema_update` is the one exponential moving average of the stages (the teacher's EMA weights, the student's target
θ⁻, the critic's target heads φ⁻).
"""
from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from rapid_planner.atomic_io import atomic_torch_save, atomic_write_json

PathLike = Union[str, "os.PathLike[str]"]
SNAPSHOT_FORMAT = "rapid-training-state"


# ---------------------------------------------------------------------------------------------------- EMA
@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """e ← decay · e + (1 − decay) · θ for every parameter and floating-point buffer; integer and boolean buffers
    (counters, masks) are copied. `decay` 0 copies the model; 1 keeps the EMA."""
    e_float: List[Tensor] = []
    m_float: List[Tensor] = []
    pairs = list(zip(ema.parameters(), model.parameters())) + list(zip(ema.buffers(), model.buffers()))
    for e, m in pairs:
        if e.is_floating_point():
            e_float.append(e)
            m_float.append(m.detach())
        else:
            e.copy_(m)
    if e_float:
        torch._foreach_mul_(e_float, decay)
        torch._foreach_add_(e_float, m_float, alpha=1.0 - decay)


# ---------------------------------------------------------------------------------------------------- processes
@dataclass
class Distributed:
    """This process's place in a data-parallel run (one process: rank 0 of 1, every method a no-op)."""

    rank: int = 0  # this process
    world_size: int = 1  # processes in all
    local_rank: int = 0  # this process on its machine (its GPU index)

    @classmethod
    def from_env(cls, device: Union[str, torch.device] = "cpu") -> "Distributed":
        """The run `torchrun` started (WORLD_SIZE, RANK, LOCAL_RANK); initialises the process group once (NCCL for
        a CUDA device, gloo otherwise). Without those variables: one process."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        if not torch.distributed.is_initialized():
            backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend)
        return cls(rank, world, local)

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes files and shows progress."""
        return self.rank == 0

    def device(self, name: Union[str, torch.device]) -> torch.device:
        """`name` with a bare "cuda" mapped to this process's GPU."""
        device = torch.device(name)
        if device.type == "cuda" and device.index is None and self.world_size > 1:
            return torch.device("cuda", self.local_rank)
        return device

    def share(self, indices: Sequence[int]) -> Sequence[int]:
        """This process's rank-strided share of a global batch (every process gets the same count)."""
        if len(indices) % self.world_size:
            raise ValueError(f"a batch of {len(indices)} does not split over {self.world_size} processes")
        return indices[self.rank::self.world_size]

    def seed(self, seed: int) -> int:
        """A per-process seed for the noise of training (the seed itself in a one-process run)."""
        return seed + 7919 * self.rank

    @torch.no_grad()
    def average_gradients(self, parameters: Iterable[nn.Parameter]) -> None:
        """Replace every gradient by its mean over the processes (one all-reduce of the flattened gradients)."""
        if self.world_size == 1:
            return
        grads = [p.grad for p in parameters if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self.world_size
        offset = 0
        for g in grads:
            g.copy_(flat[offset:offset + g.numel()].view_as(g))
            offset += g.numel()

    def average(self, values: Mapping[str, float]) -> Dict[str, float]:
        """The mean over the processes of each value (every process holds the same keys)."""
        if self.world_size == 1:
            return dict(values)
        t = torch.tensor(list(values.values()), dtype=torch.float64)
        torch.distributed.all_reduce(t)
        return dict(zip(values, (t / self.world_size).tolist()))

    def gather(self, obj: Any) -> List[Any]:
        """`obj` of every process, by rank."""
        if self.world_size == 1:
            return [obj]
        out: List[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out


# ---------------------------------------------------------------------------------------------------- resume
class ConfigurationChanged(RuntimeError):
    """A snapshot in the output folder was written with another configuration."""


def changed_fields(old: Mapping[str, Any], new: Mapping[str, Any], resumable: Iterable[str] = ()) -> List[str]:
    """The fields of `new` (and of `old`) outside `resumable` whose values differ."""
    skip = set(resumable)
    names = list(new) + [k for k in old if k not in new]
    missing = object()
    return [k for k in names if k not in skip and old.get(k, missing) != new.get(k, missing)]


def rng_state(device: torch.device) -> Dict[str, Tensor]:
    """The global torch RNG state (and the device's, on CUDA)."""
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: Mapping[str, Tensor], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


# ---------------------------------------------------------------------------------------------------- the stage
class Stage:
    """What a training stage gives `Trainer`: override `batch`, `train_step`, `state_dict`, `load_state_dict`, and
    the other hooks where the stage needs them."""

    name = "training"  # the stage's name: snapshots are checked against it
    label = ""  # progress-bar label ("": the name)

    def batch(self, step: int) -> Any:
        """This process's share of the batch of global step `step` (0-based)."""
        raise NotImplementedError

    def train_step(self, batch: Any) -> Mapping[str, Any]:
        """One optimiser step; its losses (detached tensors or floats)."""
        raise NotImplementedError

    def state_dict(self) -> Dict[str, Any]:
        """Everything `load_state_dict` needs to continue (tensors, numbers, strings, lists, dicts)."""
        raise NotImplementedError

    def load_state_dict(self, state: Mapping[str, Any], source: str) -> None:
        raise NotImplementedError

    def log_due(self, step: int, log_every: int, total_steps: int) -> bool:
        """Whether a loss-curve point follows global step `step` (default: every `log_every` steps and the last)."""
        return step % log_every == 0 or step == total_steps

    def log_fields(self, step: int) -> Dict[str, Any]:
        """Fields of the loss-curve point after `step` besides "step" and the mean losses."""
        return {}

    def postfix(self, means: Mapping[str, float]) -> Dict[str, str]:
        """What the progress bar shows of a new loss-curve point."""
        return {k: f"{v:.4f}" for k, v in means.items() if k == "loss"}

    def after_step(self, step: int, trainer: "Trainer") -> None:
        """After global step `step` and its loss-curve point: evaluations, epoch bookkeeping."""

    def finish(self, trainer: "Trainer") -> None:
        """After the last step of a run (also of a stopped one), before the final snapshot and the plots."""

    def snapshot_due(self, step: int) -> bool:
        """A snapshot after `step` besides the every-`save_every` ones."""
        return False

    def history(self, points: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
        """The history JSON from the loss curve (None: no history file)."""
        return {"steps": points}

    def plot(self, points: List[Dict[str, Any]]) -> None:
        """Draw the loss curves (rank 0, at the end of a run)."""


def _mean(values: Sequence[Any]) -> float:
    """The mean of one loss over steps: tensors in float32 by torch, floats in float64 by numpy."""
    if isinstance(values[0], Tensor):
        return float(torch.stack(list(values)).float().mean())
    return float(np.mean(values))


def columns(points: Sequence[Mapping[str, Any]], skip: Sequence[str] = ("step",)) -> Dict[str, List[Any]]:
    """Loss-curve points as one list per field (fields in order of first appearance), each as long as `points` and
    aligned with it: None where a point lacks the field (e.g. the warm-start terms after the warm start)."""
    names: Dict[str, None] = {}
    for p in points:
        names.update((k, None) for k in p if k not in skip)
    return {k: [p.get(k) for p in points] for k in names}


# ---------------------------------------------------------------------------------------------------- the loop
HEARTBEAT_S = 60.0  # seconds between the status lines of a run without a progress bar


class Trainer:
    """Runs a `Stage` for `total_steps` global steps with the loss curve, snapshots, resume and progress."""

    def __init__(self, stage: Stage, out_dir: PathLike, *, total_steps: int, config: Mapping[str, Any],
                 resumable: Iterable[str] = (), snapshot_file: str = "last.pt", history_file: Optional[str] = None,
                 log_every: int = 10, save_every: int = 0, max_steps: int = 0, max_minutes: float = 0.0,
                 progress: bool = True, device: Union[str, torch.device] = "cpu",
                 dist: Optional[Distributed] = None, restart_hint: str = "start over",
                 heartbeat_s: float = HEARTBEAT_S):
        self.stage = stage
        self.out_dir = Path(out_dir)
        self.total_steps = int(total_steps)
        self.config = dict(config)
        self.resumable = frozenset(resumable)
        self.snapshot_path = self.out_dir / snapshot_file
        self.history_path = self.out_dir / history_file if history_file else None
        self.log_every, self.save_every = max(int(log_every), 1), int(save_every)
        self.max_steps, self.max_minutes = int(max_steps), float(max_minutes)
        self.progress = progress
        self.device = torch.device(device)
        self.dist = dist or Distributed()
        self.restart_hint = restart_hint
        self.heartbeat_s = float(heartbeat_s)  # without a progress bar: a plain status line at most this often
        self._last_beat, self._beat_step = 0.0, 0
        self.step = 0  # global optimiser steps done
        self.points: List[Dict[str, Any]] = []  # the loss curve
        self.pending: Dict[str, List[Any]] = {}  # losses of the steps since the last point
        self.run_steps = 0  # steps done by this call of `run`
        self.bar: Any = None
        self._saved_step = -1
        if self.dist.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)

    # -------------------------------------------------------------- snapshots
    def resume(self) -> bool:
        """Continue from the snapshot in the output folder, if there is one; True when it did."""
        path = self.snapshot_path
        if not path.is_file():
            return False
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != SNAPSHOT_FORMAT or \
                state.get("stage") != self.stage.name:
            raise ConfigurationChanged(f"{path}: not a {self.stage.name} training state; use another --out, or "
                                       f"{self.restart_hint}")
        changed = changed_fields(state["config"], self.config, self.resumable)
        if changed:
            raise ConfigurationChanged(f"{path}: was written with another configuration ({', '.join(changed)} "
                                       f"differ); use another --out, or {self.restart_hint}")
        self.stage.load_state_dict(state, str(path))
        loop = state["trainer"]
        self.step = int(loop["step"])
        self.points = json.loads(loop["points"])
        self.pending = {k: list(v) for k, v in loop["pending"].items()}
        rngs = loop["rng"]
        if self.dist.rank < len(rngs):
            set_rng_state(rngs[self.dist.rank], self.device)
        self._saved_step = self.step
        return True

    def save(self) -> None:
        """Write the snapshot and the history JSON (rank 0; every process must call it)."""
        rngs = self.dist.gather(rng_state(self.device))
        if self.dist.main:
            loop = {"step": self.step, "points": json.dumps(self.points), "pending": self.pending, "rng": rngs}
            atomic_torch_save({"format": SNAPSHOT_FORMAT, "stage": self.stage.name, "config": self.config,
                               **self.stage.state_dict(), "trainer": loop}, self.snapshot_path)
            self.write_history()
        self._saved_step = self.step

    def write_history(self) -> None:
        history = self.stage.history(self.points)
        if self.dist.main and self.history_path is not None and history is not None:
            atomic_write_json(self.history_path, history)

    # -------------------------------------------------------------- the loop
    def log(self, text: str) -> None:
        """A line above the progress bar (rank 0)."""
        if self.dist.main:
            (self.bar.write if self.bar is not None else print)(text)

    def _limit_reached(self, t0: float) -> bool:
        return bool((self.max_steps and self.step >= self.max_steps) or
                    (self.max_minutes and time.perf_counter() - t0 >= 60.0 * self.max_minutes))

    def _flush(self) -> None:
        means = self.dist.average({k: _mean(v) for k, v in self.pending.items()})
        if not all(math.isfinite(v) for v in means.values()):
            raise FloatingPointError(f"{self.stage.name}: non-finite loss at step {self.step}: {means}")
        self.points.append({"step": self.step, **self.stage.log_fields(self.step), **means})
        self.pending = {}
        if self.bar is not None:
            self.bar.set_postfix(self.stage.postfix(means))
        self._heartbeat(means)

    def _heartbeat(self, means: Mapping[str, float]) -> None:
        """With the progress bar off (`--no-progress`, background jobs), one line every `heartbeat_s` seconds:
        step, total, rate and the logged losses, so a log file shows where a long run stands."""
        if self.progress or not self.dist.main:
            return
        now = time.perf_counter()
        if self._last_beat and now - self._last_beat < self.heartbeat_s:
            return
        rate = ""
        if self._last_beat and self.run_steps:
            rate = f", {(self.step - self._beat_step) / (now - self._last_beat):.3g} steps/s"
        fields = " ".join(f"{k}={v}" for k, v in self.stage.postfix(means).items())
        print(f"{self.stage.label or self.stage.name}: step {self.step}/{self.total_steps}{rate} {fields}".rstrip(),
              flush=True)
        self._last_beat, self._beat_step = now, self.step

    def _stop_on_sigterm(self):
        """On SIGTERM (a session or job scheduler ending the process) finish the step in hand, write the snapshot
        and raise KeyboardInterrupt, as Ctrl-C does. Returns the previous handler (None off the main thread)."""
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            self._terminated = signum

        return signal.signal(signal.SIGTERM, handler)

    def run(self, start_time: Optional[float] = None) -> bool:
        """Train up to `total_steps` (or a limit); True when every step is done. A snapshot is written at the end
        (and on Ctrl-C, which is raised again); the stage's plots are drawn."""
        from tqdm import tqdm

        t0 = time.perf_counter() if start_time is None else start_time
        stage = self.stage
        self.bar = tqdm(total=self.total_steps, initial=min(self.step, self.total_steps),
                        desc=stage.label or stage.name, unit="step", disable=not (self.progress and self.dist.main),
                        dynamic_ncols=True)
        self._terminated = None
        previous = self._stop_on_sigterm()
        try:
            while self.step < self.total_steps and not self._limit_reached(t0):
                losses = stage.train_step(stage.batch(self.step))
                self.step += 1
                self.run_steps += 1
                for k, v in losses.items():
                    self.pending.setdefault(k, []).append(v)
                if stage.log_due(self.step, self.log_every, self.total_steps):
                    self._flush()
                self.bar.update(1)
                stage.after_step(self.step, self)
                if (self.save_every and self.step % self.save_every == 0) or stage.snapshot_due(self.step):
                    self.save()
                if self._terminated is not None:  # SIGTERM: stop after the step in hand, exactly resumable
                    raise KeyboardInterrupt(f"signal {self._terminated}")
        except KeyboardInterrupt:
            self.save()
            self.bar.close()
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        stage.finish(self)
        self.bar.close()
        self.bar = None
        if self._saved_step != self.step:
            self.save()
        if self.dist.main and self.points:
            stage.plot(self.points)
        return self.step >= self.total_steps


__all__ = ["ema_update", "Distributed", "ConfigurationChanged", "changed_fields", "rng_state", "set_rng_state",
           "Stage", "Trainer", "columns", "SNAPSHOT_FORMAT"]
