"""What the `rapid` commands of the pipeline stages run: parsed arguments → the stage's config → the stage.

One function per command (`cli.COMMANDS` names it). Each imports its stage where it runs (function-level, so that
`rapid --help` and every other command stay free of it) and builds the stage's config with `cli_options`: dataclass
defaults ← the `--config` recipe ← the typed flags, the machine settings (`--device`, `--workers`, `--progress`) and
the checkpoints of a `--checkpoint` bundle.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Dict, Optional

from rapid_planner.cli_options import (
    checkpoint_paths,
    config_command_line,
    config_from_args,
    config_values,
    resolve_device,
)
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.training.distillation_config import DistillConfig
from rapid_planner.training.feature_cache_config import CacheConfig
from rapid_planner.training.iql_config import IQLConfig
from rapid_planner.training.replay_buffer_config import BufferConfig
from rapid_planner.training.teacher_training_config import TeacherTrainConfig

# recorded in run.json
DEPLOY_OPTIONS = ("num_candidates", "nfe", "selection", "pdm_rules", "cascade_top", "clip", "noise_scale",
                  "skip_noise")


def cache_features(args: argparse.Namespace) -> int:
    """`rapid cache-features`."""
    from rapid_planner.data.scenarios import ScenarioFilter
    from rapid_planner.training.feature_cache import build_cache

    config = config_from_args(CacheConfig, args, "cache-features", workers=args.workers)
    flt = None
    if args.max_scenarios or args.scenario_types or args.scenario_tokens:
        flt = ScenarioFilter(limit_total_scenarios=args.max_scenarios or None,
                             scenario_types=args.scenario_types or None, scenario_tokens=args.scenario_tokens or None)
    command = config_command_line("cache-features", config, data_root=args.data_root, maps_root=args.maps_root,
                                  split=args.split, out=args.out, max_scenarios=args.max_scenarios)
    for name in ("scenario_types", "scenario_tokens"):
        if getattr(args, name):
            command += f" --{name.replace('_', '-')} " + " ".join(getattr(args, name))
    manifest = build_cache(args.data_root, args.maps_root, args.split, args.out, config, scenario_filter=flt,
                           progress=args.progress, force=args.force, command=command)
    c = manifest["counts"]
    rate = manifest.get("steps_per_s")
    print(f"{args.out}: {c['steps']} steps in {len(manifest['plan']['shards'])} shards from {c['scenarios']} "
          f"scenarios ({c['skipped_duplicate']} repeated steps, {c['skipped_no_future']} without a full future "
          f"dropped); built {manifest['steps_built_now']} now"
          + (f" at {rate:.1f} steps/s" if rate else "") + f" ({manifest['shards_skipped']} shards were done)")
    return 0


def teacher_command_line(config: TeacherTrainConfig, cache: Any, out: Any, val_cache: Optional[Any] = None) -> str:
    """The `rapid train-teacher` command that reproduces a run (every option spelled out)."""
    return config_command_line("train-teacher", config, cache=cache, out=out, val_cache=val_cache)


def train_teacher(args: argparse.Namespace) -> int:
    """`rapid train-teacher`."""
    from rapid_planner.training.teacher_training import train_teacher as train

    config = config_from_args(TeacherTrainConfig, args, "train-teacher", device=resolve_device(args.device))
    result = train(config, args.cache, args.out, val_cache_dir=args.val_cache, progress=args.progress,
                   command=teacher_command_line(config, args.cache, args.out, args.val_cache))
    last = result.history["evals"][-1] if result.history.get("evals") else {}
    state = "finished" if result.finished else "stopped (rerun the command to continue)"
    print(f"{state} after {result.global_step} steps ({result.steps_per_s:.2f} steps/s this run); "
          f"teacher: {result.teacher_path}"
          + (f"; val ego ADE {last['val_ade']:.2f} m" if "val_ade" in last else ""))
    return 0


def diagnose_teacher(args: argparse.Namespace) -> int:
    """`rapid diagnose teacher` (the teacher: --teacher, else the --checkpoint bundle's)."""
    from rapid_planner.diagnostics import sampler_diversity as sd
    from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
    from rapid_planner.policy.policy_step import load_teacher_step

    path = checkpoint_paths("diagnose teacher", args.checkpoint, {"teacher": args.teacher}, ("teacher",),
                            must_exist=True)["teacher"]
    config = config_from_args(DiagnoseConfig, args, "diagnose teacher")
    step = load_teacher_step(path, device=resolve_device(args.device))
    scenes = sd.load_scenes(args.data_root, args.maps_root, config)
    draws = {f"teacher T={t:g}": sd.teacher_draw(step, config.num_samples, t) for t in config.temperatures}
    rows = sd.run(draws, scenes, config.seed, progress=args.progress)
    sd.write(Path(args.out), config, rows, f"Teacher diversity: {len(scenes)} scenes of split {config.split}, "
             f"K = {config.num_samples}", {"teacher": path, "data_root": str(args.data_root)})
    print((Path(args.out) / "diagnose.md").read_text())
    return 0


def diagnose_student(args: argparse.Namespace) -> int:
    """`rapid diagnose student` (checkpoints: --teacher / --student / --critic, else the --checkpoint bundle's): the
    candidates of RAPiD at every NFE of --nfe-sweep next to the teacher's plans and the expert's, and with --cache the
    distillation losses beside their noise floors."""
    import json

    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.diagnostics import sampler_diversity as sd
    from rapid_planner.diagnostics import student_fit
    from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
    from rapid_planner.diffusion.teacher_sampling import NOISE_SCALE
    from rapid_planner.policy.policy_step import TeacherStep

    paths = checkpoint_paths("diagnose student", args.checkpoint, {r: getattr(args, r) for r in
                                                                   ("teacher", "student", "critic")},
                             ("teacher", "student"), must_exist=True)
    sampler = config_from_args(DeployConfig, args, "diagnose student")
    if sampler.uses_critic and not paths["critic"]:
        raise SystemExit(f"rapid diagnose student: --selection {sampler.selection} needs --critic PATH or a --checkpoint bundle "
                         "with critic.pt (or pass --selection random)")
    config = config_from_args(DiagnoseConfig, args, "diagnose student", num_samples=sampler.num_candidates,
                              temperatures=[sampler.noise_scale])
    device = resolve_device(args.device)
    nfes = sorted(set(int(n) for n in config.nfe_sweep) | {int(sampler.nfe)})
    policies = {n: RAPiDPolicy.from_checkpoints(teacher=paths["teacher"], student=paths["student"],
                                                critic=paths["critic"], device=device,
                                                num_candidates=sampler.num_candidates, nfe=n,
                                                selection=sampler.selection, noise_scale=sampler.noise_scale,
                                                skip_noise=sampler.skip_noise, seed=config.seed, measure_time=False)
                for n in nfes}
    teacher = policies[nfes[0]].teacher
    scenes = sd.load_scenes(args.data_root, args.maps_root, config)
    name = lambda n: f"RAPiD K={sampler.num_candidates} NFE={n} {sampler.selection}"  # noqa: E731
    draws = {"expert": sd.expert_draw(),
             f"teacher K={sampler.num_candidates} T={NOISE_SCALE:g}": sd.teacher_draw(
                 TeacherStep(teacher), sampler.num_candidates, NOISE_SCALE)}
    draws.update({name(n): sd.policy_draw(policies[n]) for n in nfes})
    reference = {name(n): name(nfes[0]) for n in nfes[1:]}
    rows = sd.run(draws, scenes, config.seed, progress=args.progress, displacement_reference=reference)
    out = Path(args.out)
    title = f"Student: {len(scenes)} scenes of split {config.split}"
    summaries = sd.write(out, config, rows, title, {**{k: v for k, v in paths.items() if v},
                                                    "data_root": str(args.data_root)})
    sections = [f"## {title}", "", "Plans (roughness: mean |second difference| / dt², m/s²; moved: mean distance to "
                f"the NFE={nfes[0]} plans of the same noise):", "",
                sd.markdown_table(summaries, title, ("spread_m", "roughness_mps2", "roughness_chosen_mps2", "moved_m",
                                                     "ade_mean_m", "min_ade_m", "fde_mean_m"), heading=False),
                "Open-loop PDM score of the candidates (mean, best) and of the picked one, with sub-scores:", "",
                sd.markdown_table(summaries, title, ("score_mean", "score_best", "score_chosen", "chosen_gain",
                                                     *(f"{k}_mean" for k in sd.SUB_SCORES)), heading=False),
                sd.markdown_table(summaries, title, tuple(f"{k}_chosen" for k in sd.SUB_SCORES), heading=False)]
    if args.cache:
        from rapid_planner.training.feature_cache import FeatureCache

        fit = student_fit.distillation_fit(teacher, policies[nfes[0]].student, FeatureCache(args.cache),
                                           num_samples=config.fit_samples, seed=config.seed, progress=args.progress)
        (out / "loss_floors.json").write_text(json.dumps({"cache": str(args.cache), "fit": fit}, indent=1))
        sections.append(student_fit.markdown(fit, f"Distillation losses beside their noise floors "
                                                  f"({fit['cd']['n']} samples of {args.cache})"))
    (out / "diagnose.md").write_text("\n".join(sections))
    print((out / "diagnose.md").read_text())
    return 0


def diagnose_critic(args: argparse.Namespace) -> int:
    """`rapid diagnose critic`: the critic's within-state ranking of the deployed candidates and of a set with real
    spread, against the modified PDM scorer (`diagnostics.critic_ranking`)."""
    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.diagnostics import critic_ranking
    from rapid_planner.diagnostics import sampler_diversity as sd
    from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig

    paths = checkpoint_paths("diagnose critic", args.checkpoint, {r: getattr(args, r) for r in
                                                                  ("teacher", "student", "critic")},
                             ("teacher", "student", "critic"), must_exist=True)
    sampler = config_from_args(DeployConfig, args, "diagnose critic")
    config = config_from_args(DiagnoseConfig, args, "diagnose critic", num_samples=sampler.num_candidates)
    policy = RAPiDPolicy.from_checkpoints(teacher=paths["teacher"], student=paths["student"], critic=paths["critic"],
                                          device=resolve_device(args.device), num_candidates=sampler.num_candidates,
                                          nfe=sampler.nfe, selection="critic", noise_scale=sampler.noise_scale,
                                          skip_noise=sampler.skip_noise, seed=config.seed, measure_time=False)
    if args.critic_score is not None:  # compare the scores of one critic without retraining it
        policy.critic.config = dataclasses.replace(policy.critic.config, score=args.critic_score)
    scenes = sd.load_scenes(args.data_root, args.maps_root, config)
    out = Path(args.out)
    outcomes = None
    if args.closed_loop or args.outcomes:
        outcomes = _closed_loop_outcomes(args, policy, scenes, config, sampler, paths, out)
    critic_ranking.run(policy, scenes, config, out, {**{k: v for k, v in paths.items() if v},
                                                     "data_root": str(args.data_root)}, progress=args.progress,
                       outcomes=outcomes, scorer=args.scorer)
    print((out / "diagnose.md").read_text())
    return 0


def diagnose_critic_compare(args: argparse.Namespace) -> int:
    """`rapid diagnose critic-compare`: critics' diagnoses paired on the same scenes (`diagnostics.critic_comparison`)."""
    from rapid_planner.atomic_io import atomic_write_json, atomic_write_text
    from rapid_planner.diagnostics import critic_comparison

    try:
        result = critic_comparison.run(args.folders, args.baseline, args.names)
    except ValueError as error:
        raise SystemExit(f"rapid diagnose critic-compare: {error}") from error
    text = critic_comparison.markdown(result)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, text)
        atomic_write_json(out.with_suffix(".json"), result, indent=1)
    print(text, end="")
    return 0


