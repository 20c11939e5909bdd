"""`rapid report`: one markdown report (+ PNG figures) from a folder of results.

    rapid report --results RESULTS --out OUT [--title "RAPiD on the synthetic test split"] [--reference SHIPPED]

`RESULTS` may hold any of (a missing part is one "not run" line, a corrupt file is an error naming it):
- `sim/<name>/` — `rapid simulate` output folders (`run.json`, `results.parquet`);
- `bench/latency.json` — `rapid bench latency --json`;
- `buffer/summary.json` (+ `buffer/rewards.png`) — `rapid build-buffer`;
- `scenes/*.png` — rendered scenario pictures (`rapid_planner.viz.save_scene_png`);
- `diagnose/critic/<name>/diagnose.json` — `rapid diagnose critic` runs, one row each (section 8);
- `diagnose/student/<name>/diagnose.json` (+ `loss_floors.json`) — `rapid diagnose student` runs (section 8);
- `machine.json` — a free-form description of the machine (shown beside the latencies).

Simulation runs that differ only in `options.seed` form one *run group*: its numbers are the mean ± the sample
standard deviation (ddof 1) over the seeds of each run's mean over scenarios (`rapid_planner.sim.simulate.summarize`:
a failed scenario counts 0 in every mean, nuPlan-style; the failures are listed with their errors at the end).
Every paired comparison (RAPiD − teacher, critic − other selection rules, this − reference) gives the difference, its
standard error over scenarios and the smallest difference the set resolves (2 SE), worded "not resolved" inside it.
Runs pair up as non-reactive (agents `log`, NR) and reactive (agents `idm`, R) when everything else in their
`run.json` is equal. RAPiD runs without `options` (older folders) count as the deployment defaults (K = 32, NFE = 2,
critic); selection "none" draws one candidate, so its K is 1 whatever was asked.

`OUT/report.md` links the figures under `OUT/figures/` (written there, or copied there for the buffer histogram and
the scenario pictures), so the folder is self-contained. With `--reference`, section 7 sets every configuration
against the same configuration in another results folder (`make reproduce` against the shipped `results/`). Every
file is written atomically.
"""
from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from rapid_planner import markdown
from rapid_planner.atomic_io import atomic_write, atomic_write_text
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.sim.simulate import (
    FAILED_SCORE,
    METRIC_COLUMNS,
    SHORT,
    TIMING_FILE,
    failure_lines,
    is_finished,
    read_timing,
    scenario_value,
    summarize,
)
from rapid_planner.figures import pyplot, save_figure

PathLike = Union[str, "os.PathLike[str]"]
PLANNERS = ("log_replay", "idm", "teacher", "rapid")
AGENTS = {"log": "NR", "idm": "R"}  # run.json agents → table label (non-reactive / reactive)
# Table columns: CLS first, then nuPlan's metrics in their aggregator order.
COLUMNS = ["score"] + [c for c in METRIC_COLUMNS if c != "score"]
RAPID_DEFAULTS = {name: getattr(DeployConfig(), name) for name in ("num_candidates", "nfe", "selection")}  # deployed
STAGES = [("features", "features"), ("normalize", "normalize"), ("encoder", "encoder"),
          ("sampler", "decoder (sampler)"), ("critic", "critic"), ("total", "model (total)"),
          ("step", "complete step (features + model)")]
STACKED_STAGES = ("features", "normalize", "encoder", "sampler", "critic")  # the parts of `step`
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DASH = "–"
NEGLIGIBLE_CLS = 0.01  # a CLS difference below one point counts as agreement whatever its standard error
RESOLVING_SE = 2.0  # a paired difference is resolved when its |mean| exceeds this many standard errors
RESOLUTION_HEADER = ["scenarios", "paired difference ± SE", "resolvable (2 SE)", "verdict"]  # `resolution_cells`


class ReportError(RuntimeError):
    """A results file is unreadable or not in the expected format (the message names the file)."""


# ------------------------------------------------------------------------------------------------ reading
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ReportError(f"{path}: not readable as JSON ({error})") from error


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_png(path: Path) -> bytes:
    data = path.read_bytes()
    if not data.startswith(PNG_SIGNATURE):
        raise ReportError(f"{path}: not a PNG file (bad signature)")
    return data


@dataclass
class SimRun:
    """One `rapid simulate` output folder."""

    name: str  # folder name under sim/
    planner: str  # log_replay | idm | teacher | rapid
    agents: str  # log (non-reactive) | idm (reactive)
    seed: Optional[int]  # options.seed, None for planners without one
    label: str  # run.json label ("" when none)
    options: Dict[str, Any]  # options without the seed (RAPiD: num_candidates, nfe, selection filled in)
    config_key: str  # canonical JSON of run.json without agents and seed: equal keys differ only in those
    summary: Dict[str, float]  # `summarize` of its results.parquet rows (a failed scenario counts 0)
    scores: Dict[str, float] = field(default_factory=dict)  # scenario token → CLS (a failed scenario: 0)
    failures: List[str] = field(default_factory=list)  # one markdown line per failed scenario (token, type, error)
    match_key: str = ""  # config_key without the checkpoint paths: the same configuration in another results folder
    wall_s: Optional[float] = None  # summed wall time of its `rapid simulate` invocations (timing.json; None: unrecorded)


def _normalised_options(planner: str, options: Dict[str, Any]) -> Dict[str, Any]:
    out = {k: v for k, v in options.items() if k != "seed"}
    if planner == "rapid":
        out = {**RAPID_DEFAULTS, **out}
        out["num_candidates"] = 1 if out["selection"] == "none" else int(out["num_candidates"])
        out["nfe"] = int(out["nfe"])
    return out


