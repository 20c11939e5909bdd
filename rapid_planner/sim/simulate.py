"""`rapid simulate`: closed-loop evaluation of a planner over the scenarios of a split, with nuPlan's metrics.

    rapid simulate --data-root D --maps-root M --split mini --planner idm --agents log --out runs/idm_nr \\
        [--workers 4] [--max-scenarios 50] [--scenario-types a b] [--duration 15] [--backend processes|ray]

Output folder:
- `run.json` — what was simulated (planner, agents, duration); a rerun with other settings into it is refused;
- `scenarios/<token>.json` — one file per finished scenario (metrics, timings) or failed one (error, traceback),
  written atomically: a rerun skips every scenario that has one (resumable; `--retry-failed` re-runs failures);
  a folder that kept only its `results.parquet` (as a committed results folder does) resumes from its rows;
- `results.parquet` — one row per scenario; `summary.md` / `summary.csv` — mean metrics, CLS, failures, throughput.

Scenarios run in parallel worker processes (`--backend ray` uses ray when installed); a failing scenario is
recorded and the others go on.
"""
from __future__ import annotations

import json
import time
import traceback
from dataclasses import asdict, dataclass, field
from functools import partial
from multiprocessing import get_start_method
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from rapid_planner.atomic_io import atomic_write_json
from rapid_planner.data.scenarios import ScenarioFilter
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.sharded_job import pending, remove_partial_writes, run_shards
from rapid_planner.sim.metrics import MULTIPLIER_METRICS, WEIGHTED_METRICS, scenario_metrics
from rapid_planner.sim.planners import build_planner
from rapid_planner.sim.lockstep import run_lockstep
from rapid_planner.sim.runner import ScenarioResult, SimulationConfig, run_scenario

METRIC_COLUMNS = list(MULTIPLIER_METRICS) + list(WEIGHTED_METRICS) + ["score"]
SHORT = {"no_ego_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "ego_is_making_progress": "MP",
         "driving_direction_compliance": "DDC", "ego_progress_along_expert_route": "EP",
         "time_to_collision_within_bound": "TTC", "speed_limit_compliance": "SLC", "ego_is_comfortable": "C",
         "score": "CLS"}


@dataclass
class DatasetSpec:
    """Where the scenarios are (picklable, so every worker opens its own reader)."""

    data_root: str  # NUPLAN_DATA_ROOT (or a folder of .db files with split None)
    maps_root: str  # NUPLAN_MAPS_ROOT
    split: Optional[str] = None  # split folder name
    scenario_types: Optional[List[str]] = None  # keep only these types
    per_type: Optional[int] = None  # at most this many scenarios per type (the first in time order)
    timestamp_threshold_s: Optional[float] = None  # min time between kept scenarios of one type (no overlap)

    def open(self):
        flt = None
        if self.scenario_types or self.per_type or self.timestamp_threshold_s:
            flt = ScenarioFilter(scenario_types=list(self.scenario_types) if self.scenario_types else None,
                                 num_scenarios_per_type=self.per_type,
                                 timestamp_threshold_s=self.timestamp_threshold_s)
        return NuPlanDataset(self.data_root, self.maps_root, self.split, scenario_filter=flt)


@dataclass
class PlannerSpec:
    """Which planner to build per scenario (picklable)."""

    kind: str  # log_replay | idm | teacher | rapid
    checkpoint: Optional[str] = None  # teacher checkpoint
    checkpoints: Dict[str, str] = field(default_factory=dict)  # rapid: teacher=, student=, critic=
    device: Optional[str] = None  # torch device
    options: Dict[str, object] = field(default_factory=dict)  # seed (learned planners); RAPiD's DeployConfig fields

    def __call__(self):
        return build_planner(self.kind, self.checkpoint, self.checkpoints, self.device, self.options)


_DATASETS: Dict[str, object] = {}


def _dataset(spec: DatasetSpec):
    key = json.dumps(asdict(spec), sort_keys=True)
    if key not in _DATASETS:
        _DATASETS[key] = spec.open()
    return _DATASETS[key]


