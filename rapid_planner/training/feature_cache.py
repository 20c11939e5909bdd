"""`rapid cache-features`: DiffusionPlanner inputs and training targets of every planning step of a split, on disk.

Every later stage (teacher training, replay buffer, critic, distillation) reads this one cache through
`FeatureCache(DIR)`, a torch `Dataset`.

What one sample holds (per planning step; `P = 1 + predicted_neighbor_num`, `F = future_len`):

| key | shape | dtype | what |
|---|---|---|---|
| the nine `FEATURE_KEYS` | as `build_features` | float32 / bool | raw inputs, byte-identical to `build_features(scene)` |
| `ego_dynamics` | [6] | float32 | vx, vy, ax, ay (rear axle, body frame), steering angle, yaw rate (official training state) |
| `future` | [P, F, 4] | float32 | x, y, cos, sin in the ego frame: slot 0 the expert ego (rear axle), then the first `P - 1` neighbour slots of `neighbor_agents_past` (box centres); 0 where not observed |
| `future_valid` | [P, F] | bool | observed steps (the ego: always True) |
| `ego_pose` | [3] | float64 | current rear-axle x, y, heading (global), to map plans back to the map |
| `iteration`, `timestamp_us` | [] | int64 | scenario iteration and time of the step |
| `scenario_token`, `token`, `log_name`, `scenario_type` | str | | where the step comes from |

The targets follow the official training data (DiffusionPlanner `data_process`): the ego future is the expert rear-axle
trajectory at 0.1 … 8.0 s relative to the current pose; neighbour futures are the observed box-centre poses of the
same agents as the neighbour slots (nearest first), zero where an agent is not observed. The official ego current state
of training (`calculate_additional_ego_states`: yaw rate from the last two poses, steering from the bicycle model, both
0 below 0.2 m/s) is kept apart in `ego_dynamics`, so that the nine inputs stay exactly what the planner sees at
inference (where `ego_current_state` is the constant [0, 0, 1, 0, …]); the model reads only its first four entries.

Which steps: the 10 Hz iterations of every listed scenario whose full ego future lies inside the log. Scenarios
overlap (the devkit lists one per tagged frame), so steps of one log that fall into the same `dedupe_interval_s`
time bin are one step (the first scenario in token order keeps it), and `stride` keeps every stride-th time bin of
the log (bin index divisible by it): a stride over log time, which overlapping scenarios cannot undo. With
`dedupe_interval_s = 0` (every repeat kept) the stride runs over each scenario's own iterations.

On disk: `DIR/manifest.json` (config, plan, counts) and shards `DIR/shards/<log>.<k>.pt` of at most `shard_steps`
steps of one log, each a `torch.save` dict of stacked tensors and string lists (loadable with `weights_only=True`),
written atomically. Shards are built in parallel processes (`workers`); a rerun with the same configuration skips the
shards that exist, so an interrupted build resumes where it stopped. With `storage_dtype = float16` the float32
tensors are stored as float16 (half the bytes; about three significant digits, so positions some 100 m from the ego
round to a few centimetres) and read back as float32: every reader sees the dtypes of the table above.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from rapid_planner.atomic_io import atomic_torch_save, atomic_write_json
from rapid_planner.checkpoint import load_checkpoint
from rapid_planner.data.nuplan_db import NuPlanLogDB
from rapid_planner.data.nuplan_map import load_map
from rapid_planner.data.scenarios import DATABASE_ROW_INTERVAL_S, sample_indices_with_time_horizon, scenario_rows
from rapid_planner.data.scene import AgentType, Scene
from rapid_planner.data.scene_builder import NuPlanDataset, ScenarioSceneBuilder, SceneBuilderConfig
from rapid_planner.features.diffusion_planner_features import (
    FEATURE_KEYS,
    FeatureConfig,
    build_features,
    read_model_config_file,
    select_agents,
)
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM, ego_dynamics
from rapid_planner.geometry.frames import global_to_ego_cos_sin, points_to_ego_frame
from rapid_planner.models.diffusion_planner.checkpoint_io import config_from_args
from rapid_planner.models.diffusion_planner.config import PRESETS, STATE_DIM, DiffusionPlannerConfig
from rapid_planner.sharded_job import pending, remove_partial_writes, run_shards
from rapid_planner.timing import PLAN_DT_S
from rapid_planner.training.feature_cache_config import CacheConfig

PathLike = Union[str, os.PathLike]

CACHE_FORMAT = "rapid-feature-cache"
SHARD_FORMAT = "rapid-feature-shard"
CACHE_VERSION = 1
MANIFEST_FILE = "manifest.json"
SHARD_DIR = "shards"
TENSOR_KEYS = FEATURE_KEYS + ("ego_dynamics", "future", "future_valid", "ego_pose", "iteration", "timestamp_us")
STRING_KEYS = ("scenario_token", "token", "log_name", "scenario_type")


class CacheError(RuntimeError):
    """A feature cache (manifest or shard) is missing, incomplete, corrupt or built for another configuration."""


# ---------------------------------------------------------------------------------------------------- config


def resolve_model_config(spec: Union[str, PathLike, DiffusionPlannerConfig, Mapping[str, Any]]
                         ) -> DiffusionPlannerConfig:
    """A model config from a preset name, an official args.json (or a checkpoint folder holding one), or a dict."""
    if isinstance(spec, DiffusionPlannerConfig):
        return spec
    if isinstance(spec, Mapping):
        return DiffusionPlannerConfig.from_dict(dict(spec))
    name = str(spec)
    if name in PRESETS:
        return PRESETS[name]()
    path = Path(name)
    if path.is_dir():
        path = path / "args.json"
    if not path.is_file():
        raise ValueError(f"model config {name!r} is neither a preset ({', '.join(PRESETS)}) nor an args.json file "
                         f"or a checkpoint folder with one")
    if path.suffix == ".json":
        return config_from_args(read_model_config_file(path), str(path))
    return DiffusionPlannerConfig.from_dict(load_checkpoint(path).config)


def feature_config_of(model_config: DiffusionPlannerConfig) -> FeatureConfig:
    """The feature sizes a model reads."""
    return FeatureConfig.from_model_config(model_config)


# ---------------------------------------------------------------------------------------------------- one sample
def neighbor_slot_agents(scene: Scene, cfg: FeatureConfig) -> np.ndarray:
    """Rows of `scene.agents` in the neighbour slots of `build_features`, nearest first (same selection rule)."""
    agents = scene.agents
    if len(agents) == 0:
        return np.zeros(0, np.int64)
    types = np.asarray(agents.types, dtype=np.int64)
    valid_now = np.asarray(agents.valid, dtype=bool)[:, -1]
    present = np.flatnonzero(valid_now & np.isin(types, (AgentType.VEHICLE, AgentType.PEDESTRIAN,
                                                         AgentType.BICYCLE)))
    present = present[np.argsort(types[present], kind="stable")]
    xy = points_to_ego_frame(np.asarray(agents.pose, dtype=np.float64)[present, -1, :2], scene.ego.current)
    chosen = select_agents(np.linalg.norm(xy, axis=-1), types[present], cfg.agent_num, cfg.max_ped_bike)
    return present[chosen]


def future_targets(scene: Scene, features: Mapping[str, np.ndarray], cfg: FeatureConfig,
                   predicted_neighbor_num: int, future_len: int) -> Tuple[np.ndarray, np.ndarray]:
    """(future [P, F, 4] x, y, cos, sin in the ego frame, valid [P, F]) of the ego and the first neighbour slots.

    Raises ValueError when the scene lacks a full expert future or the slot agents disagree with `features`.
    """
    name = scene.token or scene.log_name
    anchor = np.asarray(scene.ego.current, dtype=np.float64)
    P = 1 + predicted_neighbor_num
    future = np.zeros((P, future_len, STATE_DIM), np.float64)
    valid = np.zeros((P, future_len), bool)
    ego_future = scene.ego_future
    if ego_future is None or len(ego_future.rear_axle) < future_len:
        got = 0 if ego_future is None else len(ego_future.rear_axle)
        raise ValueError(f"scene {name!r}: expert ego future has {got} of {future_len} steps")
    future[0] = global_to_ego_cos_sin(np.asarray(ego_future.rear_axle[:future_len], np.float64), anchor)
    valid[0] = True

    rows = neighbor_slot_agents(scene, cfg)[:predicted_neighbor_num]
    slots = features["neighbor_agents_past"]
    expected = int((np.abs(slots[:predicted_neighbor_num, -1]).sum(-1) > 0).sum())
    if len(rows) != expected:
        raise ValueError(f"scene {name!r}: {len(rows)} neighbour targets but {expected} occupied neighbour slots")
    if len(rows):
        now = points_to_ego_frame(np.asarray(scene.agents.pose, np.float64)[rows, -1, :2], anchor)
        if not np.allclose(now, slots[: len(rows), -1, :2], atol=1e-3):
            raise ValueError(f"scene {name!r}: neighbour targets are not the agents of the neighbour slots")
        agents_future = scene.agents_future
        if agents_future is None:
            raise ValueError(f"scene {name!r}: no agent futures (build scenes with future_samples > 0)")
        pose = np.asarray(agents_future.pose, np.float64)[rows, :future_len]
        seen = np.asarray(agents_future.valid, bool)[rows, :future_len]
        n = pose.shape[1]
        future[1:1 + len(rows), :n] = np.where(seen[..., None], global_to_ego_cos_sin(pose, anchor), 0.0)
        valid[1:1 + len(rows), :n] = seen
    if not np.all(np.isfinite(future)):
        raise ValueError(f"scene {name!r}: non-finite future trajectory")
    return future.astype(np.float32), valid


def make_sample(scene: Scene, cfg: FeatureConfig, predicted_neighbor_num: int, future_len: int) -> Dict[str, Any]:
    """Everything the cache stores for one planning step (numpy arrays and strings)."""
    sample: Dict[str, Any] = dict(build_features(scene, cfg))
    sample["future"], sample["future_valid"] = future_targets(scene, sample, cfg, predicted_neighbor_num, future_len)
    sample["ego_dynamics"] = ego_dynamics(scene)
    sample["ego_pose"] = np.asarray(scene.ego.current, dtype=np.float64).copy()
    sample["iteration"] = np.int64(scene.iteration)
    sample["timestamp_us"] = np.int64(scene.timestamp_us)
    sample["scenario_token"], sample["token"] = scene.scenario_token, scene.token
    sample["log_name"], sample["scenario_type"] = scene.log_name, scene.scenario_type
    return sample


def stack_samples(samples: Sequence[Mapping[str, Any]], storage_dtype: str = "float32") -> Dict[str, Any]:
    """Samples (numpy) -> one shard payload: stacked tensors (float32 ones as `storage_dtype`) and string lists."""
    out: Dict[str, Any] = {}
    for key in TENSOR_KEYS:
        out[key] = torch.from_numpy(np.ascontiguousarray(np.stack([np.asarray(s[key]) for s in samples])))
        if out[key].dtype == torch.float32 and storage_dtype != "float32":
            out[key] = out[key].to(getattr(torch, storage_dtype))
    for key in STRING_KEYS:
        out[key] = [str(s[key]) for s in samples]
    return out


# ---------------------------------------------------------------------------------------------------- the plan
@dataclass
class ShardTask:
    """One shard: some steps of one log, grouped by scenario."""

    name: str  # file stem, "<log>.<k>"
    log_path: str  # the log DB
    maps_root: str  # NUPLAN_MAPS_ROOT
    items: List[Tuple[Any, List[int]]]  # (ScenarioRef, iterations) in order
    model_config: Dict[str, Any]  # DiffusionPlannerConfig.to_dict()
    storage_dtype: str = "float32"  # on-disk dtype of the float32 tensors (CacheConfig.storage_dtype)

    @property
    def num_steps(self) -> int:
        return sum(len(its) for _, its in self.items)


def plan_shards(dataset: Any, config: CacheConfig, model_config: DiffusionPlannerConfig,
                maps_root: PathLike) -> Tuple[List[ShardTask], Dict[str, int]]:
    """Which steps go into which shard (deterministic), and the counts of the selection."""
    horizon = model_config.future_len * PLAN_DT_S
    last_offset = max(sample_indices_with_time_horizon(model_config.future_len, horizon, DATABASE_ROW_INTERVAL_S))
    bin_us = config.dedupe_interval_s * 1e6
    counts = {"scenarios": len(dataset.scenarios), "candidate_steps": 0, "skipped_no_future": 0,
              "skipped_duplicate": 0, "skipped_stride": 0, "steps": 0}
    step = 1 if bin_us > 0 else config.stride  # with time bins the stride runs over the log's bins (module doc)
    per_log: Dict[str, List[Tuple[Any, List[int]]]] = {}
    seen: Dict[str, set] = {}
    for ref in dataset.scenarios:
        db = dataset.db(ref)
        rows, _ = scenario_rows(db, ref)
        keep: List[int] = []
        bins = seen.setdefault(ref.log_path, set())
        for i in range(0, len(rows), step):
            counts["candidate_steps"] += 1
            if rows[i] + last_offset >= db.num_frames:
                counts["skipped_no_future"] += 1
                continue
            if bin_us > 0:
                # a quarter bin of slack keeps 20 Hz frames with timestamp jitter in their 10 Hz bin
                key = int((int(db.timestamps_us[rows[i]]) + 0.25 * bin_us) // bin_us)
                if key % config.stride:
                    counts["skipped_stride"] += 1
                    continue
                if key in bins:
                    counts["skipped_duplicate"] += 1
                    continue
                bins.add(key)
            keep.append(i)
        if keep:
            per_log.setdefault(ref.log_path, []).append((ref, keep))
    tasks: List[ShardTask] = []
    for log_path in sorted(per_log):
        log_name = Path(log_path).stem
        chunk: List[Tuple[Any, List[int]]] = []
        size = k = 0
        for ref, its in per_log[log_path]:
            while its:
                take = its[: config.shard_steps - size]
                its = its[len(take):]
                chunk.append((ref, take))
                size += len(take)
                if size == config.shard_steps:
                    tasks.append(ShardTask(f"{log_name}.{k:03d}", log_path, str(maps_root), chunk,
                                           model_config.to_dict(), config.storage_dtype))
                    chunk, size, k = [], 0, k + 1
        if chunk:
            tasks.append(ShardTask(f"{log_name}.{k:03d}", log_path, str(maps_root), chunk, model_config.to_dict(),
                                   config.storage_dtype))
    counts["steps"] = sum(t.num_steps for t in tasks)
    return tasks, counts


# ---------------------------------------------------------------------------------------------------- building
def _worker_init() -> None:
    torch.set_num_threads(1)


def _build_shard_task(task: ShardTask, shard_dir: Path) -> Dict[str, Any]:
    return build_shard(task, shard_dir / f"{task.name}.pt")


def build_shard(task: ShardTask, out_path: PathLike) -> Dict[str, Any]:
    """Build one shard file (in any process): scenes from the log, features, targets; written atomically."""
    start = time.perf_counter()
    model_config = DiffusionPlannerConfig.from_dict(task.model_config)
    cfg = feature_config_of(model_config)
    builder_config = SceneBuilderConfig(future_horizon_s=model_config.future_len * PLAN_DT_S,
                                        future_samples=model_config.future_len)
    db = NuPlanLogDB(task.log_path)
    vector_map = load_map(task.maps_root, db.map_name)
    samples = []
    for ref, iterations in task.items:
        builder = ScenarioSceneBuilder(db, ref, vector_map, builder_config, iterations)
        for i in iterations:
            try:
                samples.append(make_sample(builder.build(i), cfg, model_config.predicted_neighbor_num,
                                           model_config.future_len))
            except ValueError as e:
                raise CacheError(f"{task.log_path}: scenario {ref.token} iteration {i}: {e}") from e
    payload = {"format": SHARD_FORMAT, "format_version": CACHE_VERSION, "name": task.name, **stack_samples(samples, task.storage_dtype)}
    atomic_torch_save(payload, out_path)
    db.close()
    return {"name": task.name, "steps": len(samples), "seconds": time.perf_counter() - start}


def _plan_record(config: CacheConfig, model_config: DiffusionPlannerConfig, split: Optional[str],
                 tasks: Sequence[ShardTask]) -> Dict[str, Any]:
    """What must match for a rerun to resume an existing cache."""
    plan = dataclasses.asdict(config)
    plan.pop("workers")
    return {"cache_config": plan, "model_config": model_config.to_dict(),
            "feature_config": dataclasses.asdict(feature_config_of(model_config)), "split": split,
            "shards": [{"name": t.name, "log_name": Path(t.log_path).stem, "steps": t.num_steps} for t in tasks]}


def build_cache(data_root: PathLike, maps_root: PathLike, split: Optional[str], out_dir: PathLike,
                config: Optional[CacheConfig] = None, scenario_filter: Any = None, progress: bool = True,
                force: bool = False, command: Optional[str] = None) -> Dict[str, Any]:
    """Build (or finish) the cache of a split in `out_dir`; returns the manifest.

    A rerun with the same configuration skips finished shards. A different configuration is an error unless `force`,
    which deletes the existing shards first.
    """
    config = config or CacheConfig()
    model_config = resolve_model_config(config.model_config)
    out_dir = Path(out_dir)
    shard_dir = out_dir / SHARD_DIR
    t0 = time.perf_counter()
    dataset = NuPlanDataset(data_root, maps_root, split=split, scenario_filter=scenario_filter)
    tasks, counts = plan_shards(dataset, config, model_config, maps_root)
    if not tasks:
        raise CacheError(f"{data_root}: split {split!r} has no planning step with a full {model_config.future_len}-"
                         f"step future ({counts})")
    plan = _plan_record(config, model_config, split, tasks)
    manifest_path = out_dir / MANIFEST_FILE
    if manifest_path.is_file():
        old = _read_manifest(manifest_path)
        if old.get("plan") != plan:
            if not force:
                raise CacheError(f"{manifest_path}: the cache there was built with another configuration or data "
                                 f"(pass --force to rebuild it, or choose another --out)")
            for stale in shard_dir.glob("*.pt"):
                stale.unlink()
    elif shard_dir.is_dir() and any(shard_dir.glob("*.pt")) and not force:
        raise CacheError(f"{shard_dir}: shards without a manifest (pass --force to rebuild)")
    remove_partial_writes(shard_dir)
    manifest = {"format": CACHE_FORMAT, "format_version": CACHE_VERSION, "complete": False, "plan": plan,
                "counts": counts, "data_root": str(data_root), "maps_root": str(maps_root),
                "command": command or "", "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    atomic_write_json(manifest_path, manifest, sort_keys=True)

    todo = pending(tasks, lambda t: shard_dir / f"{t.name}.pt")
    done_steps = sum(t.num_steps for t in tasks) - sum(t.num_steps for t in todo)
    t_build = time.perf_counter()
    results = run_shards(partial(_build_shard_task, shard_dir=shard_dir), todo, config.workers,
                         initializer=_worker_init, progress=progress, desc="cache-features", unit="step",
                         total=counts["steps"], initial=done_steps, advance=lambda r: r["steps"],
                         on_error=lambda t, e: CacheError(f"shard {t.name} failed: {e}"), dynamic_ncols=True)
    built = sum(r["steps"] for r in results)
    wall = time.perf_counter() - t_build
    manifest.update(complete=True, seconds_total=time.perf_counter() - t0, seconds_building=wall,
                    steps_built_now=built, steps_per_s=(built / wall) if built and wall > 0 else None,
                    shards_skipped=len(tasks) - len(todo))
    atomic_write_json(manifest_path, manifest, sort_keys=True)
    return manifest


def _read_manifest(path: Path) -> Dict[str, Any]:
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: cannot read the cache manifest ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != CACHE_FORMAT:
        raise CacheError(f"{path}: not a rapid-planner feature cache manifest")
    if manifest.get("format_version", 0) > CACHE_VERSION:
        raise CacheError(f"{path}: cache format_version {manifest.get('format_version')} is newer than this "
                         f"rapid-planner reads ({CACHE_VERSION})")
    return manifest


# ---------------------------------------------------------------------------------------------------- reading
def collate_samples(samples: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """`FeatureCache` items -> one batch (tensors stacked on a new first axis, strings as lists)."""
    out: Dict[str, Any] = {}
    for key in samples[0]:
        v = samples[0][key]
        out[key] = torch.stack([s[key] for s in samples]) if isinstance(v, torch.Tensor) else [s[key] for s in samples]
    return out


class FeatureCache(Dataset):
    """The cached steps of one split (`rapid cache-features` output) as a torch `Dataset`.

    Shards are memory-mapped, so opening is fast and only what is read is paged in. `cache[i]` is one sample dict
    (the keys of the module docstring); `cache.batch(indices)` gathers many at once (what training loops use);
    `collate_samples` is the `DataLoader` collate.

    :param path: the cache folder (with `manifest.json`).
    :param mmap: memory-map the shard files (False: read them fully into memory).
    """

    def __init__(self, path: PathLike, mmap: bool = True) -> None:
        self.path = Path(path)
        manifest_path = self.path / MANIFEST_FILE
        if not manifest_path.is_file():
            raise CacheError(f"{self.path}: no {MANIFEST_FILE}; not a feature cache (build one with "
                             f"`rapid cache-features`)")
        self.manifest = _read_manifest(manifest_path)
        if not self.manifest.get("complete"):
            raise CacheError(f"{manifest_path}: the cache is incomplete; rerun the same `rapid cache-features` "
                             f"command to finish it")
        plan = self.manifest["plan"]
        self.model_config = DiffusionPlannerConfig.from_dict(plan["model_config"])
        self.feature_config = FeatureConfig(**plan["feature_config"])
        storage = plan["cache_config"].get("storage_dtype", "float32")
        self._stored = {torch.float32: getattr(torch, storage)}  # dtype read -> dtype on disk
        self._shards: List[Dict[str, Any]] = []
        sizes = []
        for entry in plan["shards"]:
            shard = self._load_shard(self.path / SHARD_DIR / f"{entry['name']}.pt", entry["steps"], mmap)
            self._shards.append(shard)
            sizes.append(entry["steps"])
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    def _expected_shapes(self) -> Dict[str, Tuple[Tuple[int, ...], torch.dtype]]:
        c, m = self.feature_config, self.model_config
        P, F = m.num_decoded_agents, m.future_len
        lane = (c.lane_len, 12)
        return {
            "ego_current_state": ((10,), torch.float32),
            "neighbor_agents_past": ((c.agent_num, c.time_len, 11), torch.float32),
            "static_objects": ((c.static_objects_num, 10), torch.float32),
            "lanes": ((c.lane_num,) + lane, torch.float32),
            "lanes_speed_limit": ((c.lane_num, 1), torch.float32),
            "lanes_has_speed_limit": ((c.lane_num, 1), torch.bool),
            "route_lanes": ((c.route_num,) + lane, torch.float32),
            "route_lanes_speed_limit": ((c.route_num, 1), torch.float32),
            "route_lanes_has_speed_limit": ((c.route_num, 1), torch.bool),
            "ego_dynamics": ((EGO_DYNAMICS_DIM,), torch.float32),
            "future": ((P, F, STATE_DIM), torch.float32),
            "future_valid": ((P, F), torch.bool),
            "ego_pose": ((3,), torch.float64),
            "iteration": ((), torch.int64),
            "timestamp_us": ((), torch.int64),
        }

    def _load_shard(self, path: Path, steps: int, mmap: bool) -> Dict[str, Any]:
        if not path.is_file():
            raise CacheError(f"{path}: shard listed in the manifest is missing")
        try:
            shard = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
            raise CacheError(f"{path}: corrupt or unreadable shard ({type(e).__name__}: {str(e)[:200]})") from None
        if not isinstance(shard, dict) or shard.get("format") != SHARD_FORMAT:
            raise CacheError(f"{path}: not a feature-cache shard")
        for key, (shape, dtype) in self._expected_shapes().items():
            v = shard.get(key)
            if not isinstance(v, torch.Tensor):
                raise CacheError(f"{path}: missing tensor '{key}'")
            if tuple(v.shape) != (steps,) + shape or v.dtype != self._stored.get(dtype, dtype):
                raise CacheError(f"{path}: '{key}' is {tuple(v.shape)} {v.dtype}, expected {(steps,) + shape} "
                                 f"{self._stored.get(dtype, dtype)}")
        for key in STRING_KEYS:
            if not isinstance(shard.get(key), list) or len(shard[key]) != steps:
                raise CacheError(f"{path}: '{key}' must be a list of {steps} strings")
        return shard

    # ------------------------------------------------------------------ Dataset
    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _locate(self, index: int) -> Tuple[int, int]:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for a cache of {n} steps")
        index %= n
        shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return shard, index - int(self._offsets[shard])

    def __getitem__(self, index: int) -> Dict[str, Any]:
        s, i = self._locate(int(index))
        shard = self._shards[s]
        item: Dict[str, Any] = {k: self._read(k, shard[k][i]).clone() for k in TENSOR_KEYS}
        item.update({k: shard[k][i] for k in STRING_KEYS})
        return item

    def batch(self, indices: Union[Sequence[int], torch.Tensor], keys: Sequence[str] = TENSOR_KEYS
              ) -> Dict[str, torch.Tensor]:
        """The tensors of many steps at once, in the order of `indices` ([B, ...] per key)."""
        idx = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        n = len(self)
        if len(idx) and (int(idx.min()) < -n or int(idx.max()) >= n):
            raise IndexError(f"indices out of range for a cache of {n} steps")
        idx = idx % max(n, 1)
        shard_of = torch.from_numpy(np.searchsorted(self._offsets, idx.numpy(), side="right") - 1)
        by_shard = torch.argsort(shard_of, stable=True)  # gather shard by shard, then restore the order
        restore = torch.argsort(by_shard)
        sorted_shards = shard_of[by_shard]
        groups = []
        for s in torch.unique_consecutive(sorted_shards).tolist():
            rows = by_shard[sorted_shards == s]
            groups.append((s, idx[rows] - int(self._offsets[s])))
        out = {}
        for key in keys:
            if not groups:
                shape, dtype = self._expected_shapes()[key]
                out[key] = torch.zeros((0,) + shape, dtype=dtype)
                continue
            parts = [self._shards[s][key].index_select(0, local) for s, local in groups]
            gathered = parts[0] if len(parts) == 1 else torch.cat(parts)
            out[key] = self._read(key, gathered.index_select(0, restore))
        return out

    def _read(self, key: str, stored: torch.Tensor) -> torch.Tensor:
        """A stored tensor in the dtype readers expect (float16 storage comes back as float32)."""
        want = self._expected_shapes()[key][1]
        return stored if stored.dtype == want else stored.to(want)

    def strings(self, index: int) -> Dict[str, str]:
        """Where step `index` comes from (scenario token, lidar_pc token, log, scenario type)."""
        s, i = self._locate(int(index))
        return {k: self._shards[s][k][i] for k in STRING_KEYS}

    # ------------------------------------------------------------------ compatibility
    def check_compatible(self, model_config: DiffusionPlannerConfig) -> None:
        """Raise CacheError unless a model with this config can train on the cache (same feature sizes and future
        length; at most as many predicted neighbours as cached)."""
        problems = []
        want = dataclasses.asdict(feature_config_of(model_config))
        have = dataclasses.asdict(self.feature_config)
        problems += [f"{k}: model {want[k]} vs cache {have[k]}" for k in want if want[k] != have[k]]
        if model_config.future_len != self.model_config.future_len:
            problems.append(f"future_len: model {model_config.future_len} vs cache {self.model_config.future_len}")
        if model_config.predicted_neighbor_num > self.model_config.predicted_neighbor_num:
            problems.append(f"predicted_neighbor_num: model {model_config.predicted_neighbor_num} > cache "
                            f"{self.model_config.predicted_neighbor_num}")
        if problems:
            raise CacheError(f"{self.path}: cache built for other model sizes ({'; '.join(problems)}); rebuild it "
                             f"with `rapid cache-features --model-config ...`")

    def __repr__(self) -> str:
        return f"FeatureCache({str(self.path)!r}, steps={len(self)}, shards={len(self._shards)})"


__all__ = ["CacheConfig", "CacheError", "FeatureCache", "build_cache", "build_shard", "collate_samples",
           "ego_dynamics", "future_targets", "make_sample", "neighbor_slot_agents", "plan_shards",
           "resolve_model_config", "stack_samples", "TENSOR_KEYS", "STRING_KEYS"]
