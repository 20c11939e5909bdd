"""`nuplan run_simulation <hydra overrides>`: the devkit's own `run_simulation` with this project's configs.
`nuplan interplan_simulation <hydra overrides>`: the same for interPlan's runner (`interplan/planning/script/
run_simulation.py`, the interPlan plugin of the devkit, installed by hand like the devkit), with interPlan's configs
on the search path between ours and the devkit's (`+simulation=default_interplan_benchmark planner=rapid …`).

It runs nuplan-devkit's `nuplan/planning/script/run_simulation.py:main` unchanged; the only additions are
- the full replacement hydra search path (the project's configs first, then the devkit's own two entries), so that
  `planner=rapid`, `planner=diffusion_planner`, `scenario_filter=val14 | test14-hard | test14-random | synthetic_*`,
  `scenario_builder=nuplan_trainval | nuplan_test | synthetic_*` and `+simulation=synthetic_closed_loop_*` resolve
  after `pip install -e .` (an explicit `hydra.searchpath=…` override is left as given);
- environment defaults, each set only when unset: NUPLAN_MAPS_ROOT = $NUPLAN_DATA_ROOT/maps,
  NUPLAN_MAP_VERSION = nuplan-maps-v1.0 (the devkit itself defaults NUPLAN_DATA_ROOT and NUPLAN_EXP_ROOT);
- a plain message and exit code 2 when nuplan-devkit (or one of its dependencies) is not installed, and when
  `number_of_gpus_allocated_per_simulation` asks for a GPU that torch does not see (ray would otherwise wait
  forever for a GPU node: "No available node types can fulfill resource request"): checked on the command line
  before the devkit loads, and on the composed configuration (a value set in a yaml, `+`/`++` overrides) before
  anything is built;
- a note when a benchmark filter is paired with a builder of another split (`scenario_filter=test14-hard` with the
  default `scenario_builder=nuplan_mini` finds no scenarios);
- `--help` ends with this project's config groups, which hydra's own help (listing the primary search path only)
  leaves out.
Workers are the devkit's: `worker=sequential`, `worker=single_machine_thread_pool` and `worker=ray_distributed`
(`number_of_gpus_allocated_per_simulation=0.25` shares one GPU between four simulations).
"""
from __future__ import annotations

import os
import sys
from importlib.resources import files
from pathlib import Path
from contextlib import contextmanager
from typing import Any, Iterator, List, Optional, Sequence

PROG = "nuplan"
SEARCH_PATH = (
    "pkg://rapid_planner.config",
    "pkg://nuplan.planning.script.config.common",
    "pkg://nuplan.planning.script.experiments",
)
# interPlan's runner: its configs between ours and the devkit's (its own scripts list the devkit's simulation group too)
INTERPLAN_SEARCH_PATH = (
    "pkg://rapid_planner.config",
    "pkg://interplan.planning.script.config.common",
    "pkg://interplan.planning.script.config.simulation",
    "pkg://interplan.planning.script.experiments",
    "pkg://nuplan.planning.script.config.common",
    "pkg://nuplan.planning.script.config.simulation",
    "pkg://nuplan.planning.script.experiments",
)
INTERPLAN_HINT = """\
interPlan is not installed in this Python environment ({detail}).
`nuplan interplan_simulation` runs interPlan's runner; install it beside the devkit (it is not on PyPI):
    git clone https://github.com/mh0797/interPlan.git
    pip install --no-deps -e ./interPlan"""
DEFAULT_DATA_ROOT = "~/nuplan/dataset"  # the devkit's own default of NUPLAN_DATA_ROOT
MAP_VERSION = "nuplan-maps-v1.0"

INSTALL_HINT = """\
nuplan-devkit is not installed in this Python environment ({detail}).
`nuplan run_simulation` runs the devkit's simulator; install it (it is not on PyPI) and its run-time dependencies:
    git clone https://github.com/motional/nuplan-devkit.git
    pip install --no-deps -e ./nuplan-devkit          # editable: the hydra configs live in the checkout
    pip install -e ".[nuplan]"                        # this project + versions on which the devkit runs (Py 3.11)
The devkit-free harness needs none of this: see `rapid --help`."""

