"""The shared training loop: the EMA's buffer policy, the loss curve, resume (exact, and refused when the
configuration changed), step limits, and two gloo processes taking the same steps as one with the same global batch
while only rank 0 writes."""
from __future__ import annotations

import copy
import json
import socket

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from rapid_planner.training.trainer import (
    ConfigurationChanged,
    Distributed,
    Stage,
    Trainer,
    changed_fields,
    columns,
    ema_update,
)

GLOBAL_BATCH = 8


class ToyStage(Stage):
    """Linear regression with SGD, dropout (global RNG) and an EMA: a stand-in for a stage."""

    name = "toy"

    def __init__(self, dist: Distributed = None):
        self.dist = dist or Distributed()
        torch.manual_seed(0)
        self.model = nn.Sequential(nn.Linear(3, 4), nn.Dropout(0.2), nn.Linear(4, 1))
        self.ema = copy.deepcopy(self.model).requires_grad_(False)
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(32, 3, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5]) + 0.1 * torch.randn(32, generator=g)
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=0.05)

    def batch(self, step):
        idx = torch.randperm(32, generator=torch.Generator().manual_seed(step))[:GLOBAL_BATCH]
        idx = self.dist.share(idx)
        return self.x[idx], self.y[idx]

    def train_step(self, batch):
        x, y = batch
        self.model.train()
        loss = (self.model(x).squeeze(-1) - y).pow(2).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.dist.average_gradients(self.model.parameters())
        self.optimizer.step()
        ema_update(self.ema, self.model, 0.9)
        return {"loss": loss.detach(), "loss_float": float(loss.detach())}

    def state_dict(self):
        return {"model": self.model.state_dict(), "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state, source):
        self.model.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])


def toy_trainer(out, steps=6, config=None, dist=None, no_dropout=False, **kwargs) -> Trainer:
    stage = ToyStage(dist)
    if no_dropout:  # each process draws its own dropout masks: compare processes without them
        stage.model[1].p = 0.0
    kwargs = {"log_every": 2, "save_every": 3, **kwargs}
    return Trainer(stage, out, total_steps=steps, config=config or {"lr": 0.05, "steps": steps},
                   resumable={"steps"}, history_file="history.json", progress=False, dist=dist, **kwargs)


# ---------------------------------------------------------------------------------------------------- pieces
def test_ema_averages_float_tensors_and_copies_integer_buffers():
    class WithBuffers(nn.Module):
        def __init__(self, value):
            super().__init__()
            self.w = nn.Parameter(torch.full((2,), value))
            self.register_buffer("mean", torch.full((2,), value))
            self.register_buffer("count", torch.tensor(int(value)))

    ema, model = WithBuffers(1.0), WithBuffers(3.0)
    ema_update(ema, model, 0.75)
    torch.testing.assert_close(ema.w.detach(), torch.full((2,), 0.75 * 1.0 + 0.25 * 3.0), rtol=0, atol=0)
    torch.testing.assert_close(ema.mean, torch.full((2,), 1.5), rtol=0, atol=0)
    assert ema.count.item() == 3 and model.w.detach().tolist() == [3.0, 3.0]
    ema_update(ema, model, 0.0)
    assert torch.equal(ema.w, model.w) and torch.equal(ema.mean, model.mean)


def test_changed_fields_name_every_difference_outside_the_resumable_ones():
    old, new = {"lr": 1.0, "grid": "logSNR", "steps": 10}, {"lr": 2.0, "grid": "uniform", "steps": 20, "w_q": 0.1}
    assert changed_fields(old, new, {"steps"}) == ["lr", "grid", "w_q"]
    assert changed_fields(old, old) == []


def test_columns_keep_the_first_appearance_order_and_the_steps():
    points = [{"step": 1, "init": 1.0, "loss": 2.0}, {"step": 2, "cd": 3.0, "loss": 4.0}]
    out = columns(points)
    assert list(out) == ["init", "loss", "cd"]
    assert out == {"init": [1.0, None], "loss": [2.0, 4.0], "cd": [None, 3.0]}  # aligned with the points


# ---------------------------------------------------------------------------------------------------- the loop
def test_the_curve_averages_the_steps_between_points(tmp_path):
    trainer = toy_trainer(tmp_path, steps=5)
    per_step = []
    step = trainer.stage.train_step
    trainer.stage.train_step = lambda batch: per_step.append(step(batch)) or per_step[-1]
    assert trainer.run()
    assert [p["step"] for p in trainer.points] == [2, 4, 5]
    assert trainer.points[0]["loss"] == float(torch.stack([per_step[0]["loss"], per_step[1]["loss"]]).mean())
    assert trainer.points[2]["loss_float"] == per_step[4]["loss_float"]
    history = json.loads((tmp_path / "history.json").read_text())
    assert history["steps"] == trainer.points
    assert torch.load(tmp_path / "last.pt", weights_only=True)["trainer"]["step"] == 5