def _closed_loop_outcomes(args: argparse.Namespace, policy, scenes, config, sampler: DeployConfig,
                          paths: Dict[str, Optional[str]], out: Path):
    """Each diagnosed plan's closed-loop outcome (`diagnostics.closed_loop_outcomes`): read from --outcomes, or
    simulated with the bundle's deployed planner as the continuation and written to OUT/outcomes-AGENTS.json."""
    import torch

    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.diagnostics import closed_loop_outcomes as clo
    from rapid_planner.diagnostics import critic_ranking, sampler_diversity
    from rapid_planner.geometry.frames import ego_to_global
    from rapid_planner.sim.simulate import PlannerSpec

    plans = [critic_ranking.candidate_sets(policy, s, torch.Generator().manual_seed(config.seed)).full
             for s in scenes]
    if args.outcomes:
        try:
            return clo.load(Path(args.outcomes), scenes, plans)["outcomes"]
        except ValueError as error:
            raise SystemExit(f"rapid diagnose critic: --outcomes {error}") from error
    bundle = checkpoint_paths("diagnose critic", args.checkpoint, {"critic": args.continuation_critic}, ("critic",),
                              must_exist=True)
    continuation = PlannerSpec("rapid", checkpoints={"teacher": paths["teacher"], "student": paths["student"],
                                                     "critic": bundle["critic"]},
                               device=resolve_device(args.device),
                               options={"seed": config.seed, **{n: getattr(sampler, n) for n in DEPLOY_OPTIONS
                                                                if n != "selection"}, "selection": "critic"})
    oc = clo.OutcomeConfig(agents=args.closed_loop or "log", commit_steps=args.commit_steps,
                           duration_s=args.closed_loop_duration)
    dataset = NuPlanDataset(args.data_root, args.maps_root, config.split,
                            scenario_filter=sampler_diversity.scenario_filter(config))  # the diagnosed scenarios
    refs = [dataset.scenario(s.scenario_token) for s in scenes]
    glob = [ego_to_global(p, s.ego.current) for p, s in zip(plans, scenes)]
    outcomes = clo.simulate_outcomes(dataset, refs, glob, continuation, oc, progress=args.progress)
    out.mkdir(parents=True, exist_ok=True)
    clo.save(out / f"outcomes-{oc.agents}.json", oc, {"continuation": json.dumps(dataclasses.asdict(continuation)),
                                                      "data_root": str(args.data_root)}, scenes, plans, outcomes)
    return outcomes


