"""Teacher training: the loss by hand, EMA, schedule, learning on an overfit set, exact resume, the saved teacher."""
from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import DP_FIXTURES, OFFICIAL_FEATURES, require_path
from rapid_planner.checkpoint import load_checkpoint
from rapid_planner.data.scenarios import ScenarioFilter
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
from rapid_planner.teacher import Teacher
from rapid_planner.training.feature_cache import CacheConfig, FeatureCache, build_cache
from rapid_planner.training.teacher_training import TeacherTrainConfig, lr_factor, teacher_loss, train_teacher
from rapid_planner.training.trainer import ema_update

TINY = DiffusionPlannerConfig.tiny()


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    data = require_path(OFFICIAL_FEATURES / "data")
    tokens = [s.token for s in NuPlanDataset(data, data / "maps", split="mini").scenarios[:2]]
    out = tmp_path_factory.mktemp("teacher") / "cache"
    build_cache(data, data / "maps", "mini", out, CacheConfig(model_config="tiny", stride=10, workers=0),
                scenario_filter=ScenarioFilter(scenario_tokens=tokens), progress=False)
    return out


def _random_model(seed: int = 0) -> DiffusionPlanner:
    torch.manual_seed(seed)
    model = DiffusionPlanner(TINY)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.05)  # the default init makes the DiT output exactly 0
    return model.eval()


def _hand_batch(B: int = 2):
    g = torch.Generator().manual_seed(1)
    c = TINY
    raw = {
        "ego_current_state": torch.tensor([0.0, 0, 1, 0, 0, 0, 0, 0, 0, 0]).repeat(B, 1),
        "neighbor_agents_past": torch.zeros(B, c.agent_num, c.time_len, 11),
        "static_objects": torch.zeros(B, c.static_objects_num, 10),
        "lanes": torch.randn(B, c.lane_num, c.lane_len, 12, generator=g) * 10,
        "lanes_speed_limit": torch.full((B, c.lane_num, 1), 10.0),
        "lanes_has_speed_limit": torch.ones(B, c.lane_num, 1, dtype=torch.bool),
        "route_lanes": torch.randn(B, c.route_num, c.lane_len, 12, generator=g) * 10,
        "route_lanes_speed_limit": torch.full((B, c.route_num, 1), 10.0),
        "route_lanes_has_speed_limit": torch.ones(B, c.route_num, 1, dtype=torch.bool),
    }
    raw["neighbor_agents_past"][:, :2] = torch.randn(B, 2, c.time_len, 11, generator=g) * 5  # slots 0, 1 occupied
    P, F = c.num_decoded_agents, c.future_len
    future = torch.randn(B, P, F, 4, generator=g) * 10
    valid = torch.ones(B, P, F, dtype=torch.bool)
    valid[:, 1, 50:] = False  # neighbour 1 leaves after 5 s
    valid[:, 2, :] = False  # neighbour 2 occupied now, never observed later
    valid[:, 3, :] = False  # empty slot
    future = future * valid.unsqueeze(-1)
    return raw, future, valid


def test_loss_equals_hand_computation():
    model = _random_model()
    raw, future, valid = _hand_batch()
    obs, state = ObservationNormalizer.default(), StateNormalizer.default(TINY.predicted_neighbor_num)
    inputs = obs.normalize(raw)
    B, P, F = future.shape[:3]
    t = torch.tensor([0.3, 0.8])
    noise = torch.randn(B, P, F, 4, generator=torch.Generator().manual_seed(2))
    got = teacher_loss(model, inputs, future, valid, state, t=t, noise=noise)

    # by hand: x0 target, VP marginal with beta 0.1 -> 20, current states not noised, masks
    mean, std = torch.tensor([10.0, 0, 0, 0]), torch.tensor([20.0, 20, 1, 1])
    target = torch.where(valid.unsqueeze(-1), (future - mean) / std, torch.zeros(()))
    log_alpha = -0.25 * t ** 2 * (20.0 - 0.1) - 0.5 * t * 0.1
    alpha, sigma = torch.exp(log_alpha), torch.sqrt(1 - torch.exp(2 * log_alpha))
    current = torch.cat([inputs["ego_current_state"][:, None, :4], inputs["neighbor_agents_past"][:, :P - 1, -1, :4]], 1)
    x_t = torch.cat([current[:, :, None], alpha[:, None, None, None] * target + sigma[:, None, None, None] * noise], 2)
    with torch.no_grad():
        enc = model.encode(inputs)["encoding"]
        empty = (current[:, 1:] == 0).all(-1)
        pred = model.denoise(x_t, t, enc, inputs["route_lanes"], empty)[:, :, 1:]
    ego_sum, nb_sum, nb_count = 0.0, 0.0, 0
    for b in range(B):
        for k in range(F):
            ego_sum += float(((pred[b, 0, k] - target[b, 0, k]) ** 2).sum())
            for p in range(1, P):
                if valid[b, p, k]:
                    nb_sum += float(((pred[b, p, k] - target[b, p, k]) ** 2).sum())
                    nb_count += 1
    ego, neighbour = ego_sum / (B * F), nb_sum / nb_count
    assert nb_count == B * 50
    assert math.isclose(float(got["ego_planning_loss"]), ego, rel_tol=1e-5)
    assert math.isclose(float(got["neighbor_prediction_loss"]), neighbour, rel_tol=1e-5)
    assert math.isclose(float(got["loss"]), neighbour + ego, rel_tol=1e-5)
    weighted = teacher_loss(model, inputs, future, valid, state, t=t, noise=noise, alpha_planning_loss=2.5)
    assert math.isclose(float(weighted["loss"]), neighbour + 2.5 * ego, rel_tol=1e-5)