def read_sim_run(folder: Path) -> Optional[SimRun]:
    """Read one simulate folder; None when it has no results.parquet yet (not finished)."""
    import pandas as pd

    info_path, results_path = folder / "run.json", folder / "results.parquet"
    if not info_path.exists():
        raise ReportError(f"{folder}: no run.json (not a `rapid simulate` output folder)")
    info = _read_json(info_path)
    if not isinstance(info, dict):
        raise ReportError(f"{info_path}: expected an object, got {type(info).__name__}")
    if info.get("planner") not in PLANNERS or info.get("agents") not in AGENTS:
        raise ReportError(f"{info_path}: needs planner in {PLANNERS} and agents in {tuple(AGENTS)}, got planner "
                          f"{info.get('planner')!r}, agents {info.get('agents')!r}")
    options = info.get("options") or {}
    if not isinstance(options, dict):
        raise ReportError(f"{info_path}: options must be an object, got {options!r}")
    if not results_path.exists():
        return None
    try:
        frame = pd.read_parquet(results_path)
    except Exception as error:  # pyarrow raises several types for a damaged file
        raise ReportError(f"{results_path}: not a readable parquet file ({type(error).__name__}: {error})") from error
    if len(frame) and "status" not in frame.columns:
        raise ReportError(f"{results_path}: no 'status' column")
    records = frame.to_dict("records")
    if any(r.get("status") == "ok" for r in records):
        missing = [c for c in METRIC_COLUMNS + ["steps", "simulation_s", "planner_ms_mean"] if c not in frame.columns]
        if missing:
            raise ReportError(f"{results_path}: missing columns {missing}")
    planner = info["planner"]
    normalised = _normalised_options(planner, options)
    key_info = {k: v for k, v in info.items() if k not in ("agents", "options")}
    key_info["options"] = normalised
    match_info = {k: v for k, v in key_info.items() if k not in ("checkpoint", "checkpoints")}
    seed = options.get("seed")
    return SimRun(name=folder.name, planner=planner, agents=info["agents"],
                  seed=None if seed is None else int(seed), label=str(info.get("label") or ""),
                  options=normalised, config_key=json.dumps(key_info, sort_keys=True, default=str),
                  match_key=json.dumps(match_info, sort_keys=True, default=str),
                  summary=summarize(records),
                  scores={str(r["token"]): scenario_value(r, "score") for r in records
                          if "token" in r and (not is_finished(r) or _is_number(r.get("score")))},
                  failures=failure_lines(records), wall_s=_wall_s(folder / TIMING_FILE))


def _wall_s(path: Path) -> Optional[float]:
    """The summed wall time of a run folder's timing.json, None without one."""
    try:
        entries = read_timing(path)
    except SystemExit as error:
        raise ReportError(str(error)) from None
    return sum(float(e["wall_s"]) for e in entries) if entries else None


@dataclass
class RunGroup:
    """Runs of one configuration and one agent mode that differ only in their seed."""

    runs: List[SimRun]  # the runs, seed order

    @property
    def n(self) -> int:
        return len(self.runs)

    def stat(self, column: str) -> Tuple[float, float]:
        """(mean, sample std) over the runs of their per-run value; std is nan for one run."""
        values = np.array([r.summary[column] for r in self.runs], dtype=float)
        std = float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")
        return float(np.mean(values)), std

    def counts(self, column: str) -> str:
        """An integer column of the summaries: one number when equal over the runs, else each one."""
        values = [int(r.summary[column]) for r in self.runs]
        return str(values[0]) if len(set(values)) == 1 else "/".join(str(v) for v in values)

    def seeds(self) -> str:
        return ", ".join(DASH if r.seed is None else str(r.seed) for r in self.runs)

    def folders(self) -> str:
        return ", ".join(r.name for r in self.runs)


@dataclass
class Config:
    """One planner configuration (everything in run.json but agents and seed), with its NR and R run groups."""

    planner: str  # log_replay | idm | teacher | rapid
    label: str  # run label ("" when none)
    options: Dict[str, Any]  # normalised options (no seed)
    match_key: str = ""  # SimRun.match_key of its runs (equal across results folders made with other checkpoints)
    groups: Dict[str, RunGroup] = field(default_factory=dict)  # agents (log | idm) → run group

    @property
    def k(self) -> Optional[int]:
        return self.options.get("num_candidates")

    @property
    def nfe(self) -> Optional[int]:
        return self.options.get("nfe")

    @property
    def selection(self) -> Optional[str]:
        return self.options.get("selection")

    def folders(self) -> str:
        return "; ".join(g.folders() for g in self.groups.values())


def read_sim(sim_dir: Path) -> Tuple[List[Config], List[SimRun], List[str]]:
    """All simulate folders under `sim_dir` → (configurations, runs, notes on skipped folders)."""
    runs, notes = [], []
    for folder in sorted(p for p in sim_dir.iterdir() if p.is_dir()):
        run = read_sim_run(folder)
        if run is None:
            notes.append(f"`{folder.name}`: no results.parquet (not finished), skipped")
        else:
            runs.append(run)
    configs: Dict[str, Config] = {}
    for run in runs:
        config = configs.setdefault(run.config_key, Config(run.planner, run.label, run.options, run.match_key))
        config.groups.setdefault(run.agents, RunGroup([])).runs.append(run)
    for config in configs.values():
        for group in config.groups.values():
            group.runs.sort(key=lambda r: (r.seed is None, r.seed if r.seed is not None else 0, r.name))
    return list(configs.values()), runs, notes


def _int_keys(mapping: Any, path: Path, key: str) -> Dict[int, Any]:
    if mapping is None:
        return {}
    if not isinstance(mapping, dict):
        raise ReportError(f"{path}: {key} must be an object, got {type(mapping).__name__}")
    try:
        return {int(k): v for k, v in mapping.items()}
    except ValueError as error:
        raise ReportError(f"{path}: {key} keys must be integers ({error})") from error


def read_latency(path: Path) -> Dict[str, Any]:
    """bench/latency.json with its integer keys restored (nfe_sampler_ms, k_sweep_ms)."""
    data = _read_json(path)
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected an object")
    for side in ("teacher", "rapid"):
        stages = data.get(side)
        if not isinstance(stages, dict) or not all(_is_number(v) for v in stages.values()):
            raise ReportError(f"{path}: '{side}' must be an object of stage → ms")
    data = dict(data)
    data["nfe_sampler_ms"] = _int_keys(data.get("nfe_sampler_ms"), path, "nfe_sampler_ms")
    data["k_sweep_ms"] = _int_keys(data.get("k_sweep_ms"), path, "k_sweep_ms")
    if not all(_is_number(v) for v in data["nfe_sampler_ms"].values()):
        raise ReportError(f"{path}: nfe_sampler_ms must map NFE → ms")
    if not all(isinstance(v, dict) and all(_is_number(x) for x in v.values()) for v in data["k_sweep_ms"].values()):
        raise ReportError(f"{path}: k_sweep_ms must map K → {{sampler, critic, total}} ms")
    for key in ("ratio_step", "ratio_model", "ratio_decoder"):
        if data.get(key) is not None and not _is_number(data[key]):
            raise ReportError(f"{path}: {key} must be a number, got {data[key]!r}")
    return data


def read_buffer_summary(path: Path) -> Dict[str, Any]:
    """buffer/summary.json of `rapid build-buffer`."""
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("per_source"), dict):
        raise ReportError(f"{path}: expected an object with 'per_source'")
    numeric = ("count", "reward_mean", "reward_min", "reward_median", "fraction_zero")
    for name, stats in data["per_source"].items():
        if not isinstance(stats, dict) or "count" not in stats or "reward_mean" not in stats:
            raise ReportError(f"{path}: per_source[{name!r}] needs count and reward_mean")
        bad = [k for k in numeric if k in stats and not _is_number(stats[k])]
        subs = stats.get("subscore_means") or {}
        if bad or not isinstance(subs, dict) or not all(_is_number(v) for v in subs.values()):
            raise ReportError(f"{path}: per_source[{name!r}] has non-numeric values ({bad or 'subscore_means'})")
    return data


