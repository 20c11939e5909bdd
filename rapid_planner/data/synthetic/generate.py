"""`rapid generate-data`: the synthetic town dataset in the nuPlan layout.

```
OUT/maps/nuplan-maps-v1.0.json
OUT/maps/<location>/<version>/map.gpkg                 (the four locations the devkit opens)
OUT/nuplan-v1.1/splits/{train,val,test}/<log>.db
OUT/synthetic_manifest.json                            (config and counts per split and scenario type)
```
Deterministic for a seed (same bytes). Written into a temporary folder beside OUT and renamed at the end, so an
interrupted run leaves nothing half-written; an existing OUT is only replaced with `force`.
Each split has its own simulations, so train, val and test never share a log (nor a simulated world).
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict

import numpy as np
from tqdm import tqdm

from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
from rapid_planner.data.synthetic.gpkg_writer import MAP_LOCATIONS, write_maps_root
from rapid_planner.data.synthetic.town import Town, TownConfig
from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig

SPLITS = ("train", "val", "test")
LOCATION_SHORT = {"sg-one-north": "singapore", "us-ma-boston": "boston", "us-nv-las-vegas-strip": "las_vegas",
                  "us-pa-pittsburgh-hazelwood": "pittsburgh"}


@dataclass
class GenerateConfig:
    """What `rapid generate-data` writes."""

    seed: int = 0  # master seed; the same seed gives the same bytes
    train_logs: int = 40  # logs in the train split
    val_logs: int = 10  # logs in the val split
    test_logs: int = 20  # logs in the test split
    log_duration_s: float = 85.0  # recorded length of every log (≥ 45 s: five scenes)
    egos_per_sim: int = 10  # experts driving together in one simulation (one log each)
    lane_gap_m: float = 70.0  # mean initial gap between vehicles on a lane (traffic density)
    record_radius_m: float = 70.0  # objects within this distance of the ego are written to its log
    variety: float = 1.0  # spread of driver styles (`TrafficConfig.variety`; 0: every driver nominal)
    permissive_left: bool = True  # opposite approaches share green, left turns yield to oncoming traffic
    town: TownConfig = field(default_factory=TownConfig)  # the road network's size and placement

    @staticmethod
    def preset(size: str, seed: int = 0) -> "GenerateConfig":
        """`default` (what the demo trains and evaluates on) or `tiny` (tests: seconds)."""
        if size == "default":
            return GenerateConfig(seed=seed)
        if size == "tiny":
            return GenerateConfig(seed=seed, train_logs=2, val_logs=2, test_logs=2, log_duration_s=45.0,
                                  egos_per_sim=2, lane_gap_m=110.0)
        raise ValueError(f"unknown dataset size {size!r} (expected 'default' or 'tiny')")

    def logs(self, split: str) -> int:
        return {"train": self.train_logs, "val": self.val_logs, "test": self.test_logs}[split]


def _traffic_config(cfg: GenerateConfig, egos: int) -> TrafficConfig:
    return TrafficConfig(duration_s=cfg.log_duration_s, num_egos=egos, lane_gap_m=cfg.lane_gap_m,
                         variety=cfg.variety, permissive_left=cfg.permissive_left)


def generate(cfg: GenerateConfig, out: Path, force: bool = False, progress: bool = True) -> Dict[str, object]:
    """Write the dataset to `out` (see the module docstring). Returns the manifest."""
    out = Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it")
    if cfg.log_duration_s < 45.0:
        raise ValueError(f"log_duration_s={cfg.log_duration_s} is too short: logs need ≥ 45 s for five scenes")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        manifest = _generate_into(cfg, tmp, progress)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _generate_into(cfg: GenerateConfig, root: Path, progress: bool) -> Dict[str, object]:
    town = Town(cfg.town)
    write_maps_root(town, root / "maps")
    locations = list(MAP_LOCATIONS)
    base = dt.datetime(2021, 7, 1, 8, 0, 0)
    counts: Dict[str, Dict[str, object]] = {}
    total_logs = sum(cfg.logs(s) for s in SPLITS)
    bar = tqdm(total=total_logs, desc="synthetic logs", unit="log", disable=not progress)
    log_index = 0
    for split_idx, split in enumerate(SPLITS):
        folder = root / "nuplan-v1.1" / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        n_logs = cfg.logs(split)
        per_type: Counter = Counter()
        events: Counter = Counter()
        frames = kept = 0
        sim_idx = 0
        done = 0
        while done < n_logs:
            egos = min(cfg.egos_per_sim, n_logs - done)
            seq = np.random.SeedSequence([cfg.seed, split_idx, sim_idx])
            sim_rng, db_rng = [np.random.default_rng(s) for s in seq.spawn(2)]
            record = TownSimulation(town, _traffic_config(cfg, egos), sim_rng).run()
            for e in range(len(record.ego_vehicle)):
                start = base + dt.timedelta(minutes=10 * log_index)
                frames_n = len(record.times_s)
                name = f"{start:%Y.%m.%d.%H.%M.%S}_veh-{11 + split_idx:02d}_{log_index:05d}_{log_index + frames_n:05d}"
                loc = locations[log_index % len(locations)]
                meta = LogMeta(name=name, location=loc, location_short=LOCATION_SHORT[loc],
                               epsg=MAP_LOCATIONS[loc][1], start_us=int(start.timestamp()) * 1_000_000,
                               vehicle=f"veh-{11 + split_idx:02d}", date=f"{start:%Y-%m-%d}")
                stats = write_log_db(folder / f"{name}.db", town, record, e, meta, db_rng,
                                     record_radius=cfg.record_radius_m)
                per_type.update(stats["tags"])
                # Distinct events: tagged frames of one type at least 15 s apart (a scenario filter's spacing).
                last: Dict[str, int] = {}
                for f, t in zip(stats["tag_frames"], stats["tags"]):
                    if t not in last or f - last[t] >= 300:
                        events[t] += 1
                        last[t] = f
                frames += stats["frames"]
                kept += stats["kept_frames"]
                log_index += 1
                done += 1
                bar.update(1)
            sim_idx += 1
        counts[split] = {"logs": n_logs, "frames_20hz": frames, "kept_scenario_frames_20hz": kept,
                         "planning_steps_10hz": kept // 2, "tagged_frames_per_type": dict(sorted(per_type.items())),
                         "events_per_type_15s": dict(sorted(events.items()))}
    bar.close()
    cfg_dict = asdict(cfg)
    manifest = {"generator": "rapid_planner.data.synthetic", "config": cfg_dict, "splits": counts}
    (root / "synthetic_manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def _dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _cli(args: argparse.Namespace) -> int:
    cfg = GenerateConfig.preset(args.size, seed=args.seed)
    t0 = time.perf_counter()
    try:
        manifest = generate(cfg, Path(args.out), force=args.force, progress=args.progress)
    except FileExistsError as exc:
        print(f"rapid generate-data: {exc}")
        return 2
    took = time.perf_counter() - t0
    print(f"wrote {args.out} in {took:.1f} s ({_dir_size(Path(args.out)) / 1e6:.1f} MB)")
    for split, c in manifest["splits"].items():
        print(f"  {split}: {c['logs']} logs, {c['planning_steps_10hz']} planning steps (10 Hz) in kept scenes")
    return 0


__all__ = ["GenerateConfig", "generate", "SPLITS"]