def test_ema_update_formula():
    torch.manual_seed(0)
    model, ema = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = {k: v.clone() for k, v in ema.state_dict().items()}
    ema_update(ema, model, 0.999)
    for k, v in ema.state_dict().items():
        torch.testing.assert_close(v, 0.999 * before[k] + 0.001 * model.state_dict()[k], rtol=0, atol=1e-7)
        assert not torch.equal(v, before[k])


def test_lr_schedule():
    assert lr_factor(0, 10, 100) == pytest.approx(0.1)
    assert lr_factor(5, 10, 100) == pytest.approx(0.55)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(55, 10, 100) == pytest.approx(0.5)
    assert lr_factor(100, 10, 100) == pytest.approx(0.0, abs=1e-12)
    assert lr_factor(70, 10, 100, "constant") == 1.0


@pytest.mark.slow
def test_loss_decreases_on_a_tiny_overfit_set(cache_dir):
    cache = FeatureCache(cache_dir)
    batch = cache.batch(range(4))
    config = DiffusionPlannerConfig(**{**TINY.to_dict(), "encoder_drop_path_rate": 0.0,
                                       "decoder_drop_path_rate": 0.0})
    torch.manual_seed(0)
    model = DiffusionPlanner(config).train()
    obs, state = ObservationNormalizer.default(), StateNormalizer.default(config.predicted_neighbor_num)
    inputs = obs.normalize({k: batch[k] for k in FEATURE_KEYS})
    g = torch.Generator().manual_seed(5)
    draws = [(1e-3 + (1 - 1e-3) * torch.rand(4, generator=g), torch.randn(batch["future"].shape, generator=g))
             for _ in range(4)]

    def held_out_loss() -> float:  # the same diffusion times and noise before and after training
        with torch.no_grad():
            return sum(float(teacher_loss(model, inputs, batch["future"], batch["future_valid"], state, t=t,
                                          noise=z)["loss"]) for t, z in draws) / len(draws)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        before = held_out_loss()
        optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
        for _ in range(200):
            loss = teacher_loss(model, inputs, batch["future"], batch["future_valid"], state)["loss"]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
        after = held_out_loss()
    finally:
        torch.set_num_threads(threads)
    assert after < 0.4 * before, (before, after)


def _config(**overrides) -> TeacherTrainConfig:
    base = dict(model="tiny", epochs=2, batch_size=16, warmup_epochs=0.5, log_every=1, val_samples=8,
                val_batch_size=8, seed=7, num_threads=1, val_every_steps=3, ema_warmup=True)
    return TeacherTrainConfig(**{**base, **overrides})


def _weights(path):
    state = torch.load(path, weights_only=True)
    return state["model"], state["ema"], state["optimizer"]