# ------------------------------------------------------------------------------------------------ formatting
def _num(value: Any, digits: int = 4) -> str:
    if value is None:
        return DASH
    value = float(value)
    return DASH if math.isnan(value) else f"{value:.{digits}f}"


def _mean_std(group: Optional[RunGroup], column: str, digits: int = 4) -> str:
    if group is None:
        return "not run"
    mean, std = group.stat(column)
    if math.isnan(mean):
        return DASH
    return f"{mean:.{digits}f}" + ("" if math.isnan(std) else f" ± {std:.{digits}f}")


def _cls_cell(group: Optional[RunGroup]) -> str:
    cell = _mean_std(group, "score")
    return cell + (f" (n={group.n})" if group is not None and group.n > 1 else "")


_table = markdown.table


def _rapid_name(config: Config) -> str:
    return f"RAPiD (K={config.k}, NFE={config.nfe}, {config.selection})"


def _row_name(c: Config) -> str:
    """A configuration's row name in every table: the planner (RAPiD with K, NFE, selection), then its label."""
    base = {"teacher": "teacher", "log_replay": "log replay", "idm": "IDM"}.get(c.planner)
    name = base if base else _rapid_name(c)
    return f"{name} ({c.label})" if c.label else name


def _named(configs: Sequence[Config], name: Callable[[Config], str]) -> List[Tuple[str, Config]]:
    """(row name, config), the folders appended where two rows would carry the same name."""
    names = [name(c) for c in configs]
    return [(n if names.count(n) == 1 else f"{n} [{c.folders()}]", c) for n, c in zip(names, configs)]


# ------------------------------------------------------------------------------------------------ figures
def plot_cls_vs_k(rows: Sequence[Tuple[int, Config]], path: Path) -> Path:
    """CLS against K (log scale), NR and R, error bars = std over seeds."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for agents, tag in AGENTS.items():
        pts = [(k, *c.groups[agents].stat("score")) for k, c in rows if agents in c.groups]
        if pts:
            ks, means, stds = (np.array(v, dtype=float) for v in zip(*pts))
            ax.errorbar(ks, means, yerr=np.nan_to_num(stds), marker="o", capsize=3, label=tag)
    ax.set_xscale("log", base=2)
    ks = sorted({k for k, _ in rows})
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.minorticks_off()
    ax.set_xlabel("K (candidates per step)")
    ax.set_ylabel("CLS")
    ax.set_title("RAPiD best-of-K (critic selection, NFE 2)")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def plot_submetric_bars(pairs: Sequence[Tuple[str, Config]], path: Path) -> Path:
    """Grouped bars of the closed-loop metric means per planner, one panel per agent mode."""
    plt = pyplot()
    columns = [c for c in METRIC_COLUMNS if c != "score"] + ["score"]
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.0), sharey=True)
    x = np.arange(len(columns))
    width = 0.8 / max(len(pairs), 1)
    for ax, (agents, tag) in zip(axes, AGENTS.items()):
        for i, (name, config) in enumerate(pairs):
            group = config.groups.get(agents)
            if group is None:
                continue
            stats = [group.stat(c) for c in columns]
            ax.bar(x + (i - (len(pairs) - 1) / 2) * width, [m for m, _ in stats], width,
                   yerr=[0.0 if math.isnan(s) else s for _, s in stats], capsize=2, label=name)
        ax.set_xticks(x, [SHORT[c] for c in columns])
        ax.set_ylim(0.0, 1.05)
        ax.set_title({"NR": "non-reactive (log agents)", "R": "reactive (IDM agents)"}[tag])
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("mean over scenarios")
    axes[0].legend(loc="lower left", fontsize=8)
    return save_figure(fig, path)


def plot_latency_stack(latency: Dict[str, Any], path: Path) -> Path:
    """Horizontal stacked bars: the stages of one teacher and one RAPiD step (ms)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 3.2))
    sides = [("teacher", "teacher"), ("rapid", "RAPiD")]
    left = np.zeros(len(sides))
    for stage in STACKED_STAGES:
        values = np.array([float(latency[s].get(stage, 0.0)) for s, _ in sides])
        if values.any():
            ax.barh([n for _, n in sides], values, left=left, label=stage)
            left += values
    for i, total in enumerate(left):
        ax.text(total, i, f" {total:.1f} ms", va="center", fontsize=8)
    ax.set_xlim(0.0, 1.15 * max(float(left.max()), 1e-9))
    ax.invert_yaxis()
    ax.set_xlabel("ms per planning step (median)")
    ax.set_title(f"Latency per stage ({latency.get('device', 'unknown device')})")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.3), fontsize=8, ncol=len(STACKED_STAGES), frameon=False)
    return save_figure(fig, path)


def _copy_png(source: Path, target: Path) -> Path:
    data = _check_png(source)
    return atomic_write(target, lambda f: f.write(data))


# ------------------------------------------------------------------------------------------------ sections
class _Report:
    """Accumulates the markdown lines and the figures of one report."""

    def __init__(self, results: Path, out: Path) -> None:
        self.results, self.out, self.figures = results, out, out / "figures"
        self.lines: List[str] = []
        self.written: List[Path] = []

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def figure(self, path: Path, caption: str) -> None:
        self.written.append(path)
        self.add(f"![{caption}]({path.relative_to(self.out).as_posix()})", "")


def evaluation_labels(configs: Sequence[Config]) -> set:
    """Labels a teacher run carries: they name an evaluation set (e.g. a wider scenario selection), not a variant, so
    RAPiD runs with such a label belong in the main table, next to the teacher with the same label."""
    return {c.label for c in configs if c.planner == "teacher" and c.label}


def _is_main_rapid(c: Config, eval_labels: set) -> bool:
    return (c.planner == "rapid" and (not c.label or c.label in eval_labels) and c.k == 32 and c.nfe == 2
            and c.selection == "critic")


def _main_rows(configs: Sequence[Config]) -> List[Tuple[str, List[Config]]]:
    """The rows of the main table: teacher, RAPiD at its deployment setting, log replay, IDM."""
    def of_planner(planner: str) -> List[Config]:
        return [c for c in configs if c.planner == planner]

    eval_labels = evaluation_labels(configs)
    rapid = [c for c in configs if _is_main_rapid(c, eval_labels)]
    return [("teacher", of_planner("teacher"), _row_name),
            ("RAPiD (K=32, NFE=2, critic)", rapid, _row_name),
            ("log replay", of_planner("log_replay"), _row_name),
            ("IDM", of_planner("idm"), _row_name)]


