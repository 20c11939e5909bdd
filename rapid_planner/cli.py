"""`rapid …` console commands.

The parser is built here, from light modules only (no torch, matplotlib, shapely or pandas at import: `rapid --help`
stays fast): each command's options are generated from its config dataclass (`cli_options`) next to the few options
that are not settings of a stage. The module that implements a command is imported only when that command runs:
`COMMANDS` names, per command, its options and the "module:function" that maps the parsed arguments to a run (the
pipeline stages' in `commands`).
Benchmarks go under `rapid bench <what>` the same way.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

from rapid_planner.allocator import tune_malloc
from rapid_planner.cli_options import (
    add_checkpoint_arguments,
    add_config_arguments,
    add_machine_arguments,
    add_max_scenarios,
)
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.models.critic_scores import SCORES
from rapid_planner.policy.deploy_config import PDM_RULES, SELECTIONS, SKIP_NOISE, DeployConfig
from rapid_planner.scoring.config import SCORERS
from rapid_planner.training.distillation_config import DISTANCES, GUIDANCE_READOUTS, WEIGHTINGS, DistillConfig
from rapid_planner.training.feature_cache_config import CacheConfig
from rapid_planner.training.iql_config import IQLConfig
from rapid_planner.training.replay_buffer_config import SOURCES, BufferConfig
from rapid_planner.training.teacher_training_config import TeacherTrainConfig

DATA_HELP = "NUPLAN_DATA_ROOT: folder with nuplan-v1.1/splits/<split>/"
MAPS_HELP = "NUPLAN_MAPS_ROOT: maps folder with nuplan-maps-v1.0.json"
MODEL_HELP = "model preset (default, small, tiny; random weights)"
SAMPLER_FIELDS = ("num_candidates", "nfe")  # the DeployConfig fields of every command that samples RAPiD


# ---------------------------------------------------------------------------------------------------- commands
def _generate_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (gets maps/ and nuplan-v1.1/)")
    p.add_argument("--size", default="default", choices=["default", "tiny", "large", "eval"],
                   help="dataset size preset (eval: the standard evaluation set's test split, no train / val logs)")
    p.add_argument("--seed", type=int, default=0, help="master seed (same seed, same bytes)")
    p.add_argument("--splits", nargs="+", default=None, choices=["train", "val", "test", "test_heldout"],
                   help="write only these splits, each log as the whole preset writes it (default: all)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    add_machine_arguments(p, device=False, workers=True, progress=True)


def _interplan_suite(p: argparse.ArgumentParser) -> None:
    from rapid_planner.data.interplan_suite import CATEGORIES

    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help="NUPLAN_MAPS_ROOT: maps folder with nuplan-maps-v1.0.json")
    p.add_argument("--split", default="test", help="split folder (default: test)")
    p.add_argument("--out", required=True, help="config folder: gets scenario_filter/NAME.yaml (pass it to "
                                                "`nuplan interplan_simulation --config-dir OUT scenario_filter=NAME`)")
    p.add_argument("--name", default="synthetic_interplan", help="filter name (default: synthetic_interplan)")
    p.add_argument("--categories", nargs="+", default=list(CATEGORIES), choices=list(CATEGORIES),
                   help="interPlan categories (default: all eight: three lane-change densities, five special)")
    p.add_argument("--per-category", type=int, default=10, help="scenarios per category (default: 10)")
    p.add_argument("--figure", default=None, help="also draw the first scenario of each special category as "
                                                  "interPlan starts it into this PNG")


def _interplan_native(p: argparse.ArgumentParser) -> None:
    p.add_argument("--filter", required=True, help="interPlan scenario filter yaml (`rapid interplan-suite` writes one)")
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    p.add_argument("--split", default="test", help="split folder of the filter's base scenarios (default: test)")
    p.add_argument("--planner", required=True, choices=["log_replay", "idm", "teacher", "rapid"])
    add_checkpoint_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="noise seed of learned planners (reset for every scenario)")
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS + ("selection",), choices={"selection": SELECTIONS})
    p.add_argument("--out", required=True, help="output folder (scenarios/, aggregator.parquet, summary.md; resumable)")
    p.add_argument("--compare", default=None, metavar="PARQUET",
                   help="interPlan's aggregator parquet of the same planner on the same filter: writes agreement.json")
    p.add_argument("--part", default="all", choices=["all", "special", "lane_change"],
                   help="which of the filter's scenarios: all, the special ones (-s<N>) or the lane-change ones "
                        "(-d…g…o…) (default: all)")
    p.add_argument("--max-scenarios", type=int, default=None, help="only the first N scenarios (filter order)")
    add_machine_arguments(p, progress=True)


def _scenario_filters(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario-types", nargs="*", default=None, help="only these scenario types")


def _cache_features(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    p.add_argument("--split", default="train", help="split folder name (train, val, test, mini, ...)")
    p.add_argument("--out", required=True, help="cache folder (created; reruns resume)")
    add_config_arguments(p, CacheConfig, choices={"storage_dtype": ("float32", "float16")})
    add_max_scenarios(p, "the first ones")
    _scenario_filters(p)
    p.add_argument("--scenario-tokens", nargs="*", default=None, help="only these scenarios (tokens)")
    p.add_argument("--force", action="store_true", help="rebuild a cache made with another configuration")
    add_machine_arguments(p, device=False, workers=True, progress=True)


def _train_teacher(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", required=True, help="feature cache of the train split (rapid cache-features)")
    p.add_argument("--out", required=True, help="output folder (teacher.pt, last.pt, loss_curve.png)")
    p.add_argument("--val-cache", default=None, help="feature cache of the val split (ego ADE per epoch)")
    add_config_arguments(p, TeacherTrainConfig, choices={"lr_schedule": ("cosine", "constant"),
                                                         "export": ("ema", "model")})
    add_machine_arguments(p, progress=True)


def _build_buffer(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, BufferConfig, choices={
        "sources": SOURCES, "state_dtype": ("float16", "float32"), "sim_agents": ("log", "idm"),
        "scorer": tuple(SCORERS), "progress_reference": ("log", "none")})
    add_checkpoint_arguments(p, roles=())
    add_machine_arguments(p, workers=True, progress=True)


def _train_critic(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, IQLConfig, choices={"v_target": ("mean", "min"), "score": SCORES},
                         required=("buffer", "out"))
    add_machine_arguments(p, progress=True)


def _distill(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, DistillConfig, required=("cache",), choices={
        "student": ("discrete", "scm"), "grid": ("logSNR", "uniform"), "distance": DISTANCES,
        "weighting": WEIGHTINGS, "preconditioning": ("boundary", "edm"), "scm_output": ("x0", "velocity"),
        "guidance_readout": GUIDANCE_READOUTS})
    add_checkpoint_arguments(p, roles=())
    p.add_argument("--restart", action="store_true", help="ignore an existing last.pt in --out")
    add_machine_arguments(p, progress=True)


def _simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    p.add_argument("--split", default=None, help="split folder (mini, val, …); none: data-root holds the .db files")
    p.add_argument("--planner", required=True, choices=["log_replay", "idm", "teacher", "rapid"])
    add_checkpoint_arguments(p)
    p.add_argument("--agents", default="log", choices=["log", "idm"], help="non-reactive log or reactive IDM")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--backend", default="processes", choices=["processes", "ray"], help="parallel engine")
    add_max_scenarios(p, "the first ones in token order")
    _scenario_filters(p)
    p.add_argument("--per-type", type=int, default=None, help="at most N scenarios per type (first in time order)")
    p.add_argument("--timestamp-threshold", type=float, default=None,
                   help="[s] min time between kept scenarios of one type (e.g. 15: no overlapping scenarios)")
    p.add_argument("--duration", type=float, default=15.0, help="[s] simulated time per scenario (≤ 0: all)")
    p.add_argument("--retry-failed", action="store_true", help="re-run scenarios recorded as failed")
    p.add_argument("--batch-scenarios", type=int, default=None,
                   help="scenarios each worker advances in lock step, one batched planner call a step for all of "
                        "them (default for the learned planners: 8 on the CPU, 64 on CUDA; rule-based ones: 1, one "
                        "scenario at a time)")
    p.add_argument("--label", default=None,
                   help="free-form name of this run (kept in run.json; `rapid report` shows it)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of learned planners (reset for every scenario)")
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS + ("selection", "pdm_rules", "cascade_top", "clip",
                                                                   "noise_scale", "skip_noise"),
                         choices={"selection": SELECTIONS, "pdm_rules": PDM_RULES, "skip_noise": SKIP_NOISE})
    add_machine_arguments(p, workers=True, progress=True)


def _report(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", required=True, help="results folder (sim/, bench/latency.json, buffer/, scenes/)")
    p.add_argument("--out", required=True, help="output folder (report.md, figures/)")
    p.add_argument("--title", default="RAPiD results", help="title of the report")
    p.add_argument("--reference", default=None,
                   help="another results folder made by the same commands (e.g. the shipped results/): section 7 "
                        "compares every configuration both ran, with its noise")


def _compare(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", help="a `rapid simulate` output folder")
    p.add_argument("b", help="another one, run on the same scenarios")
    p.add_argument("--overall", action="store_true", help="only the overall row (no per-type rows)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")


def _render_scenes(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    p.add_argument("--split", default="test", help="split folder (default test; none: data-root holds the .db files)")
    add_checkpoint_arguments(p)
    p.add_argument("--out", required=True, help="output folder (gets <index>_<scenario_type>.png)")
    _scenario_filters(p)
    p.add_argument("--per-type", type=int, default=1, help="scenarios per type (the first ones)")
    p.add_argument("--iteration", type=int, default=20, help="scenario iteration to plan at")
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS, recipe=False)
    p.add_argument("--selection", default=None, choices=SELECTIONS,
                   help="selection rule (default: critic when a critic is given, else random)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (the same for every scenario)")
    p.add_argument("--radius", type=float, default=60.0, help="[m] half-side of the view around the ego")
    add_machine_arguments(p)


# ---------------------------------------------------------------------------------------------------- diagnostics
def _diagnose_teacher(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    add_checkpoint_arguments(p, roles=("teacher",))
    add_config_arguments(p, DiagnoseConfig, skip=("nfe_sweep", "fit_samples"))
    p.add_argument("--out", required=True, help="output folder (diagnose.md, diagnose.json)")
    add_machine_arguments(p, progress=True)


def _diagnose_student(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    add_checkpoint_arguments(p)
    add_config_arguments(p, DiagnoseConfig, skip=("num_samples", "temperatures"))
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS + ("selection", "noise_scale", "skip_noise"),
                         choices={"selection": SELECTIONS, "skip_noise": SKIP_NOISE}, recipe=False)
    p.add_argument("--cache", default=None, help="held-out feature cache (the val cache of `rapid cache-features`): "
                   "adds the distillation losses beside their noise floors")
    p.add_argument("--out", required=True, help="output folder (diagnose.md, diagnose.json, loss_floors.json)")
    add_machine_arguments(p, progress=True)


def _diagnose_critic(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    add_checkpoint_arguments(p)
    add_config_arguments(p, DiagnoseConfig, skip=("num_samples", "temperatures", "nfe_sweep", "fit_samples"))
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS + ("noise_scale", "skip_noise"),
                         choices={"skip_noise": SKIP_NOISE}, recipe=False)
    p.add_argument("--critic-score", choices=SCORES, default=None,
                   help="rank by this score of the critic instead of the one it was saved with (a critic with "
                        "sub-score heads; see models/critic_scores.py)")
    p.add_argument("--scorer", choices=PDM_RULES, default="reward",
                   help="what the candidate sets are scored by: the replay buffer's reward (the modified PDM scorer) "
                        "or PDM selection's run-time scorer (scoring/config.py: run_time_selection) (default reward)")
    p.add_argument("--closed-loop", choices=("log", "idm"), default=None,
                   help="also rank against each plan's closed-loop outcome with these agents: every plan of the "
                        "full set is held for --commit-steps, then the bundle's deployed planner drives "
                        "(diagnostics/closed_loop_outcomes.py; writes OUT/outcomes-AGENTS.json)")
    p.add_argument("--commit-steps", type=int, default=10, help="iterations (0.1 s) each plan is held (default 10)")
    p.add_argument("--closed-loop-duration", type=float, default=8.0,
                   help="[s] simulated time of each closed-loop run (default 8)")
    p.add_argument("--continuation-critic", default=None,
                   help="critic of the deployed planner that drives after the held plan (default: the bundle's)")
    p.add_argument("--outcomes", default=None,
                   help="an outcomes-AGENTS.json of an earlier --closed-loop run of the same bundle and scenes, "
                        "reused instead of simulating again")
    p.add_argument("--out", required=True, help="output folder (diagnose.md, diagnose.json)")
    add_machine_arguments(p, progress=True)


def _diagnose_critic_compare(p: argparse.ArgumentParser) -> None:
    p.add_argument("folders", nargs="*",
                   help="`rapid diagnose critic --out` folders (or their diagnose.json) to compare with the baseline")
    p.add_argument("--baseline", required=True,
                   help="the diagnosis the others are paired against (e.g. the shipped critic's); same scenes and "
                        "candidate sets")
    p.add_argument("--names", nargs="+", default=(),
                   help="a name per diagnosis, the baseline first (default: the folder names)")
    p.add_argument("--out", default=None, help="also write the tables (markdown) and a .json beside it")


# ---------------------------------------------------------------------------------------------------- benchmarks
def _bench_features(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=200, help="timed runs")
    p.add_argument("--warmup", type=int, default=10, help="untimed runs first")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--fixture", default=None, metavar="DATA",
                   help="time the busiest scene of a nuPlan-layout dataset (e.g. the official_features data folder) "
                        "instead of the hand-built one")


def _bench_teacher(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="default", help=MODEL_HELP)
    add_checkpoint_arguments(p, roles=("teacher",))
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions per stage (median reported)")
    p.add_argument("--warmup", type=int, default=3, help="untimed repetitions before timing")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="CPU thread counts to measure (default: torch's current setting)")
    p.add_argument("--devices", nargs="+", choices=["cpu", "cuda"], default=None,
                   help="devices to measure (default: cpu, and cuda when available)")


def _bench_reader(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", default=None,
                   help="folder with nuplan-v1.1/splits/<split> (default: the official_features fixture)")
    p.add_argument("--maps-root", default=None, help="maps folder (default: <data-root>/maps)")
    p.add_argument("--split", default="mini", help="split folder name")
    p.add_argument("--scenarios", type=int, default=6, help="number of scenarios timed (tagged first)")
    p.add_argument("--max-iterations", type=int, default=None, help="iterations per scenario (default all)")


def _bench_scorer(p: argparse.ArgumentParser) -> None:
    p.add_argument("--k", type=int, nargs="+", default=[32, 128], help="candidate counts")
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions (median reported)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--scorer", choices=tuple(SCORERS), default="diffusion_es",
                   help="the scorer's settings (scoring/config.py SCORERS): the replay buffer's reward "
                        "(diffusion_es, default), PDM selection's run-time rules (run_time, also what selection "
                        "cascade scores its few candidates with) or plain PDM weights (pdm_closed)")
    add_machine_arguments(p)


def _bench_latency(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="default", help=MODEL_HELP + "; checkpoints given below replace it")
    add_checkpoint_arguments(p)
    add_machine_arguments(p)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's current setting)")
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions (median reported)")
    p.add_argument("--warmup", type=int, default=3, help="untimed repetitions before timing")
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS + ("compile_student", "compile_critic"), recipe=False)
    p.add_argument("--official", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the official DiffusionPlanner planner's step where its code is importable "
                        "(skipped with the reason otherwise)")
    p.add_argument("--nfe-sweep", type=int, nargs="*", default=None, help="NFE values of the sweep (default: 1 2 4 8)")
    p.add_argument("--k-sweep", type=int, nargs="*", default=None,
                   help="K values of the sweep (default: 1 4 8 16 32 64 128)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")


def _bench_precision(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    add_checkpoint_arguments(p)
    add_config_arguments(p, DiagnoseConfig, skip=("num_samples", "temperatures"))
    add_config_arguments(p, DeployConfig, fields=SAMPLER_FIELDS, recipe=False)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's current setting)")
    p.add_argument("--json", default=None, help="also write the rows and the summary to this JSON file")
    add_machine_arguments(p, progress=True)


def _bench_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", required=True, help=MAPS_HELP)
    p.add_argument("--split", default=None, help="split folder (none: data-root holds the .db files)")
    p.add_argument("--planner", default="log_replay", choices=["log_replay", "idm"])
    p.add_argument("--scenarios", type=int, default=4, help="scenarios timed (after one warm-up scenario)")
    p.add_argument("--no-devkit", action="store_true", help="time the harness only")


def _bench_lockstep(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", default=None, help=MAPS_HELP + " (default: <data-root>/maps)")
    p.add_argument("--split", default="test", help="split folder (none: data-root holds the .db files)")
    add_checkpoint_arguments(p)
    p.add_argument("--planners", nargs="+", default=["rapid", "teacher", "idm", "log_replay"],
                   choices=["log_replay", "idm", "teacher", "rapid"], help="planners timed")
    p.add_argument("--agents", nargs="+", default=["log"], choices=["log", "idm"], help="agents of the closed loop")
    p.add_argument("--batches", nargs="+", type=int, default=[1, 8], help="scenarios per lock-step batch")
    p.add_argument("--scenarios", type=int, default=8, help="scenarios timed (typed, non-overlapping)")
    p.add_argument("--duration", type=float, default=5.0, help="[s] simulated time per scenario")
    p.add_argument("--repeats", type=int, default=2, help="alternating rounds (the minimum is kept)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")


def _bench_adapter(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", required=True, help=DATA_HELP)
    p.add_argument("--maps-root", default=None, help=MAPS_HELP + " (default: <data-root>/maps)")
    p.add_argument("--split", default="test", help="split folder (none: data-root holds the .db files)")
    p.add_argument("--scenarios", type=int, default=3, help="scenarios timed (benchmark types, 15 s apart)")
    p.add_argument("--steps", type=int, default=100, help="planning steps per scenario")
    p.add_argument("--warmup", type=int, default=5, help="untimed first steps of each scenario")
    p.add_argument("--no-official", action="store_true",
                   help="skip the official DiffusionPlanner feature building even when it is importable")


@dataclass(frozen=True)
class Command:
    """One `rapid` (or `rapid bench`) command: its options, and the function that runs it (imported on use)."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: str  # "module:function" taking the parsed arguments
    aliases: Tuple[str, ...] = ()