def build_buffer(args: argparse.Namespace) -> int:
    """`rapid build-buffer` (the teacher: --teacher, else the --checkpoint bundle's)."""
    from rapid_planner.training.replay_buffer import build_buffer as build

    given = config_values(BufferConfig, args)
    roles = ("teacher", "student") if given.get("student_samples") else ("teacher",)
    paths = checkpoint_paths("build-buffer", args.checkpoint, {r: given.get(r) for r in roles}, roles)
    config = config_from_args(BufferConfig, args, "build-buffer", workers=args.workers,
                              device=resolve_device(args.device), **{r: paths[r] for r in roles})
    summary = build(config, progress=args.progress)
    print(json.dumps({k: summary[k] for k in ("transitions", "scenarios", "bytes_per_transition",
                                              "transitions_per_s", "alternatives_per_state")}, indent=1))
    for name, s in summary["per_source"].items():
        print(f"{name}: {s['count']} transitions, reward mean {s['reward_mean']:.4f}, min {s['reward_min']:.4f}")
    print(f"wrote {Path(config.out) / 'rewards.png'}")
    return 0


def train_critic(args: argparse.Namespace) -> int:
    """`rapid train-critic`."""
    from rapid_planner.training.iql import CRITIC_FILE, _json_safe
    from rapid_planner.training.iql import train_critic as train

    config = config_from_args(IQLConfig, args, "train-critic", device=resolve_device(args.device))
    metrics = train(config, progress=args.progress)
    print(json.dumps(_json_safe({k: metrics[k] for k in ("steps", "steps_per_s", "held_out", "train")}), indent=1))
    print(f"wrote {Path(config.out) / CRITIC_FILE}")
    return 0