def section_closed_loop(rep: _Report, configs: Sequence[Config]) -> None:
    rep.add("## 1. Closed loop", "")
    if not configs:
        rep.add("Closed-loop simulation: not run (no `sim/<name>/results.parquet`).", "")
        return
    rows_by_kind = _main_rows(configs)
    rep.add("Means over all scenarios of a run; a failed scenario counts as 0 in every column, CLS included "
            "(nuPlan-style), and the `failed` column counts them (listed at the end).", "")
    header = ["planner"] + [SHORT[c] for c in COLUMNS] + ["scenarios", "failed", "seeds"]
    noisy: List[str] = []
    for agents, tag in AGENTS.items():
        rows = []
        for kind, matches, name in rows_by_kind:
            present = [c for c in matches if agents in c.groups]
            if not present:
                rows.append([kind, "not run"] + [DASH] * (len(header) - 2))
            for row_name, config in _named(present, name):
                group = config.groups[agents]
                rows.append([row_name] + [_mean_std(group, c) for c in COLUMNS]
                            + [group.counts("scenarios"), group.counts("failed"), str(group.n)])
                if group.n > 1:
                    noisy.append(f"- {row_name}, {tag}: mean ± sample std (ddof 1) over {group.n} seeds "
                                 f"({group.seeds()}) of each seed's mean over scenarios")
        title = "Non-reactive agents (log replay of the other agents), NR" if agents == "log" else \
            "Reactive agents (IDM), R"
        rep.add(f"### {title}", "", *_table(header, rows), "")
    rep.add("Seed noise:" if noisy else "Seed noise: every row is a single run (one seed).", *noisy, "")
    rep.add("### CLS, NR and R side by side", "")
    rows = []
    for kind, matches, name in rows_by_kind:
        if not matches:
            rows.append([kind, "not run", "not run"])
        for row_name, config in _named(matches, name):
            rows.append([row_name, _cls_cell(config.groups.get("log")), _cls_cell(config.groups.get("idm"))])
    rep.add(*_table(["planner", "CLS NR", "CLS R"], rows), "")
    section_paired(rep, configs)


def paired_difference(a: RunGroup, b: RunGroup) -> Optional[Dict[str, float]]:
    """a − b over the scenarios both ran (a failed one at CLS 0): each scenario's CLS averaged over a group's seeds
    first. Returns mean, standard error (sample std / sqrt n), n and the counts of scenarios where a is better /
    worse by > 0.01."""
    def per_scenario(group: RunGroup) -> Dict[str, float]:
        values: Dict[str, List[float]] = {}
        for run in group.runs:
            for token, score in run.scores.items():
                values.setdefault(token, []).append(score)
        return {t: float(np.mean(v)) for t, v in values.items()}

    return paired_values(per_scenario(a), per_scenario(b))


def paired_values(a: Mapping[str, float], b: Mapping[str, float]) -> Optional[Dict[str, float]]:
    """a − b over the keys (scenarios) both have: mean, standard error (sample std / sqrt n), n and the counts of
    keys where a is better / worse by > 0.01; None with fewer than 2 common keys."""
    common = sorted(set(a) & set(b))
    if len(common) < 2:
        return None
    d = np.array([a[t] - b[t] for t in common])
    return {"mean": float(d.mean()), "se": float(d.std(ddof=1) / math.sqrt(len(d))), "n": len(d),
            "better": int((d > 0.01).sum()), "worse": int((d < -0.01).sum())}


def resolution_verdict(mean: float, se: float, higher: str, lower: str) -> str:
    """The wording of a paired difference: `higher` / `lower` when |mean| > 2 SE (`RESOLVING_SE`), else "not
    resolved" (the evaluation set cannot tell the two apart)."""
    if math.isnan(mean) or math.isnan(se) or abs(mean) <= RESOLVING_SE * se:
        return "not resolved"
    return higher if mean > 0 else lower


def resolution_cells(paired: Optional[Dict[str, float]], higher: str, lower: str) -> List[str]:
    """The `RESOLUTION_HEADER` cells of one comparison (`paired_difference`): scenarios, the paired difference ± its
    standard error over scenarios, the smallest difference the set resolves (2 SE) and `resolution_verdict`."""
    if paired is None:
        return [DASH, DASH, DASH, "fewer than 2 common scenarios"]
    mean, se = paired["mean"], paired["se"]
    return [str(paired["n"]), f"{mean:+.4f} ± {se:.4f}", f"{RESOLVING_SE * se:.4f}",
            resolution_verdict(mean, se, higher, lower)]


def section_paired(rep: _Report, configs: Sequence[Config]) -> None:
    """RAPiD − teacher per scenario, for every main RAPiD configuration and the teacher of the same label."""
    eval_labels = evaluation_labels(configs)
    rows = []
    for rapid in (c for c in configs if _is_main_rapid(c, eval_labels)):
        teacher = next((c for c in configs if c.planner == "teacher" and c.label == rapid.label), None)
        if teacher is None:
            continue
        for agents, tag in AGENTS.items():
            if agents not in rapid.groups or agents not in teacher.groups:
                continue
            p = paired_difference(rapid.groups[agents], teacher.groups[agents])
            if p is None:
                continue
            rows.append([rapid.label or "main", tag, *resolution_cells(p, "RAPiD better", "RAPiD worse"),
                         f"{p['better']} / {p['worse']} / {p['n'] - p['better'] - p['worse']}"])
    if rows:
        rep.add("### RAPiD − teacher, paired over scenarios", "",
                "Each scenario's CLS averaged over the seeds (a failed scenario counts 0), then RAPiD minus teacher; "
                "± is the standard error over scenarios (sample std / √n), the scenario noise that seed std does not "
                f"show. The set resolves differences above {RESOLVING_SE:g} SE; a smaller one is *not resolved*.", "",
                *_table(["evaluation set", "agents", *RESOLUTION_HEADER, "RAPiD better / worse / tie"], rows), "")


def _ablation_table(rep: _Report, title: str, rows: Sequence[Tuple[str, Config]], extra_header: Sequence[str],
                    extra: Callable[[Config], Sequence[str]], missing: str) -> None:
    rep.add(f"### {title}", "")
    if not rows:
        rep.add(f"{title}: not run ({missing}).", "")
        return
    table = [[name, _cls_cell(c.groups.get("log")), _cls_cell(c.groups.get("idm")), *extra(c)] for name, c in rows]
    rep.add(*_table(["run", "CLS NR", "CLS R", *extra_header], table), "")