COMMANDS: List[Command] = [
    Command("generate-data", "write the synthetic town dataset in the nuPlan format", _generate_data,
            "rapid_planner.data.synthetic.generate:_cli"),
    Command("cache-features", "features + training targets of every planning step of a split", _cache_features,
            "rapid_planner.commands:cache_features"),
    Command("train-teacher", "train the DiffusionPlanner teacher on a feature cache", _train_teacher,
            "rapid_planner.commands:train_teacher"),
    Command("build-buffer", "Stage 1: PDM-scored replay buffer (log replay + teacher rollouts)", _build_buffer,
            "rapid_planner.commands:build_buffer"),
    Command("train-critic", "Stage 2: IQL critic (twin Q, V) on a replay buffer", _train_critic,
            "rapid_planner.commands:train_critic"),
    Command("simulate", "closed-loop simulation with nuPlan's metrics (CLS)", _simulate,
            "rapid_planner.commands:simulate"),
    Command("distill", "Stage 3: reward-guided consistency distillation of the teacher", _distill,
            "rapid_planner.commands:distill"),
    Command("report", "markdown report + figures from a folder of results", _report, "rapid_planner.report:_cli"),
    Command("compare", "paired CLS difference of two simulate runs, its standard error and whether it is resolved",
            _compare, "rapid_planner.report:_compare_cli"),
    Command("interplan-suite", "an interPlan scenario filter (tokens, modifications, goals) from a dataset's "
            "scenarios", _interplan_suite, "rapid_planner.data.interplan_suite:_cli"),
    Command("interplan-native", "an interPlan filter's scenarios (special and lane-change) in our harness, with "
            "interPlan's metrics and score (no interPlan or devkit needed)", _interplan_native, "rapid_planner.commands:interplan_native"),
    Command("render-scenes", "bird's-eye pictures of RAPiD's K candidates (for the report)", _render_scenes,
            "rapid_planner.commands:render_scenes"),
]