def distill(args: argparse.Namespace) -> int:
    """`rapid distill` (teacher and critic: --teacher / --critic, else the --checkpoint bundle's)."""
    from rapid_planner.training.distillation import distill as run

    given = config_values(DistillConfig, args)
    paths = checkpoint_paths("distill", args.checkpoint, {"teacher": given.get("teacher"),
                                                          "critic": given.get("critic")}, ("teacher",))
    cfg = config_from_args(DistillConfig, args, "distill", **paths, device=resolve_device(args.device),
                           progress=args.progress)
    path = run(cfg, resume=not args.restart)
    print(f"student written to {path}")
    return 0


def _planner_checkpoints(command: str, args: argparse.Namespace, deploy: DeployConfig):
    """(the teacher checkpoint of `--planner teacher`, RAPiD's {role: path}, the planner options) of a command that
    builds one planner per scenario (`rapid simulate`, `rapid interplan-native`); paths resolved from the bundle."""
    roles = {"teacher": ("teacher",), "rapid": ("teacher", "student", "critic")}.get(args.planner, ())
    required = roles if args.planner != "rapid" or deploy.uses_critic else roles[:2]
    paths = checkpoint_paths(command, args.checkpoint, {r: getattr(args, r) for r in roles}, required)
    teacher_checkpoint = paths["teacher"] if args.planner == "teacher" else None
    checkpoints = {r: p for r, p in paths.items() if p is not None} if args.planner == "rapid" else {}
    options: Dict[str, object] = {"seed": args.seed} if args.planner in ("teacher", "rapid") else {}
    if args.planner == "rapid":  # recorded resolved, so that a changed default cannot pass for an old run
        options.update({name: getattr(deploy, name) for name in DEPLOY_OPTIONS})
    return teacher_checkpoint, checkpoints, options