def section_ablations(rep: _Report, configs: Sequence[Config], latency: Optional[Dict[str, Any]]) -> None:
    rep.add("## 2. Ablations (RAPiD)", "")
    rapid = [c for c in configs if c.planner == "rapid"]
    if not rapid:
        rep.add("RAPiD ablations: not run (no RAPiD simulation runs).", "")
        return
    plain = [c for c in rapid if not c.label]
    nfe_ms = (latency or {}).get("nfe_sampler_ms", {})
    k_ms = (latency or {}).get("k_sweep_ms", {})

    best_of_k = sorted((c for c in plain if c.selection == "critic" and c.nfe == 2), key=lambda c: c.k)

    def k_latency(c: Config) -> List[str]:
        sweep = k_ms.get(c.k)
        return [f"{_num(sweep.get('sampler'), 2)} + {_num(sweep.get('critic'), 2)}" if sweep else DASH]

    _ablation_table(rep, "Best-of-K (critic selection, NFE 2)", _named(best_of_k, lambda c: f"K={c.k}"),
                    ["sampler + critic ms (bench)"], k_latency, "no RAPiD runs with selection critic and NFE 2")
    if best_of_k:
        path = plot_cls_vs_k([(c.k, c) for c in best_of_k], rep.figures / "cls_vs_k.png")
        rep.figure(path, "CLS vs K")

    order = {"none": 0, "random": 1, "critic": 2}
    selection = sorted((c for c in plain if c.nfe == 2 and (c.selection == "none" or c.k == 32)),
                       key=lambda c: order.get(c.selection, 3))
    _ablation_table(rep, "Selection rule (K=32, NFE 2)",
                    _named(selection, lambda c: f"{c.selection}" + (" (K=1)" if c.selection == "none" else "")),
                    [], lambda c: [], "no RAPiD runs at K 32 and NFE 2")
    section_selection_paired(rep, selection)

    nfe = sorted((c for c in plain if c.k == 32 and c.selection == "critic"), key=lambda c: c.nfe)
    _ablation_table(rep, "Student calls NFE (K=32, critic)", _named(nfe, lambda c: f"NFE={c.nfe}"),
                    ["decoder ms (bench)"], lambda c: [_num(nfe_ms.get(c.nfe), 2)],
                    "no RAPiD runs at K 32 with critic selection")

    eval_labels = evaluation_labels(configs)
    variants = sorted((c for c in rapid if c.label and c.label not in eval_labels),
                      key=lambda c: (c.label, c.k, c.nfe, c.selection))
    reference = [c for c in plain if c.k == 32 and c.nfe == 2 and c.selection == "critic"]
    rows = _named(reference, lambda c: "reference (no label)") + _named(variants, lambda c: c.label) \
        if variants else []
    _ablation_table(rep, "Student variants (by run label)", rows, ["K", "NFE", "selection"],
                    lambda c: [str(c.k), str(c.nfe), str(c.selection)], "no labelled RAPiD runs")


def section_selection_paired(rep: _Report, selection: Sequence[Config]) -> None:
    """Critic selection − each other selection rule (random of K, none), paired over scenarios, NR and R."""
    critics = [c for c in selection if c.selection == "critic"]
    others = [c for c in selection if c.selection != "critic"]
    rows = []
    for (critic_name, critic), (other_name, other) in ((a, b) for a in _named(critics, lambda c: "critic")
                                                        for b in _named(others, lambda c: str(c.selection))):
        for agents, tag in AGENTS.items():
            if agents in critic.groups and agents in other.groups:
                p = paired_difference(critic.groups[agents], other.groups[agents])
                rows.append([f"{critic_name} − {other_name}", tag,
                             *resolution_cells(p, "critic better", "critic worse")])
    if rows:
        rep.add("### Selection rule, paired over scenarios", "",
                "Each scenario's CLS averaged over the seeds (a failed scenario counts 0), then critic minus the other "
                f"rule; the set resolves differences above {RESOLVING_SE:g} SE.", "",
                *_table(["comparison", "agents", *RESOLUTION_HEADER], rows), "")


def section_submetrics(rep: _Report, configs: Sequence[Config]) -> None:
    rep.add("## 3. PDM sub-metrics: teacher vs RAPiD", "")
    teacher = [c for c in configs if c.planner == "teacher" and not c.label]
    rapid = [c for c in configs if c.planner == "rapid" and not c.label and c.k == 32 and c.nfe == 2
             and c.selection == "critic"]
    pairs = _named(teacher, lambda c: "teacher") + _named(rapid, _rapid_name)
    if not pairs:
        rep.add("Sub-metric comparison: not run (no teacher or RAPiD K=32 NFE=2 runs).", "")
        return
    path = plot_submetric_bars(pairs, rep.figures / "submetrics.png")
    rep.add("Means over scenarios of each closed-loop metric (error bars: std over seeds; numbers in section 1).", "")
    rep.figure(path, "closed-loop metric means, teacher vs RAPiD")


def section_buffer(rep: _Report) -> None:
    rep.add("## 4. Replay buffer", "")
    path = rep.results / "buffer" / "summary.json"
    if not path.exists():
        rep.add("Replay buffer: not run (no `buffer/summary.json`).", "")
        return
    summary = read_buffer_summary(path)
    facts = [f"{summary[k]:,}" if isinstance(summary.get(k), int) else DASH for k in ("transitions", "scenarios")]
    rep.add(f"{facts[0]} transitions from {facts[1]} scenarios; "
            f"{_num(summary.get('bytes_per_transition'), 0)} bytes per transition "
            f"(state {summary.get('state_dim', DASH)} × {summary.get('state_dtype', DASH)}).", "")
    rows = [[name, f"{int(s['count']):,}", _num(s.get("reward_mean")), _num(s.get("reward_median")),
             _num(s.get("reward_min")), _num(s.get("fraction_zero"))] for name, s in summary["per_source"].items()]
    rep.add(*_table(["source", "transitions", "reward mean", "median", "min", "fraction r = 0"], rows), "")
    subs = sorted({k for s in summary["per_source"].values() for k in (s.get("subscore_means") or {})})
    if subs:
        rows = [[name] + [_num((s.get("subscore_means") or {}).get(k)) for k in subs]
                for name, s in summary["per_source"].items()]
        rep.add("Sub-score means per source:", "", *_table(["source"] + subs, rows), "")
    png = rep.results / "buffer" / "rewards.png"
    if png.exists():
        rep.figure(_copy_png(png, rep.figures / "buffer_rewards.png"), "replay buffer rewards per source")
    else:
        rep.add("Reward histogram: not run (no `buffer/rewards.png`).", "")