def _scenario_record(dataset, token: str, outcome, simulation_s: float) -> dict:
    """A scenario's record from its `ScenarioResult` (scored with nuPlan's metrics here) or the exception that ended
    it: status 'ok' with metrics and timings, or 'failed' with the error and its traceback."""
    record: dict = {"token": token}
    try:
        if isinstance(outcome, BaseException):
            raise outcome
        scenario = dataset.scenario(token)
        record.update(scenario_type=scenario.scenario_type, log_name=scenario.log_name, map_name=scenario.map_name)
        start = time.perf_counter()
        metrics = scenario_metrics(outcome, dataset.map(outcome.map_name))
        reports: Dict[str, List[float]] = {}
        for rep in outcome.planner_reports:
            for k, v in rep.items():
                reports.setdefault(k, []).append(float(v))
        record.update(status="ok", planner=outcome.planner_name, agents=outcome.agents, steps=outcome.num_steps,
                      simulation_s=simulation_s, metrics_s=time.perf_counter() - start,
                      planner_ms_mean=1e3 * float(np.mean(outcome.planner_times_s)),
                      step_ms_mean=1e3 * float(np.mean(outcome.step_times_s)),
                      **{f"{k}_ms_mean": 1e3 * float(np.mean(v)) for k, v in outcome.stage_times_s.items()},
                      **{f"{k}_mean": float(np.mean(v)) for k, v in reports.items()}, **metrics.as_dict())
    except Exception as error:  # one failing scenario is recorded and does not stop the run
        try:
            scenario = dataset.scenario(token)
            record.update(scenario_type=scenario.scenario_type, log_name=scenario.log_name,
                          map_name=scenario.map_name)
        except Exception:  # the token itself is unknown: the error says so
            pass
        record.update(status="failed", error=f"{type(error).__name__}: {error}",
                      traceback="".join(traceback.format_exception(type(error), error, error.__traceback__)),
                      simulation_s=simulation_s)
    return record


def simulate_one(dataset_spec: DatasetSpec, token: str, planner_factory: Callable, config: SimulationConfig,
                 out_dir: str) -> dict:
    """Simulate and score one scenario (`run_scenario`); write and return its record (status 'ok' or 'failed')."""
    torch.set_num_threads(1)
    start, dataset = time.perf_counter(), None
    try:
        dataset = _dataset(dataset_spec)
        outcome = run_scenario(dataset, dataset.scenario(token), planner_factory(), config)
    except Exception as error:
        outcome = error
    record = _scenario_record(dataset, token, outcome, time.perf_counter() - start)
    atomic_write_json(Path(out_dir) / "scenarios" / f"{token}.json", record, default=float)
    return record


def simulate_batch(dataset_spec: DatasetSpec, tokens: Sequence[str], planner_factory: Callable,
                   config: SimulationConfig, out_dir: str, batch_scenarios: int,
                   on_record: Optional[Callable[[dict], None]] = None) -> List[dict]:
    """Simulate and score `tokens` in the lock-step batched loop (`lockstep.run_lockstep`, `batch_scenarios` at a
    time); write each scenario's record as it ends (resumable as `simulate_one`'s) and return them.

    A scenario's `simulation_s` is the sum of its steps' wall times, its planner share being the batched call's time
    divided by the scenarios in it (so steps per second over records is the loop's throughput)."""
    torch.set_num_threads(1)
    dataset = _dataset(dataset_spec)
    records = []
    start = time.perf_counter()
    for token, outcome in run_lockstep(dataset, list(tokens), planner_factory, config, batch_scenarios):
        seconds = float(np.sum(outcome.step_times_s)) if isinstance(outcome, ScenarioResult) else \
            time.perf_counter() - start
        record = _scenario_record(dataset, token, outcome, seconds)
        atomic_write_json(Path(out_dir) / "scenarios" / f"{token}.json", record, default=float)
        records.append(record)
        if on_record is not None:
            on_record(record)
    return records