BENCHMARKS: List[Command] = [
    Command("features", "DiffusionPlanner feature building per planning step (busy scene)", _bench_features,
            "rapid_planner.benchmarks.features:run"),
    Command("teacher", "latency of the DiffusionPlanner teacher (encoder, DiT call, sampling)", _bench_teacher,
            "rapid_planner.benchmarks.teacher:_main"),
    Command("reader", "nuPlan reader throughput (Scenes/s, one core) vs the devkit", _bench_reader,
            "rapid_planner.benchmarks.data:run"),
    Command("scorer", "track + score K candidates with the batched PDM scorer", _bench_scorer,
            "rapid_planner.benchmarks.scorer:run"),
    Command("latency", "latency of a RAPiD planning step per stage, beside the teacher's", _bench_latency,
            "rapid_planner.benchmarks.rapid:_main", aliases=("rapid",)),
    Command("precision", "bfloat16 autocast vs float32 on a trained RAPiD step: plan change, pick changes, time",
            _bench_precision, "rapid_planner.benchmarks.precision:_main"),
    Command("simulate", "closed-loop scenario-steps/s of the lock-step batched loop per batch size, by stage",
            _bench_lockstep, "rapid_planner.benchmarks.lockstep:run"),
    Command("devkit-loop", "closed-loop steps/s of the harness beside the devkit's (rule-based planners)",
            _bench_simulate, "rapid_planner.benchmarks.simulate:run"),
    Command("adapter", "devkit PlannerInput → Scene → features per step, beside the reader path (needs the devkit)",
            _bench_adapter, "rapid_planner.benchmarks.adapter:run"),
]