def _machine_lines(machine: Any) -> List[str]:
    if isinstance(machine, dict):
        return [f"- {k}: {v if not isinstance(v, (dict, list)) else json.dumps(v)}" for k, v in machine.items()]
    if isinstance(machine, list):
        return [f"- {v}" for v in machine]
    return [str(machine)]


def section_latency(rep: _Report, latency: Optional[Dict[str, Any]]) -> None:
    rep.add("## 5. Latency", "")
    machine_path = rep.results / "machine.json"
    if machine_path.exists():
        rep.add("Machine:", "", *_machine_lines(_read_json(machine_path)), "")
    if latency is None:
        rep.add("Latency benchmark: not run (no `bench/latency.json`).", "")
        return
    teacher, rapid = latency["teacher"], latency["rapid"]
    rep.add(f"`rapid bench latency` on {latency.get('device', 'an unknown device')}; medians, ms per planning step "
            "(RAPiD at the benchmark's main setting, by default K=32, NFE=2, critic).", "")
    rows = [[label, _num(teacher.get(stage), 2), _num(rapid.get(stage), 2)] for stage, label in STAGES
            if stage in teacher or stage in rapid]
    rep.add(*_table(["stage", "teacher ms", "RAPiD ms"], rows), "")
    ratios = [(k, text) for k, text in (("ratio_step", "complete step"), ("ratio_model", "model only"),
                                        ("ratio_decoder", "decoder only")) if latency.get(k) is not None]
    if ratios:
        rep.add("Teacher / RAPiD: " + "; ".join(f"{text} {_num(latency[k], 2)}×" for k, text in ratios) + ".", "")
    if latency["nfe_sampler_ms"]:
        rows = [[str(n), _num(v, 2)] for n, v in sorted(latency["nfe_sampler_ms"].items())]
        rep.add("Decoder (sampler) by NFE, K=32:", "", *_table(["NFE", "decoder ms"], rows), "")
    if latency["k_sweep_ms"]:
        rows = [[str(k), _num(v.get("sampler"), 2), _num(v.get("critic"), 2), _num(v.get("total"), 2)]
                for k, v in sorted(latency["k_sweep_ms"].items())]
        rep.add("K sweep, NFE=2:", "", *_table(["K", "sampler ms", "critic ms", "model ms"], rows), "")
    rep.figure(plot_latency_stack(latency, rep.figures / "latency_stages.png"), "latency per stage")


def section_scenes(rep: _Report) -> None:
    rep.add("## 6. Scenario pictures", "")
    folder = rep.results / "scenes"
    pictures = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not pictures:
        rep.add("Scenario pictures: not run (no `scenes/*.png`).", "")
        return
    for png in pictures:
        rep.add(f"**{png.stem}**", "")
        rep.figure(_copy_png(png, rep.figures / "scenes" / png.name), png.stem)


def _diagnosis(path: Path, keys: Sequence[str]) -> Dict[str, Any]:
    d = _read_json(path)
    missing = [k for k in keys if not isinstance(d, dict) or k not in d]
    if missing:
        raise ReportError(f"{path}: not a `rapid diagnose` output (missing {', '.join(missing)})")
    return d


def section_diagnostics(rep: _Report) -> None:
    """Section 8: every `rapid diagnose critic` and `rapid diagnose student` run under `diagnose/`, side by side."""
    from rapid_planner.diagnostics import critic_ranking, student_comparison
    from rapid_planner.geometry.plan_perturbations import PERTURBATIONS

    rep.add("## 8. The learned parts, diagnosed (`rapid diagnose`)", "")
    root = rep.results / "diagnose"
    critics = sorted((root / "critic").glob("*/diagnose.json")) if (root / "critic").is_dir() else []
    students = sorted((root / "student").glob("*/diagnose.json")) if (root / "student").is_dir() else []
    if not critics:
        rep.add("Critic ranking: not run (no `diagnose/critic/*/diagnose.json`).", "")
    else:
        runs = [(p.parent.name, _diagnosis(p, ("config", "summary"))) for p in critics]
        try:
            rows = [critic_ranking.summary_row(f"`{name}`", d["summary"]) for name, d in runs]
        except (KeyError, TypeError) as exc:
            raise ReportError(f"{root / 'critic'}: a diagnose.json lacks the summary field {exc}") from exc
        first = runs[0][1]
        full = first.get("full_size", int(first["config"].get("num_samples", 32)) + 2 + 2 * len(PERTURBATIONS))
        rep.add("### The critic's within-state ranking", "", critic_ranking.explanation(full), "",
                *critic_ranking.summary_header("critic"), *rows, "")
        rep.add(*[f"- `{name}`: critic `{d.get('source', {}).get('critic', DASH)}`, student "
                  f"`{d.get('source', {}).get('student', DASH)}`, {d['summary'].get('scenes', DASH)} scenes of "
                  f"`{d.get('source', {}).get('data_root', DASH)}` split {d['config'].get('split', DASH)}"
                  for name, d in runs], "")
        reference = next((r for r in runs if r[0] == "bundle"), runs[0])
        picked = {name: {r["scenario_token"]: float(r["pdm_picked"]) for r in d.get("rows", [])
                         if "scenario_token" in r and "pdm_picked" in r} for name, d in runs}
        rows = [[f"`{name}` − `{reference[0]}`", *resolution_cells(paired_values(picked[name], picked[reference[0]]),
                                                                   f"`{name}` picks better", f"`{name}` picks worse")]
                for name, _ in runs if name != reference[0]]
        if rows:
            rep.add("PDM score of the critic's pick among the deployed candidates, paired over the scenes both "
                    "diagnosed:", "", *_table(["critics"] + RESOLUTION_HEADER, rows), "")
    section_teacher_diversity(rep, root / "teacher")
    if not students:
        rep.add("Student: not run (no `diagnose/student/*/diagnose.json`).", "")
        return
    runs = [(p.parent.name, _diagnosis(p, ("rows",))) for p in students]
    try:
        rows = student_comparison.sampler_rows(runs)
    except (KeyError, TypeError, ZeroDivisionError) as exc:
        raise ReportError(f"{root / 'student'}: a diagnose.json lacks the per-scene field {exc}") from exc
    rep.add("### The student's plans (open loop, the same scenes in every run)", "",
            *_table(student_comparison.SAMPLER_HEADER, rows), "")
    floors = [(p.parent.name, _diagnosis(p.parent / "loss_floors.json", ("fit",))) for p in students
              if (p.parent / "loss_floors.json").exists()]
    if floors:
        rep.add("### Distillation losses beside their noise floors", "",
                *_table(student_comparison.FLOOR_HEADER, student_comparison.floor_rows(floors)), "")


