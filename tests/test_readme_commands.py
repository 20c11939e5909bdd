"""Every shell command in README.md's ```bash blocks runs as written, or is skipped for a stated reason.

Each command is classified by `classify`; a command it does not know fails `test_every_readme_command_is_classified`,
so a new README command must be given a check here. The checks are cheap stand-ins for running the command:
- `VAR=…` / `export VAR=…`: run in bash;
- `make T`: `make -n T` (the target exists and expands);
- `rapid …` (also after `torchrun … --no-python`): the real `rapid` argument parser accepts it, and the files it
  names that ship with the repository exist; running it needs what the skip reason says;
- `nuplan run_simulation …` and the devkit's own `run_simulation.py …`: hydra composes the devkit's simulation config
  with the command's overrides and search path (needs nuplan-devkit); the synthetic one also resolves scenarios on
  the tiny synthetic dataset. The simulation runs themselves are tested in tests/test_nuplan_plugin.py.
`test_readme_command_full_run` skips once per command not run whole, with the reason.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
from pathlib import Path
from typing import List, Optional, Tuple

import pytest

from conftest import REPO_ROOT

README = REPO_ROOT / "README.md"
HAS_DEVKIT = importlib.util.find_spec("nuplan") is not None
NEEDS_DATASET = "needs the official nuPlan dataset"
NEEDS_DEVKIT = "needs nuplan-devkit"


def readme_commands(text: str) -> List[str]:
    """The logical shell commands (continuations joined, comments dropped) of the ```bash blocks of `text`."""
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words:
                commands.append(shlex.join(words))
    return commands


def classify(command: str) -> Tuple[str, Optional[str]]:
    """(check, reason the command itself is not run) for one README command; ("unknown", None) if not known."""
    words = shlex.split(command)
    if words[0] == "make":
        long = {"demo": "long: make demo (6-7 min)", "test": "long: make test runs the whole suite",
                "reproduce": "long: make reproduce (2 h)"}
        return "make", long.get(words[1], f"long: make {words[1]}")
    if words[0] == "export" or re.fullmatch(r"[A-Z_]+=\S+", command):
        return "assignment", None
    if words[0] == "pip":
        return "pip", "installs packages into the current environment (make test's .venv is built this way)"
    if words[0] == "torchrun":
        return "rapid", "needs torchrun with 8 GPUs"
    if words[0] == "rapid":
        if "$NUPLAN_DATA_ROOT" in command or "$DP" in command:
            return "rapid", NEEDS_DATASET + " and the official DiffusionPlanner checkpoint"
        if "data/world-large" in command or "runs/large-cache" in command:
            return "rapid", ("long: the large world (generation ~30 min, caching ~45 min, training hours); the same "
                             "commands run small in test_synthetic_data / test_teacher_training / test_diagnose")
        if "--splits" in command:
            return "rapid", ("writes the 60 val logs of the large preset (~2 min); test_synthetic_data writes one split "
                             "of the tiny preset the same way")
        if "runs/critic" in command:
            return "rapid", ("long: the many-actions buffer (30 min) and its critic (10 min); the same commands run "
                             "small in test_replay_buffer / test_iql / test_diagnose")
        if words[1] == "interplan-native":
            return "rapid", ("needs data/synthetic (the default preset, ~3 min) and runs 50 scenarios of 30 s; "
                             "test_interplan_native runs the same on the tiny preset")
        if words[1:3] == ["train-critic", "--buffer"] or words[1] == "distill":
            return "rapid", NEEDS_DATASET + " (its replay buffer / feature cache) and a GPU"
    if words[:2] == ["nuplan", "interplan_simulation"] or (words[0] == "python" and "interplan" in words[1]):
        return "interplan", NEEDS_DATASET + " (interPlan's tokens); tests/test_interplan.py runs it on synthetic data"
    if words[:2] == ["nuplan", "run_simulation"] or (words[0] == "python" and words[1].endswith("run_simulation.py")):
        if "synthetic_closed_loop" in command:
            return "nuplan-synthetic", "long: the closed loop itself runs in tests/test_nuplan_plugin.py"
        gpu = " and a GPU" if "number_of_gpus_allocated_per_simulation=0.25" in command else ""
        return "nuplan", NEEDS_DATASET + gpu
    return "unknown", None


COMMANDS = readme_commands(README.read_text())


def test_readme_has_commands_and_the_extractor_joins_continuations():
    assert len(COMMANDS) >= 10
    assert readme_commands("x\n```bash\na b \\\n  c   # note\n\nd 'e f'\n```\n") == ["a b c", "d 'e f'"]
    assert any(c.startswith("nuplan run_simulation") and "test14-hard" in c for c in COMMANDS)


def test_every_readme_command_is_classified():
    unknown = [c for c in COMMANDS if classify(c)[0] == "unknown"]
    assert not unknown, f"README commands without a check in tests/test_readme_commands.py: {unknown}"
    assert classify("rm -rf runs") == ("unknown", None)


