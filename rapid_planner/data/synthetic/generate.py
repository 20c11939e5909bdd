"""`rapid generate-data`: the synthetic town dataset in the nuPlan layout.

```
OUT/maps/nuplan-maps-v1.0.json
OUT/maps/<location>/<version>/map.gpkg                 (one town per location)
OUT/nuplan-v1.1/splits/{train,val,test,test_heldout}/<log>.db
OUT/synthetic_manifest.json                            (config and counts per split and scenario type)
```
Towns: each of the four nuPlan locations holds its own seen town, and every split (train / val / test) spreads its
logs evenly over the four (nuPlan splits by log, not by city). The held-out town lives at a fifth location,
`xx-synthetic-heldout`, listed in `nuplan-maps-v1.0.json` beside the four: the devkit's `GPKGMapsDB` opens the
four nuPlan locations on start-up and any other location the json lists when a map of that name is asked for (its
map factory and the log's `map_version` only name the location), so the held-out town loads like the others
without pretending to be a city; its logs go only to the `test_heldout` split, which no training reads.

Deterministic for a seed (same bytes), whatever the number of workers: every simulation draws from its own
`SeedSequence([seed, split, town, sim])`, and the plan (which simulation writes which logs) is fixed before any
runs. Written into a work folder beside OUT (`.OUT.partial`) and renamed onto OUT at the end, so OUT is never
half-written; an existing OUT is only replaced with `force`. Each simulation writes its logs atomically and then a
small record of their statistics, so an interrupted run resumes where it stopped: a rerun with the same config
(same config hash) skips the simulations already recorded; one with another config starts the work folder afresh.
Each split has its own simulations, so train, val and test never share a log (nor a simulated world).
"""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.atomic_io import atomic_write_json
from rapid_planner.sharded_job import read_manifest, remove_partial_writes, run_shards

from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
from rapid_planner.data.synthetic.gpkg_writer import MAP_LOCATIONS, write_maps_root
from rapid_planner.data.synthetic.layouts import HELD_OUT_TOWNS, SEEN_TOWNS, TOWNS
from rapid_planner.data.synthetic.town import Town, TownConfig
from rapid_planner.data.synthetic.traffic import FOLLOW, TownSimulation, TrafficConfig

SPLITS = ("train", "val", "test")  # logs of the seen towns
HELDOUT_SPLIT = "test_heldout"  # logs of the held-out town
ALL_SPLITS = SPLITS + (HELDOUT_SPLIT,)
PRESETS = ("default", "tiny", "large", "eval")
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
    variety: float = 1.0  # spread of driver styles (`TrafficConfig.variety`; 0: every driver nominal)
    permissive_left: bool = True  # opposite approaches share green, left turns yield to oncoming traffic
    town: TownConfig = field(default_factory=TownConfig)  # sizes shared by the towns

    @staticmethod
    def preset(size: str, seed: int = 0) -> "GenerateConfig":
        """`default` (what the demo trains and evaluates on), `tiny` (tests: seconds), `large` (more than ten times
        the default's train planning steps; generate it with several workers) or `eval` (the standard evaluation
        set: the default's world and seed semantics with no train or val logs, a test split eight times the
        default's and twice its held-out logs; results/evaluation/standard_set.md says which scenarios)."""
        if size == "default":
            return GenerateConfig(seed=seed)
        if size == "tiny":
            return GenerateConfig(seed=seed, train_logs=4, val_logs=2, test_logs=2, heldout_logs=1,
                                  log_duration_s=45.0, egos_per_sim=2, lane_gap_m=110.0)
        if size == "large":
            return GenerateConfig(seed=seed, train_logs=440, val_logs=60, test_logs=60, heldout_logs=30)
        if size == "eval":
            return GenerateConfig(seed=seed, train_logs=0, val_logs=0, test_logs=160, heldout_logs=20)
        raise ValueError(f"unknown dataset size {size!r} (expected one of {', '.join(PRESETS)})")

    def logs(self, split: str) -> int:
        return {"train": self.train_logs, "val": self.val_logs, "test": self.test_logs,
                HELDOUT_SPLIT: self.heldout_logs}[split]