TEACHER_DIVERSITY_HEADER = ["run", "scenes of", "sampler", "scenes", "spread (m)", "oracle gain (PDM)",
                            "mean / best PDM", "path / stop / junction disagreement", "ADE / minADE (m)"]


def section_teacher_diversity(rep: _Report, root: Path) -> None:
    """Every `rapid diagnose teacher` run under `diagnose/teacher/`: spread, oracle gain and manoeuvre disagreement
    of K samples per scene, per noise scale (issue 14's diversity table)."""
    runs = sorted(root.glob("*/diagnose.json")) if root.is_dir() else []
    if not runs:
        rep.add("Teacher diversity: not run (no `diagnose/teacher/*/diagnose.json`).", "")
        return

    def cell(summary: Mapping[str, Any], key: str, se: bool = True) -> str:
        v = summary.get(key)
        if not isinstance(v, dict) or "mean" not in v:
            return DASH
        return f"{v['mean']:.3f} ± {v.get('se', 0.0):.3f}" if se else f"{v['mean']:.3f}"

    rows = []
    for path in runs:
        d = _diagnosis(path, ("config", "summary"))
        where = f"`{Path(str(d.get('source', {}).get('data_root', DASH))).name}` {d['config'].get('split', DASH)}"
        for sampler, summary in d["summary"].items():
            if not isinstance(summary, dict):
                continue
            scenes = summary.get("spread_m", {}).get("n", DASH) if isinstance(summary.get("spread_m"), dict) else DASH
            rows.append([f"`{path.parent.name}`", where, sampler, str(scenes), cell(summary, "spread_m"),
                         cell(summary, "oracle_gain"),
                         f"{cell(summary, 'score_mean', False)} / {cell(summary, 'score_best', False)}",
                         " / ".join(cell(summary, f"disagree_{k}", False) for k in ("path", "stop", "junction")),
                         f"{cell(summary, 'ade_mean_m', False)} / {cell(summary, 'min_ade_m', False)}"])
    rep.add("### The teacher's diversity (`rapid diagnose teacher`, K samples per scene)", "",
            "Spread: mean distance of the samples of one scene from their mean plan. Oracle gain: PDM of the best "
            "of K minus the mean sample (what best-of-K could win; issue 14's target is ≥ 0.10 at the deployed "
            "noise T = 0.5). Disagreement: the fraction of sample pairs of one scene that choose another path, "
            "stop where the other goes, or another junction exit. Mean ± SE over scenes.", "",
            *_table(TEACHER_DIVERSITY_HEADER, rows), "")


def _reference_order(c: Config, eval_labels: set) -> Tuple[float, str, int, int, str]:
    """Main-table rows first (teacher, RAPiD at deployment, log replay, IDM; labelled evaluation sets after each),
    then the other RAPiD configurations by label, K, NFE and selection."""
    main = {"teacher": 0, "log_replay": 2, "idm": 3}
    if c.planner == "rapid":
        rank = 1 if _is_main_rapid(c, eval_labels) else 4
    else:
        rank = main[c.planner]
    return rank + (0.5 if c.label and rank < 4 else 0), c.label, c.k or 0, c.nfe or 0, str(c.selection)


def section_reference(rep: _Report, configs: Sequence[Config], latency: Optional[Dict[str, Any]],
                      reference: Path) -> None:
    """This results folder against another one made by the same commands (e.g. `make reproduce` against the shipped
    results): configurations are matched on everything in run.json but the checkpoint paths and the seed."""
    rep.add(f"## 7. Against the reference results `{reference.name}`", "")
    ref_configs, ref_runs, _ = read_sim(reference / "sim") if (reference / "sim").is_dir() else ([], [], [])
    by_key = {c.match_key: c for c in ref_configs}
    eval_labels = evaluation_labels(configs)
    rows, within, total = [], 0, 0
    for config in sorted((c for c in configs if c.match_key in by_key), key=lambda c: _reference_order(c, eval_labels)):
        ref = by_key[config.match_key]
        for agents, tag in AGENTS.items():
            if agents not in config.groups or agents not in ref.groups:
                continue
            mine, theirs = config.groups[agents], ref.groups[agents]
            delta = mine.stat("score")[0] - theirs.stat("score")[0]
            paired = paired_difference(mine, theirs)
            se = paired["se"] if paired else float("nan")
            ok = abs(delta) < NEGLIGIBLE_CLS or (not math.isnan(se) and abs(delta) <= 2 * se + 1e-9)
            within += ok
            total += 1
            rows.append([_row_name(config), tag, _cls_cell(theirs), _cls_cell(mine), f"{delta:+.4f}",
                         *resolution_cells(paired, "higher here", "lower here"), "yes" if ok else "no"])
    if not rows:
        rep.add(f"No configuration of this folder was also run in `{reference}` ({len(ref_runs)} runs there).", "")
        return
    rep.add("The same commands and seeds, other checkpoints. Δ = this − reference of the seed means; the paired "
            "difference is the same per scenario (seed means first, a failed scenario counts 0) with its standard "
            f"error over scenarios, resolved when above {RESOLVING_SE:g} SE; "
            f"*within noise* when |Δ| ≤ 2 SE or |Δ| < {NEGLIGIBLE_CLS} (one CLS point). Rows with several seeds also "
            "show the seed std of each side.", "",
            "### Closed loop against the reference, configuration by configuration", "",
            *_table(["planner", "agents", "reference CLS", "this CLS", "Δ", *RESOLUTION_HEADER, "within noise"],
                    rows),
            "", f"{within} of {total} rows within noise.", "")
    lines = []
    ref_latency = reference / "bench" / "latency.json"
    if latency is not None and ref_latency.exists():
        a, b = latency, read_latency(ref_latency)
        for key, text in (("ratio_step", "complete step"), ("ratio_decoder", "decoder only")):
            if a.get(key) is not None and b.get(key) is not None:
                lines.append(f"- teacher / RAPiD latency, {text}: {_num(a[key], 2)}× here, {_num(b[key], 2)}× in the "
                             "reference (random weights: the checkpoints do not change it; the machine's load does)")
    ref_buffer, my_buffer = reference / "buffer" / "summary.json", rep.results / "buffer" / "summary.json"
    if ref_buffer.exists() and my_buffer.exists():
        a, b = read_buffer_summary(my_buffer)["per_source"], read_buffer_summary(ref_buffer)["per_source"]
        for name in sorted(set(a) & set(b)):
            lines.append(f"- replay buffer, {name}: mean reward {_num(a[name]['reward_mean'])} here, "
                         f"{_num(b[name]['reward_mean'])} in the reference ({int(a[name]['count']):,} / "
                         f"{int(b[name]['count']):,} transitions)")
    if lines:
        rep.add(*lines, "")