USAGE = f"""\
usage: {PROG} run_simulation [HYDRA_OVERRIDE ...]
       {PROG} run_simulation --help                  (hydra's help: config groups and defaults)
       {PROG} interplan_simulation [HYDRA_OVERRIDE ...]   (interPlan's runner, interPlan's configs on the path too)

Runs nuplan-devkit's run_simulation with rapid-planner's configs on the hydra search path.

examples:
  {PROG} run_simulation +simulation=closed_loop_nonreactive_agents planner=diffusion_planner \\
      planner.diffusion_planner.checkpoint_path=checkpoints/diffusion_planner \\
      scenario_builder=nuplan_trainval scenario_filter=val14 worker=sequential
  {PROG} run_simulation +simulation=closed_loop_reactive_agents planner=rapid \\
      planner.rapid.checkpoint=BUNDLE \\
      scenario_builder=nuplan_test scenario_filter=test14-hard \\
      worker=ray_distributed number_of_gpus_allocated_per_simulation=0.25
  {PROG} run_simulation +simulation=synthetic_closed_loop_nonreactive_agents planner=rapid \\
      planner.rapid.teacher_checkpoint=T planner.rapid.student_checkpoint=S planner.rapid.critic_checkpoint=C
  (BUNDLE: a folder holding teacher.pt, student.pt, critic.pt; an explicit *_checkpoint path wins over its file)

splits: scenario_filter=val14 with scenario_builder=nuplan_trainval ($NUPLAN_DATA_ROOT/nuplan-v1.1/splits/trainval),
        test14-hard | test14-random with nuplan_test (.../splits/test); the devkit's own builders: nuplan_mini
        (.../splits/mini, the default), nuplan (.../nuplan-v1.1/trainval), nuplan_challenge (.../nuplan-v1.1/test)

project configs (pkg://rapid_planner.config; hydra's --help does not list them):
                 {{groups}}
environment: NUPLAN_DATA_ROOT, NUPLAN_MAPS_ROOT (default $NUPLAN_DATA_ROOT/maps), NUPLAN_EXP_ROOT,
             NUPLAN_MAP_VERSION (default {MAP_VERSION})"""


def project_config_groups(indent: str = " " * 17) -> str:
    """`group=name|name` of the yaml files shipped in `rapid_planner.config`, one a line (for the usage texts)."""
    try:
        root = files("rapid_planner.config")
        parts = []
        for group in sorted((p for p in root.iterdir() if p.is_dir() and not p.name.startswith("_")),
                            key=lambda p: p.name):
            names = sorted(Path(f.name).stem for f in group.iterdir() if f.name.endswith(".yaml"))
            if names:
                prefix = "+simulation" if group.name == "simulation" else group.name
                parts.append(f"{prefix}={'|'.join(names)}")
        return f"\n{indent}".join(parts) or "(none found)"
    except (ImportError, OSError) as err:  # pragma: no cover - a broken install
        return f"(cannot list rapid_planner.config: {err})"


def set_env_defaults(environ: Optional[dict] = None) -> None:
    """Fill in NUPLAN_MAPS_ROOT and NUPLAN_MAP_VERSION when unset (nothing the user set is changed)."""
    env = os.environ if environ is None else environ
    data_root = env.get("NUPLAN_DATA_ROOT") or os.path.expanduser(DEFAULT_DATA_ROOT)
    env.setdefault("NUPLAN_MAPS_ROOT", os.path.join(data_root, "maps"))
    env.setdefault("NUPLAN_MAP_VERSION", MAP_VERSION)


HYDRA_VALUE_FLAGS = {"--config-dir", "-cd", "--config-path", "-cp", "--config-name", "-cn", "--cfg", "-c",
                     "--package", "-p", "--experimental-rerun"}  # hydra's flags that take the next word as value