def simulate(args: argparse.Namespace) -> int:
    """`rapid simulate`: `run.json` records what was simulated, with the checkpoints resolved."""
    from rapid_planner.sim.lockstep import default_batch_scenarios
    from rapid_planner.sim.runner import SimulationConfig
    from rapid_planner.sim.simulate import (DatasetSpec, PlannerSpec, record_run, record_timing, simulate_scenarios,
                                            write_outputs)

    deploy = config_from_args(DeployConfig, args, "simulate")
    teacher_checkpoint, checkpoints, options = _planner_checkpoints("simulate", args, deploy)
    spec = DatasetSpec(str(args.data_root), str(args.maps_root), args.split, args.scenario_types, args.per_type,
                       args.timestamp_threshold)
    tokens = [s.token for s in spec.open().scenarios]
    if args.max_scenarios is not None:
        tokens = tokens[:args.max_scenarios]
    config = SimulationConfig(agents=args.agents, duration_s=None if args.duration <= 0 else args.duration)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_info: Dict[str, Any] = {
        "planner": args.planner, "checkpoint": teacher_checkpoint, "checkpoints": checkpoints,
        "agents": args.agents, "duration_s": config.duration_s, "split": args.split,
        "scenarios": {"types": args.scenario_types, "per_type": args.per_type,
                      "timestamp_threshold_s": args.timestamp_threshold, "limit": args.max_scenarios}}
    if options:
        run_info["options"] = options
    if args.label:
        run_info["label"] = args.label
    record_run(out, run_info)
    device = resolve_device(args.device)
    factory = PlannerSpec(args.planner, teacher_checkpoint, checkpoints, device, options)
    learned = args.planner in ("teacher", "rapid")  # rule-based planners gain nothing from a batch
    batch = args.batch_scenarios if args.batch_scenarios is not None else (
        default_batch_scenarios(device) if learned else 1)
    if batch < 1:
        raise SystemExit(f"--batch-scenarios must be ≥ 1, got {batch}")
    already = sum((out / "scenarios" / f"{t}.json").exists() for t in tokens) if not args.retry_failed else None
    started, t0 = time.strftime("%Y-%m-%dT%H:%M:%S"), time.perf_counter()
    records = simulate_scenarios(spec, tokens, factory, config, out, args.workers, args.backend, args.retry_failed,
                                 progress=args.progress, batch_scenarios=batch)
    record_timing(out, {"started": started, "wall_s": time.perf_counter() - t0, "scenarios": len(tokens),
                        "already_done": already, "workers": args.workers, "batch_scenarios": batch,
                        "device": str(device), "cpus": os.cpu_count()})
    title = f"{args.planner} planner, {'reactive IDM' if args.agents == 'idm' else 'non-reactive log'} agents"
    print(write_outputs(records, out, title))
    return 0