def _read_record(path: Path) -> Optional[dict]:
    """A scenario's record, or None for a torn or unreadable file (the scenario runs again)."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def simulate_scenarios(dataset_spec: DatasetSpec, tokens: Sequence[str], planner_factory: Callable,
                       config: SimulationConfig, out_dir, workers: int = 1, backend: str = "processes",
                       retry_failed: bool = False, progress: bool = True,
                       batch_scenarios: int = 1) -> List[dict]:
    """Simulate the scenarios not yet finished in `out_dir` and return the records of all of them.

    :param planner_factory: a picklable callable returning a fresh `Planner` (one per scenario).
    :param workers: worker processes (1: in this process).
    :param backend: "processes" (concurrent.futures) or "ray" (one scenario per task).
    :param batch_scenarios: scenarios advanced in lock step (`simulate_batch`) by each worker; 1: one at a time.
    """
    out = Path(out_dir)
    scenario_dir = out / "scenarios"
    scenario_dir.mkdir(parents=True, exist_ok=True)
    remove_partial_writes(scenario_dir)
    restore_records(out, tokens)
    records: Dict[str, dict] = {}

    def finished(path: Path) -> bool:
        record = _read_record(path)
        if record is None or (retry_failed and record.get("status") != "ok"):
            return False
        records[record.get("token", path.stem)] = record
        return True

    todo = pending(list(tokens), lambda token: scenario_dir / f"{token}.json", finished)
    if todo and batch_scenarios > 1 and backend != "ray":
        records.update((r["token"], r) for r in _simulate_batched(dataset_spec, todo, planner_factory, config, out,
                                                                  workers, batch_scenarios, len(tokens), progress))
    elif todo and workers > 1 and backend == "ray":
        records.update((r["token"], r) for r in _simulate_with_ray(dataset_spec, todo, planner_factory, config, out,
                                                                   workers, len(tokens), progress))
    else:
        run_one = partial(simulate_one, dataset_spec, planner_factory=planner_factory, config=config,
                          out_dir=str(out))
        results = run_shards(run_one, todo, workers, start_method=get_start_method(), progress=progress,
                             desc="simulate", unit="scenario", total=len(tokens), initial=len(tokens) - len(todo))
        records.update((r["token"], r) for r in results)
    return [records[t] for t in tokens if t in records]


def restore_records(out: Path, tokens: Sequence[str]) -> int:
    """Write `scenarios/<token>.json` back from `results.parquet` for every requested scenario that has a row there
    but no record file (a results folder committed or copied without its `scenarios/`), so a rerun skips them
    instead of simulating them again; returns how many were restored. A row's missing values (a failed scenario's
    metrics) are left out of its record, as `_scenario_record` leaves them out."""
    table = Path(out) / "results.parquet"
    if not table.exists():
        return 0
    import pandas as pd

    try:
        frame = pd.read_parquet(table)
    except Exception as error:
        raise SystemExit(f"{table}: unreadable ({type(error).__name__}: {error}); move it away to simulate again")
    if "token" not in frame.columns:
        raise SystemExit(f"{table}: no token column (not a `rapid simulate` results table)")
    wanted, restored = set(tokens), 0
    for row in frame.to_dict("records"):
        token = str(row["token"])
        path = Path(out) / "scenarios" / f"{token}.json"
        if token not in wanted or path.exists():
            continue
        record = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in row.items()
                  if not (v is None or (isinstance(v, float) and np.isnan(v)))}
        atomic_write_json(path, record, default=float)
        restored += 1
    return restored


def _simulate_batched(dataset_spec: DatasetSpec, todo: Sequence[str], planner_factory: Callable,
                      config: SimulationConfig, out: Path, workers: int, batch_scenarios: int, total: int,
                      progress: bool) -> List[dict]:
    """`simulate_batch` over `todo`: here with a bar per scenario (one worker), or in `workers` processes over
    shards of a few batches each (the bar then moves per shard)."""
    if workers <= 1:
        with tqdm(total=total, initial=total - len(todo), desc="simulate", unit="scenario",
                  disable=not progress) as bar:
            return simulate_batch(dataset_spec, todo, planner_factory, config, str(out), batch_scenarios,
                                  on_record=lambda record: bar.update(1))
    size = max(batch_scenarios, -(-len(todo) // (4 * workers)))
    shards = [list(todo[i:i + size]) for i in range(0, len(todo), size)]
    run = partial(simulate_batch, dataset_spec, planner_factory=planner_factory, config=config, out_dir=str(out),
                  batch_scenarios=batch_scenarios)
    results = run_shards(run, shards, workers, start_method=get_start_method(), progress=progress, desc="simulate",
                         unit="scenario", total=total, initial=total - len(todo), advance=len)
    return [record for shard in results for record in shard]


def _simulate_with_ray(dataset_spec: DatasetSpec, todo: Sequence[str], planner_factory: Callable,
                       config: SimulationConfig, out: Path, workers: int, total: int, progress: bool) -> List[dict]:
    """`simulate_one` for every token of `todo` as ray tasks (ray is optional: imported here)."""
    try:
        import ray
    except ImportError as error:
        raise RuntimeError("--backend ray needs ray (pip install ray)") from error
    if not ray.is_initialized():
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(simulate_one)
    pending_refs = [remote.remote(dataset_spec, t, planner_factory, config, str(out)) for t in todo]
    results = []
    with tqdm(total=total, initial=total - len(todo), desc="simulate", unit="scenario", disable=not progress) as bar:
        while pending_refs:
            ready, pending_refs = ray.wait(pending_refs, num_returns=1)
            results.append(ray.get(ready[0]))
            bar.update(1)
    return results


FAILED_SCORE = 0.0  # what a failed scenario contributes to every metric mean (nuPlan's aggregator scores it 0)


def is_finished(record: dict) -> bool:
    """Whether a scenario record holds metrics (status 'ok'); any other status is a failure."""
    return record.get("status") == "ok"


def scenario_value(record: dict, column: str) -> float:
    """A scenario's value of a metric column, `FAILED_SCORE` for a failed scenario: the value every mean over
    scenarios (this summary, `rapid report`'s tables and paired differences) averages."""
    return float(record[column]) if is_finished(record) else FAILED_SCORE


def summarize(records: Sequence[dict]) -> Dict[str, float]:
    """Mean metrics over all scenarios, a failed one counting as `FAILED_SCORE` (0) in every metric and in CLS;
    the counts of finished and failed scenarios; throughput (scenario-steps per second of simulation) and planner
    time over the finished ones."""
    ok = [r for r in records if is_finished(r)]
    summary: Dict[str, float] = {"scenarios": len(records), "finished": len(ok), "failed": len(records) - len(ok)}
    for column in METRIC_COLUMNS:
        values = [scenario_value(r, column) for r in records]
        summary[column] = float(np.mean(values)) if values else float("nan")
    steps = sum(r["steps"] for r in ok)
    sim_s = sum(r["simulation_s"] for r in ok)
    summary["steps_per_s"] = steps / sim_s if sim_s > 0 else float("nan")
    summary["planner_ms_mean"] = float(np.mean([r["planner_ms_mean"] for r in ok])) if ok else float("nan")
    return summary


def failure_lines(records: Sequence[dict]) -> List[str]:
    """One markdown list item per failed scenario: token, type (when it was read) and error."""
    lines = []
    for r in records:
        if not is_finished(r):
            kind = r.get("scenario_type")
            kind = f" ({kind})" if isinstance(kind, str) and kind else ""
            lines.append(f"- `{r.get('token', '?')}`{kind}: {r.get('error') or 'no error recorded'}")
    return lines


def write_outputs(records: Sequence[dict], out_dir, title: str = "") -> str:
    """results.parquet, summary.csv, summary.md; returns the markdown summary. Every mean counts a failed scenario
    as 0 (`summarize`); the failures are listed with their errors."""
    import pandas as pd

    out = Path(out_dir)
    frame = pd.DataFrame([{k: v for k, v in r.items() if k != "traceback"} for r in records])
    frame.to_parquet(out / "results.parquet", index=False)
    summary = summarize(records)
    pd.DataFrame([summary]).to_csv(out / "summary.csv", index=False)
    lines = [f"# {title}" if title else "# Closed-loop results", "",
             "| " + " | ".join(SHORT[c] for c in METRIC_COLUMNS) + " | scenarios | failed | steps/s |",
             "|" + "---|" * (len(METRIC_COLUMNS) + 3),
             "| " + " | ".join(f"{summary[c]:.4f}" for c in METRIC_COLUMNS)
             + f" | {summary['scenarios']} | {summary['failed']} | {summary['steps_per_s']:.1f} |"]
    typed = [r for r in records if isinstance(r.get("scenario_type"), str)]
    types = sorted({r["scenario_type"] for r in typed})
    if len(types) > 1:
        lines += ["", "| scenario type | n | failed | CLS |", "|---|---|---|---|"]
        for t in types:
            mine = [r for r in typed if r["scenario_type"] == t]
            scores = [scenario_value(r, "score") for r in mine]
            lines.append(f"| {t} | {len(mine)} | {sum(not is_finished(r) for r in mine)} | {np.mean(scores):.4f} |")
    failed = failure_lines(records)
    if failed:
        lines += ["", "## Failed scenarios", "",
                  f"{len(failed)} of {len(records)} scenarios failed; each counts as {FAILED_SCORE:g} in every mean "
                  "above (CLS included).", ""] + failed
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


TIMING_FILE = "timing.json"


def record_timing(out: Path, entry: dict) -> List[dict]:
    """Append one invocation's wall time to `timing.json` (a list, one entry per run or resume of the folder, so a
    resumed evaluation's total is the sum); returns the list. Kept out of `run.json`, which identifies the run."""
    path = Path(out) / TIMING_FILE
    entries = read_timing(path)
    entries.append(entry)
    atomic_write_json(path, entries, default=float)
    return entries


def read_timing(path: Path) -> List[dict]:
    """The entries of a `timing.json` ([] when it does not exist); a damaged one is an error naming the file."""
    path = Path(path)
    if not path.exists():
        return []
    try:
        entries = json.loads(path.read_text())
    except ValueError as error:
        raise SystemExit(f"{path}: not valid JSON ({error}); move it away to record timings again")
    if not isinstance(entries, list) or not all(isinstance(e, dict) and "wall_s" in e for e in entries):
        raise SystemExit(f"{path}: expected a list of objects with wall_s")
    return entries


def record_run(out: Path, run_info: dict) -> None:
    """Write `run.json`, or refuse a folder that holds a run with other settings (the same settings resume)."""
    info_path = Path(out) / "run.json"
    if info_path.exists():
        previous = json.loads(info_path.read_text())
        if previous != run_info:
            raise SystemExit(f"{out} holds a run with other settings ({previous}); use another --out")
    else:
        atomic_write_json(info_path, run_info, default=float)