def section_runs(rep: _Report, runs: Sequence[SimRun], notes: Sequence[str]) -> None:
    rep.add("## Simulation runs read", "")
    if not runs and not notes:
        rep.add("None.", "")
        return
    rows = [[f"`{r.name}`", r.planner, AGENTS[r.agents], DASH if r.seed is None else str(r.seed),
             ", ".join(f"{k}={v}" for k, v in sorted(r.options.items())) or DASH, r.label or DASH,
             str(int(r.summary["scenarios"])), str(int(r.summary["failed"])), _num(r.summary["score"]),
             DASH if r.wall_s is None else f"{r.wall_s / 60:.1f}"] for r in runs]
    if rows:
        rep.add(*_table(["folder", "planner", "agents", "seed", "options", "label", "scenarios", "failed", "CLS",
                         "wall (min)"], rows), "")
        timed = [r.wall_s for r in runs if r.wall_s is not None]
        if timed:
            rep.add(f"Wall time of the {len(timed)} of {len(runs)} runs that recorded it (`timing.json`, summed over "
                    f"each folder's invocations): {sum(timed) / 3600:.2f} h.", "")
    if notes:
        rep.add(*[f"- {n}" for n in notes], "")
    failed = [r for r in runs if r.failures]
    if failed:
        rep.add("### Failed scenarios", "",
                f"Each counts as CLS {FAILED_SCORE:g} (and {FAILED_SCORE:g} in every metric) in every table and paired "
                "difference above; `rapid simulate --retry-failed` runs them again.", "")
        for r in failed:
            rep.add(f"- `{r.name}` ({len(r.failures)} of {int(r.summary['scenarios'])}):",
                    *[f"  {line}" for line in r.failures])
        rep.add("")


# ------------------------------------------------------------------------------------------------ API / CLI
def build_report(results_dir: PathLike, out_dir: PathLike, title: str = "RAPiD results",
                 reference: Optional[PathLike] = None) -> Path:
    """Write `out_dir/report.md` (+ figures under `out_dir/figures/`) from `results_dir`; returns the report path.
    `reference`: another results folder made by the same commands, compared row by row in section 7."""
    return _build(results_dir, out_dir, title, reference)[0]


def _build(results_dir: PathLike, out_dir: PathLike, title: str,
           reference: Optional[PathLike] = None) -> Tuple[Path, List[Path]]:
    """`build_report`, also returning the figures it wrote or copied."""
    results, out = Path(results_dir), Path(out_dir)
    if not results.is_dir():
        raise ReportError(f"{results}: no such results folder")
    if reference is not None and not Path(reference).is_dir():
        raise ReportError(f"{reference}: no such reference results folder")
    sim_dir = results / "sim"
    configs, runs, notes = read_sim(sim_dir) if sim_dir.is_dir() else ([], [], [])
    latency_path = results / "bench" / "latency.json"
    latency = read_latency(latency_path) if latency_path.exists() else None
    rep = _Report(results, out)
    rep.add(f"# {title}", "", f"Generated by `rapid report` from the results folder `{results.name}`: "
            f"{len(runs)} simulation runs, {len(configs)} configurations.", "")
    section_closed_loop(rep, configs)
    section_ablations(rep, configs, latency)
    section_submetrics(rep, configs)
    section_buffer(rep)
    section_latency(rep, latency)
    section_scenes(rep)
    if reference is not None:
        section_reference(rep, configs, latency, Path(reference))
    section_diagnostics(rep)
    section_runs(rep, runs, notes)
    return atomic_write_text(out / "report.md", "\n".join(rep.lines).rstrip() + "\n"), rep.written


def compare_markdown(a_folder: Path, b_folder: Path, by_type: bool = True) -> Tuple[str, Dict[str, Any]]:
    """`rapid compare A B`: the paired CLS difference A − B over the scenarios both ran (a failed scenario at 0), its
    standard error, the smallest difference the set resolves (2 SE) and the verdict, overall and per scenario type.
    Returns (markdown, the numbers as a dict)."""
    import pandas as pd

    runs = []
    for folder in (Path(a_folder), Path(b_folder)):
        run = read_sim_run(folder)
        if run is None:
            raise ReportError(f"{folder}: no results.parquet yet (the run has not finished)")
        runs.append(run)
    a, b = runs
    types: Dict[str, str] = {}
    for folder in (Path(a_folder), Path(b_folder)):
        frame = pd.read_parquet(folder / "results.parquet")
        kinds = frame["scenario_type"] if "scenario_type" in frame.columns else pd.Series([None] * len(frame))
        types.update({str(t): str(k) for t, k in zip(frame["token"], kinds) if isinstance(k, str)})
    names = (a.label or a.name, b.label or b.name)
    higher, lower = f"{names[0]} better", f"{names[1]} better"
    rows = [("all", paired_difference(RunGroup([a]), RunGroup([b])))]
    if by_type:
        for kind in sorted(set(types.values())):
            keep = lambda r: SimRun(**{**r.__dict__, "scores": {t: v for t, v in r.scores.items()  # noqa: E731
                                                                  if types.get(t) == kind}})
            rows.append((kind, paired_difference(RunGroup([keep(a)]), RunGroup([keep(b)]))))
    lines = [f"CLS {names[0]} − {names[1]} ({a_folder} − {b_folder}), paired over scenarios; failures count 0.", "",
             "| scenario type | " + " | ".join(RESOLUTION_HEADER) + " | A better / worse (> 0.01) |",
             "|---|" + "---|" * (len(RESOLUTION_HEADER) + 1)]
    for kind, paired in rows:
        extra = f"{paired['better']} / {paired['worse']}" if paired else DASH
        lines.append(f"| {kind} | " + " | ".join(resolution_cells(paired, higher, lower)) + f" | {extra} |")
    return "\n".join(lines) + "\n", {"a": str(a_folder), "b": str(b_folder), "rows": dict(rows),
                                      "cls": {names[0]: a.summary.get("score"), names[1]: b.summary.get("score")}}


def _compare_cli(args: argparse.Namespace) -> int:
    try:
        text, numbers = compare_markdown(Path(args.a), Path(args.b), by_type=not args.overall)
    except ReportError as error:
        raise SystemExit(f"rapid compare: {error}") from error
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(numbers, indent=1))
    return 0


def _cli(args: argparse.Namespace) -> int:
    try:
        path, figures = _build(args.results, args.out, args.title, args.reference)
    except ReportError as error:
        raise SystemExit(f"rapid report: {error}") from error
    print(f"wrote {path} and {len(figures)} figures under {path.parent / 'figures'}")
    return 0