def hydra_overrides(overrides: Sequence[str], search_path: Sequence[str] = SEARCH_PATH) -> List[str]:
    """The user's overrides plus the search path (unless the user gave `hydra.searchpath` themselves), then hydra's
    own flags with their values (`--cfg job`, `--config-dir DIR`, …) in the order given: hydra's argument parser
    takes no override after a flag, so `--config-dir DIR planner=rapid` works as well as the other order."""
    words, plain, flags, i = list(overrides), [], [], 0
    while i < len(words):
        word = words[i]
        if word.startswith("-"):
            takes_value = word in HYDRA_VALUE_FLAGS and i + 1 < len(words)
            flags += words[i:i + 2] if takes_value else [word]
            i += 2 if takes_value else 1
        else:
            plain.append(word)
            i += 1
    if not any(o.lstrip("+~").startswith("hydra.searchpath=") for o in plain):
        plain.append(f"hydra.searchpath=[{','.join(search_path)}]")
    return plain + flags


GPU_OVERRIDE = "number_of_gpus_allocated_per_simulation"


def gpu_refusal(value: Any, source: str, cuda_available: Optional[bool] = None) -> Optional[str]:
    """The message refusing a GPU fraction `value` (> 0) when no CUDA device is visible, else None."""
    try:
        fraction = float(value) if value is not None else 0.0
    except (TypeError, ValueError):
        return f"{PROG}: {source}: {GPU_OVERRIDE} takes a number (GPUs per simulation, e.g. 0.25), not {value!r}"
    if fraction <= 0:
        return None
    if cuda_available is None:
        import torch

        cuda_available = torch.cuda.is_available()
    if cuda_available:
        return None
    return (f"{PROG}: {source} asks for {fraction:g} GPU per simulation, but no CUDA device is visible here "
            f"(ray would wait for one forever). Drop it or set {GPU_OVERRIDE}=0 to run on the CPU.")


def unavailable_gpu_request(overrides: Sequence[str], cuda_available: Optional[bool] = None) -> Optional[str]:
    """`gpu_refusal` of a numeric `number_of_gpus_allocated_per_simulation=…` override (`+` / `++` too), else None.

    Anything else (a sweep `=0,0.25`, a value from a yaml) is left to `composed_gpu_refusal`.
    """
    for override in overrides:
        key, _, value = override.lstrip("+~").partition("=")
        if key != GPU_OVERRIDE:
            continue
        try:
            float(value)
        except ValueError:
            continue
        refusal = gpu_refusal(value, repr(override), cuda_available)
        if refusal is not None:
            return refusal
    return None


def composed_gpu_refusal(cfg: Any, cuda_available: Optional[bool] = None) -> Optional[str]:
    """`gpu_refusal` of the composed configuration's `number_of_gpus_allocated_per_simulation`."""
    value = cfg.get(GPU_OVERRIDE) if hasattr(cfg, "get") else None
    return gpu_refusal(value, f"the configuration's {GPU_OVERRIDE}={value}", cuda_available)


# benchmark filter → the project builder of its split (the default builder, nuplan_mini, holds none of its logs)
FILTER_BUILDERS = {"val14": "nuplan_trainval", "test14-hard": "nuplan_test", "test14-random": "nuplan_test"}


def split_mismatch_note(scenario_filter: Optional[str], scenario_builder: Optional[str],
                        data_root: Optional[str] = None) -> Optional[str]:
    """A note when a benchmark filter is composed with the builder of another split, else None."""
    expected = FILTER_BUILDERS.get(str(scenario_filter))
    if expected is None or scenario_builder == expected:
        return None
    where = f" (reading {data_root})" if data_root else ""
    return (f"{PROG}: note: scenario_filter={scenario_filter} lists scenarios of another split than "
            f"scenario_builder={scenario_builder}{where}; add scenario_builder={expected} unless that builder points "
            f"at those logs, or the devkit will stop with 'No scenarios found to simulate!'")