@pytest.mark.slow
def test_resume_is_bit_identical_and_the_teacher_loads_strictly(cache_dir, tmp_path):
    from rapid_planner.cli import main

    n = len(FeatureCache(cache_dir))
    assert n // 16 >= 2  # two steps per epoch: the interruption falls inside the second epoch
    straight, split = tmp_path / "straight", tmp_path / "split"
    rc = main(["train-teacher", "--cache", str(cache_dir), "--val-cache", str(cache_dir), "--out", str(straight),
               "--model", "tiny", "--epochs", "2", "--batch-size", "16", "--warmup-epochs", "0.5",
               "--log-every", "1", "--val-samples", "8", "--val-batch-size", "8", "--seed", "7",
               "--num-threads", "1", "--val-every-steps", "3", "--ema-warmup", "--no-progress"])
    assert rc == 0
    first = train_teacher(_config(max_steps=3), cache_dir, split, val_cache_dir=cache_dir, progress=False)
    assert not first.finished and first.global_step == 3
    second = train_teacher(_config(), cache_dir, split, val_cache_dir=cache_dir, progress=False)
    assert second.finished and second.global_step == 2 * (n // 16)

    (m1, e1, o1), (m2, e2, o2) = _weights(straight / "last.pt"), _weights(split / "last.pt")
    for a, b in ((m1, m2), (e1, e2)):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k
    assert o1["state"].keys() == o2["state"].keys()
    for k in o1["state"]:
        assert torch.equal(o1["state"][k]["exp_avg_sq"], o2["state"][k]["exp_avg_sq"])
    assert not all(torch.equal(m1[k], e1[k]) for k in m1)  # EMA and raw weights differ
    h1, h2 = (json.loads((folder / "history.json").read_text()) for folder in (straight, split))
    untimed = [[{k: v for k, v in e.items() if k != "hours"} for e in h["evals"]] for h in (h1, h2)]
    assert h1["steps"] == h2["steps"] and untimed[0] == untimed[1]  # the same curve
    # the wall-time clock runs on over the resume: the val loss per hour of training counts both runs
    hours = [e["hours"] for e in h2["evals"]]
    assert all(b > a for a, b in zip(hours, hours[1:])) and hours[0] > 0

    # the exported teacher: EMA weights, loads strictly, carries config, normalisers and metadata
    teacher = Teacher.from_checkpoint(straight / "teacher.pt")
    for k, v in teacher.model.state_dict().items():
        assert torch.equal(v, e1[k]), k
    assert teacher.config == TINY
    args = json.loads(require_path(DP_FIXTURES / "default" / "args.json").read_text())
    assert teacher.observation_normalizer == ObservationNormalizer.from_dict(args["observation_normalizer"])
    assert teacher.state_normalizer.to_dict()["mean"][:4] == args["state_normalizer"]["mean"][:4]
    ckpt = load_checkpoint(straight / "teacher.pt")
    meta = ckpt.metadata
    assert meta["seed"] == 7 and meta["finished"] and "train-teacher" in meta["command"]
    assert meta["data"]["steps"] == n and meta["data"]["split"] == "mini"
    assert meta["final"]["val_ade"] > 0
    history = json.loads((straight / "history.json").read_text())
    assert [e["epoch"] for e in history["epochs"]] == [1, 2] and (straight / "loss_curve.png").stat().st_size > 0
    assert [e["step"] for e in history["evals"]] == [2, 3, 4]  # epoch ends and every third step
    assert "--ema-warmup" in meta["command"] and "--val-every-steps 3" in meta["command"]
    plan = teacher.plan({k: v for k, v in FeatureCache(cache_dir).batch([0]).items() if k in FEATURE_KEYS})
    assert plan.shape == (1, TINY.future_len, 3) and torch.isfinite(plan).all()


def test_schedule_steps_end_the_run_and_its_schedule_inside_an_epoch(cache_dir, tmp_path):
    """schedule_steps shorter than an epoch: the run stops there, finished, the cosine LR at 0 on its last step,
    and the last step is validated."""
    n = len(FeatureCache(cache_dir))
    batch = max(1, n // 8)  # eight steps per epoch
    result = train_teacher(_config(epochs=1, batch_size=batch, schedule_steps=5, warmup_epochs=0.0,
                                   val_every_steps=0), cache_dir, tmp_path, val_cache_dir=cache_dir, progress=False)
    assert result.finished and result.global_step == 5
    lrs = [p["lr"] for p in result.history["steps"]]
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12) and lrs[0] > 0.0
    assert [e["step"] for e in result.history["evals"]] == [5] and result.history["epochs"] == []
    assert load_checkpoint(tmp_path / "teacher.pt").metadata["finished"]


def test_resume_with_another_configuration_is_refused(cache_dir, tmp_path):
    train_teacher(_config(epochs=1, max_steps=1, val_samples=0), cache_dir, tmp_path, progress=False)
    with pytest.raises(RuntimeError, match="learning_rate"):
        train_teacher(_config(epochs=1, val_samples=0, learning_rate=1e-3), cache_dir, tmp_path, progress=False)


def test_training_starts_from_an_official_checkpoint(cache_dir, tmp_path):
    fixture = require_path(DP_FIXTURES / "tiny")
    official = tmp_path / "official"
    official.mkdir()
    (official / "args.json").write_text((fixture / "args.json").read_text())
    weights = torch.load(fixture / "reference.pt", weights_only=True)["state_dict"]
    prefixed = {f"module.{k}": v for k, v in weights.items()}  # the released layout: DDP keys, EMA + raw
    torch.save({"ema_state_dict": prefixed, "model": prefixed}, official / "model.pth")

    result = train_teacher(_config(init_checkpoint=str(official), epochs=1, max_steps=1, ema_decay=1.0,
                                   ema_warmup=False, val_samples=0), cache_dir, tmp_path / "out", progress=False)
    teacher = Teacher.from_checkpoint(result.teacher_path)
    for k, v in teacher.model.state_dict().items():  # EMA with decay 1 keeps the initial (official) weights
        assert torch.equal(v, weights[k]), k
    args = json.loads((fixture / "args.json").read_text())
    assert teacher.state_normalizer.to_dict() == StateNormalizer.from_dict(args["state_normalizer"]).to_dict()
    assert str(official) in load_checkpoint(result.teacher_path).metadata["normalizers"]