DIAGNOSTICS: List[Command] = [
    Command("teacher", "diversity of the teacher's K samples per scene: spread, oracle gain, manoeuvre disagreement",
            _diagnose_teacher, "rapid_planner.commands:diagnose_teacher"),
    Command("student", "the same for RAPiD's K candidates, and what its selection rule picks of them",
            _diagnose_student, "rapid_planner.commands:diagnose_student"),
    Command("critic", "does the critic rank the candidates it chooses between: within-state Spearman(Q, PDM), "
            "top-1 regret, share of the oracle-over-random gap", _diagnose_critic,
            "rapid_planner.commands:diagnose_critic"),
    Command("critic-compare", "critics' diagnoses side by side: each figure ± its scene-bootstrap SE, paired "
            "differences from a baseline, the issue's targets met / missed / not resolved", _diagnose_critic_compare,
            "rapid_planner.commands:diagnose_critic_compare"),
]


def _runner(target: str) -> Callable[[argparse.Namespace], int]:
    """The function `module:function`, imported when called."""
    module, function = target.split(":")

    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), function)(args)

    run.__qualname__ = target
    return run


def _add(sub: argparse._SubParsersAction, command: Command) -> None:
    p = sub.add_parser(command.name, aliases=list(command.aliases), help=command.help, description=command.help)
    command.add_arguments(p)
    p.set_defaults(func=_runner(command.run))


def build_parser() -> argparse.ArgumentParser:
    """The full `rapid` argument parser (imports no command module)."""
    parser = argparse.ArgumentParser(prog="rapid", description="RAPiD: a real-time learned planner for nuPlan")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        _add(sub, command)
    diagnose = sub.add_parser("diagnose", help="does a learned part do its job (before any closed loop)")
    diagnose_sub = diagnose.add_subparsers(dest="diagnose_command", required=True, metavar="PART")
    for command in DIAGNOSTICS:
        _add(diagnose_sub, command)
    bench = sub.add_parser("bench", help="latency benchmarks (medians; compare ratios measured in one run)")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    for command in BENCHMARKS:
        _add(bench_sub, command)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Console entry point of `rapid`."""
    args = build_parser().parse_args(argv)
    tune_malloc()
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
