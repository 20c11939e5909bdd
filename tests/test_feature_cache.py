"""Feature cache: round trip against `build_features`, ego-frame targets against the log, resume, bad input."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.data.nuplan_db import NuPlanLogDB
from rapid_planner.data.scenarios import ScenarioFilter
from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS, FeatureConfig, build_features
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.training.feature_cache import (
    CacheConfig,
    CacheError,
    FeatureCache,
    build_cache,
    collate_samples,
    resolve_model_config,
)

SPLIT = "mini"
MODEL = DiffusionPlannerConfig.tiny()


def _data():
    data = require_path(OFFICIAL_FEATURES / "data")
    return data, data / "maps"


@pytest.fixture(scope="module")
def tokens():
    data, maps = _data()
    return [s.token for s in NuPlanDataset(data, maps, split=SPLIT).scenarios[:2]]


def _build(out, tokens, **overrides):
    data, maps = _data()
    cfg = CacheConfig(**{"model_config": "tiny", "stride": 10, "shard_steps": 8, "workers": 0, **overrides})
    return build_cache(data, maps, SPLIT, out, cfg, scenario_filter=ScenarioFilter(scenario_tokens=tokens),
                       progress=False)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory, tokens):
    out = tmp_path_factory.mktemp("cache") / "c"
    _build(out, tokens)
    return out


@pytest.fixture(scope="module")
def dataset():
    data, maps = _data()
    return NuPlanDataset(data, maps, split=SPLIT, config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))


def test_manifest_counts_and_shards(cache_dir):
    cache = FeatureCache(cache_dir)
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    counts = manifest["counts"]
    assert manifest["complete"]
    assert counts["scenarios"] == 2
    assert counts["steps"] == len(cache) == sum(s["steps"] for s in manifest["plan"]["shards"])
    assert counts["candidate_steps"] == (counts["steps"] + counts["skipped_no_future"] + counts["skipped_duplicate"]
                                         + counts["skipped_stride"])
    assert len(manifest["plan"]["shards"]) > 1 and all(s["steps"] <= 8 for s in manifest["plan"]["shards"])
    assert cache.model_config == MODEL
    # no step twice
    keys = [(cache.strings(i)["log_name"], cache.strings(i)["token"]) for i in range(len(cache))]
    assert len(set(keys)) == len(keys)


def test_the_stride_thins_log_time_whatever_the_scenarios_overlap(tmp_path):
    """stride n keeps every n-th 0.1 s bin of each log: overlapping scenarios cannot fill the skipped bins."""
    data, maps = _data()
    scenarios = NuPlanDataset(data, maps, split=SPLIT).scenarios
    log = scenarios[0].log_path
    same_log = [s.token for s in scenarios if s.log_path == log][:6]
    assert len(same_log) >= 2  # several scenarios of one log, overlapping in time
    _build(tmp_path / "one", same_log, stride=1)
    _build(tmp_path / "three", same_log, stride=3)
    every, third = FeatureCache(tmp_path / "one"), FeatureCache(tmp_path / "three")
    assert len(every) >= 9 and abs(len(third) - len(every) / 3) <= 2 + 0.05 * len(every)
    tokens_every = {every.strings(i)["token"] for i in range(len(every))}
    assert {third.strings(i)["token"] for i in range(len(third))} <= tokens_every  # a subset of the same steps


def test_cache_equals_build_features(cache_dir, dataset):
    cache = FeatureCache(cache_dir)
    cfg = FeatureConfig.from_model_config(MODEL)
    for i in (0, len(cache) // 2, len(cache) - 1):
        item = cache[i]
        scene = dataset.build_scene(item["scenario_token"], int(item["iteration"]))
        assert scene.token == item["token"]
        expected = build_features(scene, cfg)
        for key in FEATURE_KEYS:
            assert torch.equal(item[key], torch.from_numpy(expected[key])), key
        assert torch.equal(item["ego_pose"], torch.from_numpy(scene.ego.current))


def test_targets_are_the_log_future_in_the_ego_frame(cache_dir, tokens):
    cache = FeatureCache(cache_dir)
    data, _ = _data()
    checked_neighbours = 0
    for i in range(0, len(cache), 5):
        item, where = cache[i], cache.strings(i)
        db = NuPlanLogDB(data / "nuplan-v1.1" / "splits" / SPLIT / f"{where['log_name']}.db")
        frame = db.frame_of(where["token"])
        rows = frame + 2 * np.arange(1, 81)  # 20 Hz log: 0.1 ... 8.0 s
        x0, y0, h0 = db.ego.rear_axle[frame]
        pose = db.ego.rear_axle[rows]
        c, s = np.cos(h0), np.sin(h0)
        R = np.array([[c, s], [-s, c]])  # global -> ego frame
        xy = (pose[:, :2] - [x0, y0]) @ R.T
        fut = item["future"].double().numpy()
        np.testing.assert_allclose(fut[0, :, :2], xy, atol=1e-3)
        np.testing.assert_allclose(fut[0, :, 2], np.cos(pose[:, 2] - h0), atol=1e-5)
        np.testing.assert_allclose(fut[0, :, 3], np.sin(pose[:, 2] - h0), atol=1e-5)
        assert item["future_valid"][0].all()
        # neighbours: slot k follows the agent of neighbour slot k (0.1 s from its current position), zeros elsewhere
        valid = item["future_valid"][1:]
        assert torch.all(item["future"][1:][~valid] == 0)
        now = item["neighbor_agents_past"][: valid.shape[0], -1]
        for k in range(valid.shape[0]):
            occupied = bool(now[k].abs().sum() > 0)
            if not occupied:
                assert not valid[k].any()
                continue
            if valid[k, 0]:
                step = torch.linalg.vector_norm(item["future"][1 + k, 0, :2] - now[k, :2])
                speed = torch.linalg.vector_norm(now[k, 4:6])
                assert step <= 0.1 * speed + 0.5
                checked_neighbours += 1
    assert checked_neighbours > 0


def test_ego_dynamics_follow_the_official_definition(cache_dir, dataset):
    cache = FeatureCache(cache_dir)
    item = cache[len(cache) // 3]
    scene = dataset.build_scene(item["scenario_token"], int(item["iteration"]))
    vx, vy = scene.ego.velocity[-1]
    dt = (scene.ego.timestamps_us[-1] - scene.ego.timestamps_us[-2]) * 1e-6
    yaw_rate = (scene.ego.rear_axle[-1, 2] - scene.ego.rear_axle[-2, 2]) / dt
    dyn = item["ego_dynamics"].double().numpy()
    np.testing.assert_allclose(dyn[:2], [vx, vy], atol=1e-5)
    if abs(vx) >= 0.2:
        np.testing.assert_allclose(dyn[5], np.clip(yaw_rate, -0.95, 0.95), atol=1e-5)
        np.testing.assert_allclose(dyn[4], np.arctan(dyn[5] * 3.089 / abs(vx)), atol=1e-5)


def test_batch_getitem_and_collate_agree(cache_dir):
    cache = FeatureCache(cache_dir)
    idx = [len(cache) - 1, 0, 3, 3]
    batch = cache.batch(idx)
    collated = collate_samples([cache[i] for i in idx])
    for key, value in batch.items():
        assert torch.equal(value, collated[key]), key
    assert collated["token"] == [cache.strings(i)["token"] for i in idx]
    with pytest.raises(IndexError):
        cache.batch([len(cache)])


def test_rerun_skips_finished_shards_and_rebuilds_missing(tmp_path, cache_dir, tokens):
    out = tmp_path / "c"
    shutil.copytree(cache_dir, out)
    shards = sorted((out / "shards").glob("*.pt"))
    stamp = {p.name: p.stat().st_mtime_ns for p in shards}
    manifest = _build(out, tokens)
    assert manifest["steps_built_now"] == 0 and manifest["shards_skipped"] == len(shards)
    victim = shards[1]
    victim.unlink()
    manifest = _build(out, tokens)
    assert manifest["shards_skipped"] == len(shards) - 1
    assert manifest["steps_built_now"] == torch.load(victim, weights_only=True)["iteration"].numel()
    for p in shards:
        if p != victim:
            assert p.stat().st_mtime_ns == stamp[p.name]
    rebuilt, original = FeatureCache(out), FeatureCache(cache_dir)
    assert torch.equal(rebuilt.batch(range(len(rebuilt)))["lanes"], original.batch(range(len(original)))["lanes"])


def test_other_configuration_is_refused_unless_forced(tmp_path, cache_dir, tokens):
    out = tmp_path / "c"
    shutil.copytree(cache_dir, out)
    with pytest.raises(CacheError, match="another configuration"):
        _build(out, tokens, stride=7)
    data, maps = _data()
    manifest = build_cache(data, maps, SPLIT, out, CacheConfig(model_config="tiny", stride=7, shard_steps=8, workers=0),
                           scenario_filter=ScenarioFilter(scenario_tokens=tokens), progress=False, force=True)
    assert manifest["plan"]["cache_config"]["stride"] == 7
    assert len(FeatureCache(out)) == manifest["counts"]["steps"]


def test_parallel_build_via_cli_equals_sequential(tmp_path, cache_dir, tokens):
    from rapid_planner.cli import main

    data, maps = _data()
    out = tmp_path / "p"
    rc = main(["cache-features", "--data-root", str(data), "--maps-root", str(maps), "--split", SPLIT,
               "--out", str(out), "--model-config", "tiny", "--stride", "10", "--shard-steps", "8", "--workers", "2",
               "--no-progress", "--scenario-tokens", *tokens])
    assert rc == 0
    a, b = FeatureCache(out), FeatureCache(cache_dir)
    assert a.manifest["plan"] == b.manifest["plan"]
    ba, bb = a.batch(range(len(a))), b.batch(range(len(b)))
    for key in ba:
        assert torch.equal(ba[key], bb[key]), key


def test_bad_caches_name_the_file(tmp_path, cache_dir):
    with pytest.raises(CacheError, match="manifest.json"):
        FeatureCache(tmp_path)
    out = tmp_path / "c"
    shutil.copytree(cache_dir, out)
    shard = sorted((out / "shards").glob("*.pt"))[0]
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(CacheError, match=shard.name):
        FeatureCache(out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match="incomplete"):
        FeatureCache(out)


def test_compatibility_check_and_model_config_specs(cache_dir):
    cache = FeatureCache(cache_dir)
    cache.check_compatible(MODEL)
    fewer = DiffusionPlannerConfig(**{**MODEL.to_dict(), "predicted_neighbor_num": 2})
    cache.check_compatible(fewer)  # a prefix of the nearest neighbours
    with pytest.raises(CacheError, match="lane_num"):
        cache.check_compatible(DiffusionPlannerConfig.small())
    args = require_path(OFFICIAL_FEATURES.parent / "diffusion_planner" / "default" / "args.json")
    assert resolve_model_config(args) == DiffusionPlannerConfig.default()
    assert resolve_model_config(args.parent) == DiffusionPlannerConfig.default()
    with pytest.raises(ValueError, match="neither a preset"):
        resolve_model_config("huge")


def test_float16_storage_halves_the_shards_and_reads_back_float32(tmp_path, cache_dir, tokens):
    out = tmp_path / "half"
    _build(out, tokens, storage_dtype="float16")
    full, half = FeatureCache(cache_dir), FeatureCache(out)
    assert len(full) == len(half)
    a, b = full.batch(range(len(full))), half.batch(range(len(half)))
    for key, value in a.items():
        assert b[key].dtype == value.dtype and b[key].shape == value.shape, key
        if value.dtype == torch.float32:
            assert torch.allclose(b[key], value, rtol=1e-3, atol=1e-3), key
            assert torch.equal(b[key], value.half().float()), key
        else:
            assert torch.equal(b[key], value), key
    for key, value in half[0].items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == full[0][key].dtype, key
    stored = torch.load(next((out / "shards").glob("*.pt")), weights_only=True)
    assert stored["lanes"].dtype == torch.float16 and stored["ego_pose"].dtype == torch.float64
    size = lambda d: sum(p.stat().st_size for p in (d / "shards").glob("*.pt"))  # noqa: E731
    assert size(out) < 0.6 * size(cache_dir)
    with pytest.raises(ValueError):
        CacheConfig(storage_dtype="int8")