def test_without_a_progress_bar_a_status_line_reports_where_the_run_stands(tmp_path, capsys):
    trainer = toy_trainer(tmp_path, steps=6, heartbeat_s=0.0)
    assert trainer.run()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("toy: step")]
    assert [ln.split()[2].rstrip(",") for ln in lines] == ["2/6", "4/6", "6/6"]
    assert "steps/s" in lines[1] and "loss=" in lines[1]
    quiet = toy_trainer(tmp_path / "quiet", steps=6, heartbeat_s=3600.0)
    assert quiet.run()
    assert len([ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("toy: step")]) == 1


def test_resume_mid_run_continues_the_curve_and_the_weights_exactly(tmp_path):
    straight = toy_trainer(tmp_path / "a", steps=7, log_every=3, save_every=0)
    straight.run()
    first = toy_trainer(tmp_path / "b", steps=7, log_every=3, save_every=0, max_steps=4)
    assert not first.run() and first.step == 4 and first.pending  # step 4's loss is not on the curve yet
    second = toy_trainer(tmp_path / "b", steps=7, log_every=3, save_every=0)
    assert second.resume() and second.step == 4
    assert second.run()
    assert second.points == straight.points  # the unlogged loss and the dropout RNG travelled in the snapshot
    for a, b in zip(straight.stage.state_dict()["ema"].values(), second.stage.state_dict()["ema"].values()):
        assert torch.equal(a, b)


def test_sigterm_writes_the_snapshot_and_the_run_resumes_exactly(tmp_path):
    """A process ended with SIGTERM (a session or scheduler stopping it) saves where it is, like Ctrl-C."""
    import os
    import signal

    straight = toy_trainer(tmp_path / "a", steps=7, log_every=3, save_every=0)
    straight.run()
    first = toy_trainer(tmp_path / "b", steps=7, log_every=3, save_every=0)
    step = first.stage.train_step

    def terminated_at_step_5(batch):
        out = step(batch)
        if first.step == 4:  # step 5 is computed: the run stops after it
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    first.stage.train_step = terminated_at_step_5
    with pytest.raises(KeyboardInterrupt):
        first.run()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is put back
    saved = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["trainer"]["step"]
    assert saved == 5
    second = toy_trainer(tmp_path / "b", steps=7, log_every=3, save_every=0)
    assert second.resume() and second.step == saved
    assert second.run()
    assert second.points == straight.points


def test_resume_refuses_another_configuration_naming_the_fields(tmp_path):
    toy_trainer(tmp_path, steps=2).run()
    with pytest.raises(ConfigurationChanged, match=r"\(lr, seed differ\)"):
        toy_trainer(tmp_path, config={"lr": 0.1, "steps": 2, "seed": 1}).resume()
    assert toy_trainer(tmp_path, steps=4, config={"lr": 0.05, "steps": 4}).resume()  # steps may grow


def test_a_nonfinite_loss_stops_the_run(tmp_path):
    trainer = toy_trainer(tmp_path, steps=4)
    trainer.stage.train_step = lambda batch: {"loss": torch.tensor(float("nan"))}
    with pytest.raises(FloatingPointError, match="non-finite loss at step 2"):
        trainer.run()


# ---------------------------------------------------------------------------------------------------- processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out: str) -> None:
    import os

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank)})
    torch.set_num_threads(1)
    dist = Distributed.from_env("cpu")
    assert (dist.rank, dist.world_size) == (rank, world)
    trainer = toy_trainer(f"{out}/rank{rank}", steps=6, dist=dist, no_dropout=True)  # one folder per rank: to see
    trainer.run()                                                                   # which ranks write
    torch.save(trainer.stage.model.state_dict(), f"{out}/weights{rank}.pt")
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_processes_take_the_steps_of_one_with_the_same_global_batch(tmp_path):
    one = toy_trainer(tmp_path / "one", steps=6, no_dropout=True)
    one.run()
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    assert not (tmp_path / "rank1").exists()  # only rank 0 writes
    two = json.loads((tmp_path / "rank0" / "history.json").read_text())["steps"]
    assert [p["step"] for p in two] == [p["step"] for p in one.points]
    for a, b in zip(one.points, two):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5) and b["loss_float"] == pytest.approx(a["loss_float"],
                                                                                                    rel=1e-5)
    for w in ("weights0.pt", "weights1.pt"):
        for k, v in torch.load(tmp_path / w, weights_only=True).items():
            torch.testing.assert_close(v, one.stage.model.state_dict()[k], rtol=1e-5, atol=1e-6)