def interplan_native(args: argparse.Namespace) -> int:
    """`rapid interplan-native`: the scenarios of an interPlan filter in our harness (`sim/interplan_native`)."""
    import pandas as pd
    import torch

    from rapid_planner.atomic_io import atomic_write_json
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.sim.interplan_native import agreement, native_scenarios, read_filter, run_suite, write_outputs
    from rapid_planner.sim.simulate import PlannerSpec

    deploy = config_from_args(DeployConfig, args, "interplan-native")
    teacher_checkpoint, checkpoints, options = _planner_checkpoints("interplan-native", args, deploy)
    factory = PlannerSpec(args.planner, teacher_checkpoint, checkpoints, resolve_device(args.device), options)
    dataset = NuPlanDataset(str(args.data_root), str(args.maps_root), args.split)
    parts = ("special", "lane_change") if args.part == "all" else (args.part,)
    try:
        scenarios, skipped = native_scenarios(dataset, read_filter(Path(args.filter)), source=str(args.filter),
                                              parts=parts)
    except ValueError as error:
        raise SystemExit(f"rapid interplan-native: {error}") from None
    if args.max_scenarios is not None:
        scenarios = scenarios[:args.max_scenarios]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kinds = {"special": sum(s.item is not None for s in scenarios),
             "lane_change": sum(s.spec is not None for s in scenarios)}
    atomic_write_json(out / "run.json", {"filter": str(args.filter), "planner": args.planner,
                                         "checkpoint": teacher_checkpoint, "checkpoints": checkpoints,
                                         "options": options, "part": args.part, "scenarios": kinds,
                                         "skipped": len(skipped)})
    if skipped:
        print(f"{len(skipped)} scenarios of the filter are not in --part {args.part}")
    torch.set_num_threads(1)
    rows = run_suite(dataset, scenarios, factory, out, progress=args.progress)
    print(write_outputs(rows, out, f"{args.planner} on {len(scenarios)} interPlan scenarios, our harness"))
    if args.compare:
        found = agreement(pd.read_parquet(out / "aggregator.parquet"), pd.read_parquet(args.compare))
        atomic_write_json(out / "agreement.json", found, default=float)
        print(f"against {args.compare}: multipliers agree on {found['multipliers_agree']} / {found['scenarios']} "
              f"scenarios; score {found['score_native']:.1f} here, {found['score_interplan']:.1f} in interPlan "
              f"(Δ {found['score_delta']:+.1f}); per scenario |Δ| mean {found['scenario_delta_abs_mean']:.1f}, "
              f"max {found['scenario_delta_abs_max']:.1f}")
    return 0


def render_scenes(args: argparse.Namespace) -> int:
    """`rapid render-scenes` (checkpoints: --teacher / --student / --critic, else the --checkpoint bundle's)."""
    from rapid_planner.data.scenarios import ScenarioFilter
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.render_scenes import CHECKPOINT_NAMES, order_by_type
    from rapid_planner.render_scenes import render_scenes as render

    paths = checkpoint_paths("render-scenes", args.checkpoint, {r: getattr(args, r) for r in CHECKPOINT_NAMES},
                             ("teacher", "student"), must_exist=True)
    if args.per_type < 1:
        raise SystemExit(f"rapid render-scenes: --per-type must be >= 1, got {args.per_type}")
    selection = args.selection or ("critic" if paths["critic"] else "random")
    if selection == "critic" and not paths["critic"]:
        raise SystemExit("rapid render-scenes: --selection critic needs --critic PATH or a --checkpoint bundle with "
                         "critic.pt")
    flt = ScenarioFilter(scenario_types=list(args.scenario_types) if args.scenario_types else None,
                         num_scenarios_per_type=args.per_type)
    dataset = NuPlanDataset(args.data_root, args.maps_root, args.split, scenario_filter=flt)
    scenarios = order_by_type(dataset.scenarios, args.scenario_types)
    if args.scenario_types:
        absent = [t for t in dict.fromkeys(args.scenario_types) if t not in {s.scenario_type for s in scenarios}]
        if absent:
            print(f"rapid render-scenes: no scenario of type(s) {absent} in split {args.split!r}")
    if not scenarios:
        raise SystemExit(f"rapid render-scenes: no scenarios to render in split {args.split!r}")
    sampler = config_from_args(DeployConfig, args, "render-scenes")
    policy = RAPiDPolicy.from_checkpoints(teacher=paths["teacher"], student=paths["student"],
                                          critic=paths["critic"], device=resolve_device(args.device),
                                          num_candidates=sampler.num_candidates, nfe=sampler.nfe, selection=selection,
                                          seed=args.seed, measure_time=False)
    written = render(dataset, policy, scenarios, args.out, iteration=args.iteration, seed=args.seed,
                     radius=args.radius)
    for path in written:
        print(f"wrote {path}")
    return 0