@contextmanager
def checked_devkit_run(devkit_module: Any) -> Iterator[None]:
    """Check the composed configuration before the devkit's `run_simulation(cfg)` builds anything.

    The devkit's hydra `main` calls its module-level `run_simulation`; it is wrapped for the duration of the call.
    A refused GPU fraction exits with code 2 (SystemExit passes through hydra's error handling).
    """
    original = devkit_module.run_simulation

    def run_simulation(cfg: Any, *args: Any, **kwargs: Any) -> Any:
        refusal = composed_gpu_refusal(cfg)
        if refusal is not None:
            print(refusal, file=sys.stderr)
            raise SystemExit(2)
        try:
            from hydra.core.hydra_config import HydraConfig

            choices = HydraConfig.get().runtime.choices
            builder = cfg.get("scenario_builder")
            note = split_mismatch_note(choices.get("scenario_filter"), choices.get("scenario_builder"),
                                       builder.get("data_root") if builder is not None else None)
        except (ImportError, ValueError, AttributeError):  # no hydra run context: nothing to compare
            note = None
        if note is not None:
            print(note, file=sys.stderr)
        return original(cfg, *args, **kwargs)

    devkit_module.run_simulation = run_simulation
    try:
        yield
    finally:
        devkit_module.run_simulation = original


def interplan_compat() -> None:
    """interPlan (its last release, 2024) imports `collections.Generator`, an alias Python 3.10 removed (it lives in
    `collections.abc`); restore the alias in this process before interPlan loads. Ray workers are other processes:
    under `worker=ray_distributed` make the same one-word change in your interPlan checkout
    (`from collections.abc import Generator` in `modified_nuplan_scenario.py`)."""
    import collections
    import collections.abc

    if not hasattr(collections, "Generator"):
        collections.Generator = collections.abc.Generator  # type: ignore[attr-defined]


def _devkit_missing(err: ImportError) -> int:
    name = getattr(err, "name", None) or str(err)
    detail = "no module 'nuplan'" if name.split(".")[0] == "nuplan" else f"importing it failed: {err}"
    print(INSTALL_HINT.format(detail=detail), file=sys.stderr)
    return 2


def run_simulation(overrides: Sequence[str], interplan: bool = False) -> int:
    """Run the devkit's simulation entry point (interPlan's with `interplan`) with `overrides`; returns the exit
    code."""
    set_env_defaults()
    refusal = unavailable_gpu_request(overrides)
    if refusal is not None:
        print(refusal, file=sys.stderr)
        return 2
    try:
        import nuplan  # noqa: F401  (first: a clear message when the devkit itself is absent)
        from nuplan.planning.script import run_simulation as devkit_run_simulation
    except ImportError as err:
        return _devkit_missing(err)
    command, search_path = "run_simulation", SEARCH_PATH
    if interplan:
        command, search_path = "interplan_simulation", INTERPLAN_SEARCH_PATH
        interplan_compat()
        try:
            import interplan as _interplan  # noqa: F401
        except ImportError as err:
            print(INTERPLAN_HINT.format(detail=f"importing it failed: {err}"), file=sys.stderr)
            return 2
        from interplan.planning.script import run_simulation as devkit_run_simulation  # its module, same shape
    saved = sys.argv
    sys.argv = [f"{PROG} {command}", *hydra_overrides(overrides, search_path)]
    try:
        with checked_devkit_run(devkit_run_simulation):
            devkit_run_simulation.main()  # hydra parses sys.argv; on error it prints and raises SystemExit(1)
    finally:
        sys.argv = saved
        if any(o in ("-h", "--help") for o in overrides):
            print("\n== rapid-planner configs (on the search path; not listed above) ==\n"
                  + project_config_groups(indent=""))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point of `nuplan`."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(USAGE.format(groups=project_config_groups()))
        return 0
    command, rest = args[0], args[1:]
    if command not in ("run_simulation", "interplan_simulation"):
        print(f"{PROG}: unknown command {command!r} (expected run_simulation or interplan_simulation)\n\n"
              + USAGE.format(groups=project_config_groups()), file=sys.stderr)
        return 2
    return run_simulation(rest, interplan=command == "interplan_simulation")


if __name__ == "__main__":
    sys.exit(main())
