"""`rapid generate-data`: the synthetic world dataset in the nuPlan layout.

```
OUT/maps/nuplan-maps-v1.0.json
OUT/maps/<location>/<version>/map.gpkg                 (one town per location, `layouts.py`)
OUT/nuplan-v1.1/splits/{train,val,test}/<log>.db       (logs of the four seen towns)
OUT/nuplan-v1.1/splits/test_heldout/<log>.db           (logs of the held-out town only)
OUT/synthetic_manifest.json                            (config and counts per split and scenario type)
```
Towns: each of the four nuPlan locations holds its own seen town, and every split (train / val / test) spreads its
logs evenly over the four (nuPlan splits by log, not by city). The held-out town lives at a fifth location,
`xx-synthetic-heldout`, listed in `nuplan-maps-v1.0.json` beside the four: the devkit's `GPKGMapsDB` opens the
four nuPlan locations on start-up and any other location the json lists when a map of that name is asked for (its
map factory and the log's `map_version` only name the location), so the held-out town loads like the others
without pretending to be a city; its logs go only to the `test_heldout` split, which no training reads.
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
from typing import Dict, List, Tuple

import numpy as np
from tqdm import tqdm

from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
from rapid_planner.data.synthetic.gpkg_writer import MAP_LOCATIONS, write_maps_root
from rapid_planner.data.synthetic.layouts import HELD_OUT_TOWNS, SEEN_TOWNS, TOWNS
from rapid_planner.data.synthetic.town import Town, TownConfig
from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig

SPLITS = ("train", "val", "test")  # logs of the seen towns
HELDOUT_SPLIT = "test_heldout"  # logs of the held-out town
ALL_SPLITS = SPLITS + (HELDOUT_SPLIT,)
LOCATION_SHORT = {"sg-one-north": "singapore", "us-ma-boston": "boston", "us-nv-las-vegas-strip": "las_vegas",
                  "us-pa-pittsburgh-hazelwood": "pittsburgh", "xx-synthetic-heldout": "heldout"}


@dataclass
class GenerateConfig:
    """What `rapid generate-data` writes."""

    seed: int = 0  # master seed; the same seed gives the same bytes
    train_logs: int = 40  # logs in the train split
    val_logs: int = 10  # logs in the val split
    test_logs: int = 20  # logs in the test split
    heldout_logs: int = 10  # logs of the held-out town (test_heldout split)
    log_duration_s: float = 85.0  # recorded length of every log (≥ 45 s: five scenes)
    egos_per_sim: int = 10  # experts driving together in one simulation (one log each)
    lane_gap_m: float = 70.0  # mean initial gap between vehicles on a lane (traffic density)
    record_radius_m: float = 70.0  # objects within this distance of the ego are written to its log
    town: TownConfig = field(default_factory=TownConfig)  # sizes shared by the towns

    @staticmethod
    def preset(size: str, seed: int = 0) -> "GenerateConfig":
        """`default` (what the demo trains and evaluates on) or `tiny` (tests: seconds)."""
        if size == "default":
            return GenerateConfig(seed=seed)
        if size == "tiny":
            return GenerateConfig(seed=seed, train_logs=4, val_logs=2, test_logs=2, heldout_logs=1,
                                  log_duration_s=45.0,
                                  egos_per_sim=2, lane_gap_m=110.0)
        raise ValueError(f"unknown dataset size {size!r} (expected 'default' or 'tiny')")

    def logs(self, split: str) -> int:
        return {"train": self.train_logs, "val": self.val_logs, "test": self.test_logs,
                HELDOUT_SPLIT: self.heldout_logs}[split]


def _traffic_config(cfg: GenerateConfig, egos: int) -> TrafficConfig:
    return TrafficConfig(duration_s=cfg.log_duration_s, num_egos=egos, lane_gap_m=cfg.lane_gap_m)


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


def logs_per_town(n_logs: int, locations: List[str], first: int = 0) -> List[Tuple[str, int]]:
    """(location, number of logs) spreading `n_logs` evenly over `locations`; the remainder goes to the locations
    from index `first` on (cyclically), so that splits smaller than the number of towns cover different towns."""
    k = len(locations)
    return [(loc, n_logs // k + ((i - first) % k < n_logs % k)) for i, loc in enumerate(locations)]


def split_towns(cfg: GenerateConfig, split: str) -> List[Tuple[int, str, int]]:
    """(town index in `TOWNS`, location, number of logs) of one split: the seen towns for train / val / test, the
    held-out town for `test_heldout`."""
    towns = list(HELD_OUT_TOWNS) if split == HELDOUT_SPLIT else list(SEEN_TOWNS)
    return [(list(TOWNS).index(loc), loc, n)
            for loc, n in logs_per_town(cfg.logs(split), towns, first=2 * ALL_SPLITS.index(split)) if n > 0]


def _generate_into(cfg: GenerateConfig, root: Path, progress: bool) -> Dict[str, object]:
    towns = {loc: Town(layout, cfg.town) for loc, layout in TOWNS.items()}
    write_maps_root(towns, root / "maps")
    base = dt.datetime(2021, 7, 1, 8, 0, 0)
    counts: Dict[str, Dict[str, object]] = {}
    total_logs = sum(cfg.logs(s) for s in ALL_SPLITS)
    bar = tqdm(total=total_logs, desc="synthetic logs", unit="log", disable=not progress)
    log_index = 0
    for split_idx, split in enumerate(ALL_SPLITS):
        folder = root / "nuplan-v1.1" / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        n_logs = cfg.logs(split)
        per_type: Counter = Counter()
        events: Counter = Counter()
        per_town: Counter = Counter()
        frames = kept = 0
        for town_idx, loc, n_town in split_towns(cfg, split):
            town = towns[loc]
            done = sim_idx = 0
            while done < n_town:  # a simulation may place fewer experts than asked: simulate again until enough
                seq = np.random.SeedSequence([cfg.seed, split_idx, town_idx, sim_idx])
                sim_rng, db_rng = [np.random.default_rng(s) for s in seq.spawn(2)]
                egos = min(cfg.egos_per_sim, n_town - done)
                record = TownSimulation(town, _traffic_config(cfg, egos), sim_rng).run()
                if len(record.ego_vehicle) == 0:
                    raise RuntimeError(f"town {loc!r} ({town.layout.name}): a simulation found no route for an expert")
                sim_idx += 1
                for e in range(len(record.ego_vehicle)):
                    start = base + dt.timedelta(minutes=10 * log_index)
                    frames_n = len(record.times_s)
                    vehicle = f"veh-{11 + split_idx:02d}"
                    name = f"{start:%Y.%m.%d.%H.%M.%S}_{vehicle}_{log_index:05d}_{log_index + frames_n:05d}"
                    meta = LogMeta(name=name, location=loc, location_short=LOCATION_SHORT[loc],
                                   epsg=MAP_LOCATIONS[loc][1], start_us=int(start.timestamp()) * 1_000_000,
                                   vehicle=vehicle, date=f"{start:%Y-%m-%d}")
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
                    per_town[loc] += 1
                    bar.update(1)
        counts[split] = {"logs": n_logs, "logs_per_location": dict(sorted(per_town.items())), "frames_20hz": frames,
                         "kept_scenario_frames_20hz": kept,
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


__all__ = ["GenerateConfig", "generate", "SPLITS", "HELDOUT_SPLIT", "ALL_SPLITS"]