def _traffic_config(cfg: GenerateConfig, egos: int) -> TrafficConfig:
    return TrafficConfig(duration_s=cfg.log_duration_s, num_egos=egos, lane_gap_m=cfg.lane_gap_m,
                         variety=cfg.variety, permissive_left=cfg.permissive_left)


def config_hash(cfg: GenerateConfig) -> str:
    """A short hash of everything that decides the bytes written (the config and this generator's format)."""
    text = json.dumps({"format": FORMAT_VERSION, "config": asdict(cfg)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


FORMAT_VERSION = 2  # bump when the generator writes other bytes for the same config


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


@dataclass(frozen=True)
class SimJob:
    """One simulation of the plan: which split and town, which of their simulations, which logs it writes."""

    split_idx: int  # index into ALL_SPLITS
    town_idx: int  # index into TOWNS
    sim_idx: int  # simulation index within the split's town (its seed)
    first_log: int  # global index of its first log (names, start times)
    egos: int  # logs it writes


def plan(cfg: GenerateConfig) -> List[SimJob]:
    """Every simulation of the dataset, in split then town order (the same config gives the same plan)."""
    jobs, log_index = [], 0
    for split_idx, split in enumerate(ALL_SPLITS):
        for town_idx, _, n_town in split_towns(cfg, split):
            done, sim_idx = 0, 0
            while done < n_town:
                egos = min(cfg.egos_per_sim, n_town - done)
                jobs.append(SimJob(split_idx, town_idx, sim_idx, log_index, egos))
                log_index += egos
                done += egos
                sim_idx += 1
    return jobs


def generate(cfg: GenerateConfig, out: Path, force: bool = False, progress: bool = True,
             workers: int = 1, splits: Optional[Sequence[str]] = None) -> Dict[str, object]:
    """Write the dataset to `out` (see the module docstring) with `workers` processes. Returns the manifest.

    `splits`: write only these splits (default: all). Every log keeps the name, seed and bytes it has in the whole
    dataset (the plan is always the whole config's), so e.g. the val split of `large` can be made without its train
    logs; the manifest lists the splits written."""
    out = Path(out)
    splits = _check_splits(splits)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it")
    if cfg.log_duration_s < 45.0:
        raise ValueError(f"log_duration_s={cfg.log_duration_s} is too short: logs need ≥ 45 s for five scenes")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}.partial"
    stamp = {"config_hash": config_hash(cfg)}
    if work.exists() and read_manifest(work / _STAMP, error=lambda m: None) != stamp:
        shutil.rmtree(work)  # another config (or an unreadable stamp): start afresh
    work.mkdir(exist_ok=True)
    atomic_write_json(work / _STAMP, stamp)
    manifest = _generate_into(cfg, work, progress, workers, splits)
    shutil.rmtree(work / _DONE)
    (work / _STAMP).unlink()
    if out.exists():
        old = out.parent / f".{out.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        work.rename(out)
        shutil.rmtree(old)
    else:
        work.rename(out)
    return manifest


def _check_splits(splits: Optional[Sequence[str]]) -> Tuple[str, ...]:
    if splits is None:
        return ALL_SPLITS
    unknown = [x for x in splits if x not in ALL_SPLITS]
    if unknown or not splits:
        raise ValueError(f"unknown split(s) {unknown} (expected some of {', '.join(ALL_SPLITS)})")
    return tuple(x for x in ALL_SPLITS if x in splits)


_STAMP = "generate_stamp.json"  # in the work folder: the config hash it is being built for
_DONE = "done"  # in the work folder: one statistics record per finished simulation
_TOWNS: Dict[str, Town] = {}  # the towns of this process by location (workers build them once)


def _init_worker(town_cfg: TownConfig) -> None:
    _TOWNS.clear()
    _TOWNS.update({loc: Town(layout, town_cfg) for loc, layout in TOWNS.items()})


def _done_path(root: Path, job: SimJob) -> Path:
    return root / _DONE / f"{ALL_SPLITS[job.split_idx]}-{job.town_idx}-{job.sim_idx:05d}.json"


def _simulate(cfg: GenerateConfig, town: Town, job: SimJob):
    """(records, db rngs): simulations of `job`'s town until `job.egos` experts drove. A simulation may place
    fewer experts than asked (no free start); it is then simulated again from a seed of its own."""
    out, placed, attempt = [], 0, 0
    while placed < job.egos:
        key = [cfg.seed, job.split_idx, job.town_idx, job.sim_idx] + ([attempt] if attempt else [])
        sim_rng, db_rng = [np.random.default_rng(s) for s in np.random.SeedSequence(key).spawn(2)]
        record = TownSimulation(town, _traffic_config(cfg, job.egos - placed), sim_rng).run()
        if len(record.ego_vehicle) == 0 and attempt >= 10:
            raise RuntimeError(f"town {list(TOWNS)[job.town_idx]!r} ({town.layout.name}): ten simulations found no "
                               f"route for an expert")
        if len(record.ego_vehicle):
            out.append((record, db_rng))
            placed += len(record.ego_vehicle)
        attempt += 1
    return out


def _run_sim(cfg: GenerateConfig, root: Path, job: SimJob) -> Dict[str, object]:
    """Simulate `job`, write its logs (each atomically) and then its statistics record; returns the record."""
    loc = list(TOWNS)[job.town_idx]
    town = _TOWNS[loc]
    base = dt.datetime(2021, 7, 1, 8, 0, 0)
    split_idx, split = job.split_idx, ALL_SPLITS[job.split_idx]
    folder = root / "nuplan-v1.1" / "splits" / split
    per_type: Counter = Counter()
    events: Counter = Counter()
    frames = kept = 0
    speeds, headways = [], []
    logs = [(record, e, db_rng) for record, db_rng in _simulate(cfg, town, job) for e in range(len(record.ego_vehicle))]
    for k, (record, e, db_rng) in enumerate(logs):
        log_index = job.first_log + k
        start = base + dt.timedelta(minutes=10 * log_index)
        frames_n = len(record.times_s)
        vehicle = f"veh-{11 + split_idx:02d}"
        name = f"{start:%Y.%m.%d.%H.%M.%S}_{vehicle}_{log_index:05d}_{log_index + frames_n:05d}"
        meta = LogMeta(name=name, location=loc, location_short=LOCATION_SHORT[loc],
                       epsg=MAP_LOCATIONS[loc][1], start_us=int(start.timestamp()) * 1_000_000,
                       vehicle=vehicle, date=f"{start:%Y-%m-%d}")
        tmp = folder / f".{name}.db.tmp"
        tmp.unlink(missing_ok=True)
        stats = write_log_db(tmp, town, record, e, meta, db_rng, record_radius=cfg.record_radius_m)
        tmp.rename(folder / f"{name}.db")
        per_type.update(stats["tags"])
        # Distinct events: tagged frames of one type at least 15 s apart (a scenario filter's spacing).
        last: Dict[str, int] = {}
        for f, t in zip(stats["tag_frames"], stats["tags"]):
            if t not in last or f - last[t] >= 300:
                events[t] += 1
                last[t] = f
        frames += stats["frames"]
        kept += stats["kept_frames"]
        speeds.append(float(np.mean(record.ego["v"][e])))
        v, gap = record.ego["v"][e], record.ego["lead_gap"][e]
        following = (record.ego["reason"][e] == FOLLOW) & np.isfinite(gap) & (v > 3.0)
        headways.append(float(np.median(gap[following] / v[following])) if following.any() else None)
    done = {"split": split, "town": job.town_idx, "location": loc, "sim": job.sim_idx, "logs": len(logs), "frames": frames, "kept": kept,
            "per_type": dict(per_type), "events": dict(events), "speeds": speeds, "headways": headways}
    atomic_write_json(_done_path(root, job), done)
    return done


def _generate_into(cfg: GenerateConfig, root: Path, progress: bool, workers: int,
                   splits: Sequence[str] = ALL_SPLITS) -> Dict[str, object]:
    _init_worker(cfg.town)
    write_maps_root(dict(_TOWNS), root / "maps")
    for split in splits:
        folder = root / "nuplan-v1.1" / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        remove_partial_writes(folder)
    (root / _DONE).mkdir(exist_ok=True)
    remove_partial_writes(root / _DONE)
    jobs = [j for j in plan(cfg) if ALL_SPLITS[j.split_idx] in splits]
    records = {}
    for job in jobs:
        record = read_manifest(_done_path(root, job), error=lambda m: None)
        if record is not None:
            records[(job.split_idx, job.town_idx, job.sim_idx)] = record
    todo = [j for j in jobs if (j.split_idx, j.town_idx, j.sim_idx) not in records]
    total_logs = sum(cfg.logs(s) for s in splits)
    results = run_shards(_SimTask(cfg, root), todo, workers=workers, initializer=_init_worker,
                         initargs=(cfg.town,), progress=progress, desc="synthetic logs", unit="log",
                         total=total_logs, initial=total_logs - sum(j.egos for j in todo),
                         advance=lambda r: r["logs"])
    for r in results:
        records[(ALL_SPLITS.index(r["split"]), r["town"], r["sim"])] = r
    counts: Dict[str, Dict[str, object]] = {}
    for split_idx, split in enumerate(ALL_SPLITS):
        if split not in splits:
            continue
        mine = [records[(j.split_idx, j.town_idx, j.sim_idx)] for j in jobs if j.split_idx == split_idx]
        per_town = sum((Counter({r["location"]: r["logs"]}) for r in mine), Counter())
        per_type = sum((Counter(r["per_type"]) for r in mine), Counter())
        events = sum((Counter(r["events"]) for r in mine), Counter())
        kept = sum(r["kept"] for r in mine)
        speeds = [x for r in mine for x in r["speeds"]]
        headways = [x for r in mine for x in r["headways"] if x is not None]
        counts[split] = {"logs": cfg.logs(split), "logs_per_location": dict(sorted(per_town.items())),
                         "frames_20hz": sum(r["frames"] for r in mine),
                         "kept_scenario_frames_20hz": kept, "planning_steps_10hz": kept // 2,
                         "tagged_frames_per_type": dict(sorted(per_type.items())),
                         "events_per_type_15s": dict(sorted(events.items())),
                         # spread across logs of each expert's mean speed and median time headway when following
                         "expert_mean_speed_mps_p10_p50_p90": _percentiles(speeds),
                         "expert_following_headway_s_p10_p50_p90": _percentiles(headways)}
    cfg_dict = asdict(cfg)
    manifest = {"generator": "rapid_planner.data.synthetic", "config": cfg_dict, "splits": counts}
    (root / "synthetic_manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def _percentiles(values: List[float]) -> List[Optional[float]]:
    if not values:
        return [None, None, None]
    return [round(float(x), 3) for x in np.percentile(values, [10, 50, 90])]


@dataclass(frozen=True)
class _SimTask:
    """`_run_sim` bound to the config and the work folder (picklable for the worker pool)."""

    cfg: GenerateConfig
    root: Path

    def __call__(self, job: SimJob) -> Dict[str, object]:
        return _run_sim(self.cfg, self.root, job)


def _dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _cli(args: argparse.Namespace) -> int:
    cfg = GenerateConfig.preset(args.size, seed=args.seed)
    t0 = time.perf_counter()
    try:
        manifest = generate(cfg, Path(args.out), force=args.force, progress=args.progress, workers=args.workers,
                            splits=args.splits)
    except FileExistsError as exc:
        print(f"rapid generate-data: {exc}")
        return 2
    took = time.perf_counter() - t0
    print(f"wrote {args.out} in {took:.1f} s ({_dir_size(Path(args.out)) / 1e6:.1f} MB)")
    for split, c in manifest["splits"].items():
        print(f"  {split}: {c['logs']} logs, {c['planning_steps_10hz']} planning steps (10 Hz) in kept scenes")
    return 0


__all__ = ["GenerateConfig", "generate", "SPLITS", "HELDOUT_SPLIT", "ALL_SPLITS"]