@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[1] is not None])
def test_readme_command_full_run(command):
    """The commands whose check below is a stand-in: each one's reason for not running it whole."""
    pytest.skip(f"not run as a whole: {classify(command)[1]}")


@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "assignment"])
def test_assignments_run(command, tmp_path):
    out = subprocess.run(["bash", "-c", f"{command} && env"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=30, env={"PATH": os.environ["PATH"], "HOME": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    names = re.findall(r"([A-Z_]+)=", command)
    assert names and all(f"{name}=" in out.stdout for name in names if command.startswith("export"))


@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "make"])
def test_make_targets_exist(command):
    target = shlex.split(command)[1]
    out = subprocess.run(["make", "-n", target], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip(), f"make -n {target} expands to nothing"


@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "rapid"])
def test_rapid_commands_parse(command):
    from rapid_planner.cli import build_parser

    words = shlex.split(os.path.expandvars(command))
    if words[0] == "torchrun":
        words = words[words.index("--no-python") + 1:]
    args = build_parser().parse_args(words[1:])  # argparse exits (SystemExit) on an unknown flag or a bad value
    assert callable(args.func)
    for i, word in enumerate(words):
        if word == "--config":
            assert (REPO_ROOT / words[i + 1]).is_file(), f"{command}: {words[i + 1]} does not exist"


def _compose(words: List[str]):
    """The devkit's simulation config composed with a README command's overrides (and its search path)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from rapid_planner.nuplan.run_simulation import INTERPLAN_SEARCH_PATH, SEARCH_PATH, hydra_overrides

    overrides = words[2:]
    if words[0] == "nuplan":
        overrides = hydra_overrides(overrides, INTERPLAN_SEARCH_PATH if words[1] == "interplan_simulation"
                                    else SEARCH_PATH)
    else:
        assert any(o.startswith("hydra.searchpath=") for o in overrides), "the devkit script needs the search path"
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="nuplan.planning.script.config.simulation", version_base=None):
        return compose(config_name="default_simulation", overrides=overrides, return_hydra_config=True)


@pytest.fixture
def nuplan_env(monkeypatch, tmp_path):
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(tmp_path / "dataset"))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(tmp_path / "dataset" / "maps"))
    monkeypatch.setenv("NUPLAN_EXP_ROOT", str(tmp_path / "exp"))
    return tmp_path / "dataset"


@pytest.mark.nuplan
@pytest.mark.skipif(not HAS_DEVKIT, reason=NEEDS_DEVKIT)
@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "nuplan"])
def test_nuplan_commands_compose(command, nuplan_env):
    from rapid_planner.nuplan.run_simulation import FILTER_BUILDERS, composed_gpu_refusal

    words = shlex.split(command)
    cfg = _compose(words)
    choices = cfg.hydra.runtime.choices
    assert choices["scenario_builder"] == FILTER_BUILDERS[choices["scenario_filter"]], command
    assert cfg.scenario_builder.data_root.startswith(str(nuplan_env / "nuplan-v1.1" / "splits"))
    planner = choices["planner"]
    assert cfg.planner[planner]._target_.startswith("rapid_planner.nuplan.planners.")
    if "number_of_gpus_allocated_per_simulation=0.25" in command:
        assert cfg.number_of_gpus_allocated_per_simulation == 0.25
        assert "no CUDA device is visible" in composed_gpu_refusal(cfg, cuda_available=False)


HAS_INTERPLAN = HAS_DEVKIT and importlib.util.find_spec("interplan") is not None


@pytest.mark.nuplan
@pytest.mark.skipif(not HAS_INTERPLAN, reason="needs nuplan-devkit and interPlan")
@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "interplan"])
def test_interplan_commands_compose(command, nuplan_env):
    cfg = _compose(shlex.split(command))
    choices = cfg.hydra.runtime.choices
    assert choices["scenario_filter"] == "interplan10" and len(cfg.scenario_filter.scenario_tokens) == 80
    assert cfg.scenario_builder._target_.endswith("NuPlanModifiedScenarioBuilder")
    assert cfg.planner[choices["planner"]]._target_.startswith("rapid_planner.nuplan.planners.")


@pytest.mark.nuplan
@pytest.mark.slow
@pytest.mark.skipif(not HAS_DEVKIT, reason=NEEDS_DEVKIT)
@pytest.mark.parametrize("command", [c for c in COMMANDS if classify(c)[0] == "nuplan-synthetic"])
def test_synthetic_nuplan_command_finds_scenarios(command, synthetic_tiny, monkeypatch, tmp_path):
    from nuplan.planning.script.builders.scenario_builder import extract_scenarios_from_dataset
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(synthetic_tiny))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(synthetic_tiny / "maps"))
    monkeypatch.setenv("NUPLAN_EXP_ROOT", str(tmp_path / "exp"))
    monkeypatch.chdir(REPO_ROOT)  # the README's checkpoint path is relative to the repository
    cfg = _compose(shlex.split(command))
    assert Path(cfg.planner.rapid.checkpoint).is_dir()
    scenarios = extract_scenarios_from_dataset(cfg, Sequential())
    assert len(scenarios) > 0
