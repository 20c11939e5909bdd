"""The nuPlan plugin: packaging of the hydra configs, the `nuplan` console script, and (with nuplan-devkit installed)
the planners inside a devkit `Simulation` and a full `nuplan run_simulation` on the official_features data and on a
tiny generated synthetic dataset (non-reactive and reactive, `planner.rapid.checkpoint=<bundle>`).

Without the devkit only the first group runs; the others skip with the reason.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import OFFICIAL_FEATURES, REPO_ROOT, require_path

CONFIG = REPO_ROOT / "config"
HAS_DEVKIT = importlib.util.find_spec("nuplan") is not None
needs_devkit = pytest.mark.skipif(not HAS_DEVKIT, reason="nuplan-devkit is not installed (run in the devkit venv)")
SCENARIO_TOKENS = ("5b6655189736896c", "9056d2c446f9af15")  # tagged scenarios of the official_features logs
BLOCK_DEVKIT = "import sys; sys.modules['nuplan'] = None\n"  # makes `import nuplan` fail as if it were absent


def _run_python(code: str, env=None, timeout=120):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO_ROOT, env=env)


def _targets(node):
    if isinstance(node, dict):
        if "_target_" in node:
            yield node["_target_"]
        for value in node.values():
            yield from _targets(value)
    elif isinstance(node, list):
        for value in node:
            yield from _targets(value)


def _defines_class(module: str, cls: str) -> bool:
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin, f"module {module} not found"
    tree = ast.parse(Path(spec.origin).read_text())
    return any(isinstance(n, ast.ClassDef) and n.name == cls for n in tree.body)


# ------------------------------------------------------------------------------------------------ devkit-free
def test_package_imports_without_the_devkit():
    out = _run_python(BLOCK_DEVKIT + (
        "import rapid_planner.nuplan as n, rapid_planner.nuplan.run_simulation, rapid_planner.policy.model_cache\n"
        "import rapid_planner.nuplan.scene_adapter, rapid_planner.config\n"
        "try:\n    n.RAPiDPlanner\nexcept ImportError:\n    print('planner needs devkit')\n"))
    assert out.returncode == 0, out.stderr
    assert "planner needs devkit" in out.stdout


def test_yaml_files_parse_and_name_existing_classes():
    files = sorted(CONFIG.rglob("*.yaml"))
    groups = {p.parent.name for p in files}
    assert {"planner", "scenario_filter", "scenario_builder", "simulation"} <= groups
    checked = 0
    for path in files:
        data = yaml.safe_load(path.read_text())
        assert isinstance(data, dict) and data, path
        for target in _targets(data):
            module, cls = target.rsplit(".", 1)
            if module.startswith("rapid_planner."):
                assert _defines_class(module, cls), f"{path}: {target} does not exist"
                checked += 1
            elif HAS_DEVKIT:
                assert hasattr(importlib.import_module(module), cls), f"{path}: {target} does not exist"
    assert checked == 2
    planners = {p.stem: yaml.safe_load(p.read_text()) for p in (CONFIG / "planner").glob("*.yaml")}
    assert planners["diffusion_planner"]["diffusion_planner"]["checkpoint_path"] == "???"
    rapid = planners["rapid"]["rapid"]  # one bundle folder or three explicit paths: the planner checks which
    assert [rapid[k] for k in ("checkpoint", "teacher_checkpoint", "student_checkpoint", "critic_checkpoint")] == [
        None] * 4
    assert (rapid["num_candidates"], rapid["nfe"], rapid["selection"]) == (32, 2, "critic")
    for body in planners.values():
        assert next(iter(body.values()))["_convert_"] == "all"


def test_public_split_token_lists():
    val14 = yaml.safe_load((CONFIG / "scenario_filter" / "val14.yaml").read_text())
    hard = yaml.safe_load((CONFIG / "scenario_filter" / "test14-hard.yaml").read_text())
    for data, count in ((val14, 1118), (hard, 272)):
        tokens = data["scenario_tokens"]
        assert len(tokens) == len(set(tokens)) == count
        assert all(isinstance(t, str) and len(t) == 16 and int(t, 16) >= 0 for t in tokens)
        assert len(data["scenario_types"]) == 14
    assert val14["log_names"] == "${splitter.log_splits.val}"


def test_every_package_is_listed_in_pyproject():
    tomllib = pytest.importorskip("tomllib", reason="tomllib needs Python >= 3.11")
    listed = set(tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO_ROOT).parts) for p in (REPO_ROOT / "rapid_planner").rglob("__init__.py")}
    found |= {".".join(("rapid_planner", "config") + p.parent.relative_to(CONFIG).parts)
              for p in CONFIG.rglob("__init__.py")}
    assert found - listed == set(), "add these packages to [tool.setuptools] packages in pyproject.toml"
    assert listed - found == set()


def test_configs_resolve_as_a_package():
    from importlib.resources import files

    root = files("rapid_planner.config")
    assert root.joinpath("planner", "rapid.yaml").is_file()
    assert root.joinpath("scenario_filter", "test14-hard.yaml").is_file()


def test_help_lists_the_project_configs():
    from rapid_planner.nuplan.run_simulation import main

    out = _run_python(BLOCK_DEVKIT + "from rapid_planner.nuplan.run_simulation import main; raise SystemExit(main(['--help']))")
    assert out.returncode == 0, out.stderr
    assert "run_simulation" in out.stdout and "planner=diffusion_planner|rapid" in out.stdout
    assert "scenario_filter=" in out.stdout and "test14-hard" in out.stdout
    assert main(["no_such_command"]) == 2


@needs_devkit
@pytest.mark.nuplan
def test_hydra_help_ends_with_the_project_configs(tmp_path):
    """Hydra's own --help lists the devkit's groups only; `nuplan run_simulation --help` appends ours."""
    env = dict(os.environ, NUPLAN_DATA_ROOT=str(tmp_path / "data"), NUPLAN_EXP_ROOT=str(tmp_path / "exp"))
    out = _run_python("from rapid_planner.nuplan.run_simulation import main\n"
                      "raise SystemExit(main(['run_simulation', '--help']))", env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    hydra_part, _, ours = out.stdout.partition("== rapid-planner configs")
    assert "== Configuration groups ==" in hydra_part
    from rapid_planner.nuplan.run_simulation import project_config_groups

    assert "planner=diffusion_planner|rapid" in ours and "test14-hard" in ours
    assert project_config_groups(indent="") in ours  # every shipped group, as the installed package has them


def test_missing_devkit_says_what_to_install():
    out = _run_python(BLOCK_DEVKIT + "from rapid_planner.nuplan.run_simulation import main\n"
                      "raise SystemExit(main(['run_simulation', 'planner=rapid']))")
    assert out.returncode == 2
    assert "nuplan-devkit is not installed" in out.stderr and "pip install --no-deps -e" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_gpu_fraction_without_a_gpu_is_refused():
    """Ray would wait forever for a GPU node; the bridge refuses before starting anything (devkit or not)."""
    from rapid_planner.nuplan.run_simulation import composed_gpu_refusal, unavailable_gpu_request

    asked = ["planner=rapid", "worker=ray_distributed", "number_of_gpus_allocated_per_simulation=0.25"]
    assert "no CUDA device is visible" in unavailable_gpu_request(asked, cuda_available=False)
    assert unavailable_gpu_request(asked, cuda_available=True) is None
    assert unavailable_gpu_request(["number_of_gpus_allocated_per_simulation=0"], cuda_available=False) is None
    assert unavailable_gpu_request(["planner=rapid"], cuda_available=False) is None
    for spelling in ("+", "++"):  # append / force-add overrides are the same request
        assert "no CUDA device" in unavailable_gpu_request([f"{spelling}{asked[-1]}"], cuda_available=False)
    # a sweep or a non-number is left to the composed configuration's check, which sees every source (yaml too)
    assert unavailable_gpu_request(["number_of_gpus_allocated_per_simulation=0,0.25"], cuda_available=False) is None
    cfg = {"number_of_gpus_allocated_per_simulation": 0.5}
    message = composed_gpu_refusal(cfg, cuda_available=False)
    assert "0.5 GPU per simulation" in message and "no CUDA device is visible" in message
    assert "number_of_gpus_allocated_per_simulation=0 to run on the CPU" in message
    assert composed_gpu_refusal(cfg, cuda_available=True) is None
    assert composed_gpu_refusal({"number_of_gpus_allocated_per_simulation": None}, cuda_available=False) is None
    assert "takes a number" in composed_gpu_refusal({"number_of_gpus_allocated_per_simulation": "x"}, False)
    out = _run_python("import torch; torch.cuda.is_available = lambda: False\n"
                      "from rapid_planner.nuplan.run_simulation import main\n"
                      "raise SystemExit(main(['run_simulation', 'number_of_gpus_allocated_per_simulation=0.25']))")
    assert out.returncode == 2 and "no CUDA device is visible" in out.stderr and "Traceback" not in out.stderr


@needs_devkit
@pytest.mark.nuplan
def test_a_gpu_fraction_from_a_config_file_is_refused(tmp_path):
    """The composed configuration is checked too: a fraction set in a yaml (here an experiment on a user search path
    entry) is refused with exit code 2 before the devkit builds anything."""
    from rapid_planner.nuplan.run_simulation import SEARCH_PATH

    (tmp_path / "resources").mkdir()
    (tmp_path / "resources" / "gpu_quarter.yaml").write_text(
        "# @package _global_\nnumber_of_gpus_allocated_per_simulation: 0.25\n")
    search = f"hydra.searchpath=[file://{tmp_path},{','.join(SEARCH_PATH)}]"
    overrides = ["+simulation=closed_loop_nonreactive_agents", "+resources=gpu_quarter",
                 "planner=idm_planner", "worker=ray_distributed", search]
    env = dict(os.environ, NUPLAN_DATA_ROOT=str(tmp_path / "data"), NUPLAN_EXP_ROOT=str(tmp_path / "exp"))
    out = _run_python("import torch; torch.cuda.is_available = lambda: False\n"
                      "from rapid_planner.nuplan.run_simulation import main\n"
                      f"raise SystemExit(main(['run_simulation', *{overrides!r}]))", env=env, timeout=300)
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    assert "number_of_gpus_allocated_per_simulation=0.25 asks for 0.25 GPU per simulation" in out.stderr
    assert "Traceback" not in out.stderr


def test_search_path_and_env_defaults():
    from rapid_planner.nuplan.run_simulation import SEARCH_PATH, hydra_overrides, set_env_defaults

    overrides = hydra_overrides(["planner=rapid"])
    assert overrides[0] == "planner=rapid"
    assert overrides[1] == f"hydra.searchpath=[{','.join(SEARCH_PATH)}]"
    assert SEARCH_PATH[0] == "pkg://rapid_planner.config" and "pkg://nuplan.planning.script.experiments" in SEARCH_PATH
    mine = ["hydra.searchpath=[file:///x]"]
    assert hydra_overrides(mine) == mine
    # overrides before hydra's own flags (its parser takes no override after them), flags keep their values
    assert hydra_overrides(["planner=rapid", "--cfg", "job"])[1].startswith("hydra.searchpath=")
    moved = hydra_overrides(["--config-dir", "/c", "planner=rapid", "--cfg", "job", "seed=1"])
    assert moved[0] == "planner=rapid" and moved[1] == "seed=1" and moved[2].startswith("hydra.searchpath=")
    assert moved[3:] == ["--config-dir", "/c", "--cfg", "job"]
    from rapid_planner.nuplan.run_simulation import INTERPLAN_SEARCH_PATH

    assert INTERPLAN_SEARCH_PATH[0] == SEARCH_PATH[0] and INTERPLAN_SEARCH_PATH[-1] == SEARCH_PATH[-1]
    assert hydra_overrides(["a=b"], INTERPLAN_SEARCH_PATH)[1] == f"hydra.searchpath=[{','.join(INTERPLAN_SEARCH_PATH)}]"
    env = {"NUPLAN_DATA_ROOT": "/data"}
    set_env_defaults(env)
    assert env == {"NUPLAN_DATA_ROOT": "/data", "NUPLAN_MAPS_ROOT": os.path.join("/data", "maps"),
                   "NUPLAN_MAP_VERSION": "nuplan-maps-v1.0"}
    env = {"NUPLAN_DATA_ROOT": "/data", "NUPLAN_MAPS_ROOT": "/m", "NUPLAN_MAP_VERSION": "v2"}
    set_env_defaults(env)
    assert env["NUPLAN_MAPS_ROOT"] == "/m" and env["NUPLAN_MAP_VERSION"] == "v2"


def test_model_cache_loads_once_per_key_and_is_bounded():
    from rapid_planner.policy import model_cache

    model_cache.clear()
    calls = []
    first = model_cache.cached(("a", 1), lambda: calls.append(1) or object())
    assert model_cache.cached(("a", 1), lambda: calls.append(1) or object()) is first
    assert len(calls) == 1
    for i in range(model_cache.MAX_ENTRIES + 2):
        model_cache.cached(("b", i), object)
    assert model_cache.size() == model_cache.MAX_ENTRIES
    assert model_cache.cached(("a", 1), object) is not first  # evicted (least recently used)
    model_cache.clear()
    assert model_cache.resolve_device("cpu") == "cpu"
    assert model_cache.resolve_device("auto") in ("cpu", "cuda")


def test_checkpoint_bundle_resolution(tmp_path):
    from rapid_planner.policy.bundle import BUNDLE_FILES, BundleError, resolve_checkpoints
    from rapid_planner.training import iql, teacher_training

    assert BUNDLE_FILES == {"teacher": teacher_training.TEACHER_FILE, "student": "student.pt",
                            "critic": iql.CRITIC_FILE}  # the names the training stages write
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    for name in ("teacher.pt", "student.pt"):
        (bundle / name).write_bytes(b"x")
    with pytest.raises(BundleError, match=r"bundle .*bundle: critic\.pt is missing"):
        resolve_checkpoints(bundle)
    # Without critic.pt the bundle still serves a selection that needs no critic.
    assert resolve_checkpoints(bundle, critic_required=False) == (str(bundle / "teacher.pt"),
                                                                  str(bundle / "student.pt"), None)
    (bundle / "critic.pt").write_bytes(b"x")
    assert resolve_checkpoints(str(bundle)) == tuple(str(bundle / n) for n in ("teacher.pt", "student.pt", "critic.pt"))
    # Explicit paths win over the bundle's file of the same role; hydra's "???" / "" count as unset.
    assert resolve_checkpoints(bundle, teacher="official/dp", critic="???") == (
        "official/dp", str(bundle / "student.pt"), str(bundle / "critic.pt"))
    (bundle / "student.pt").unlink()
    with pytest.raises(BundleError, match="student.pt is missing"):
        resolve_checkpoints(bundle)
    assert resolve_checkpoints(bundle, student="s.pt")[1] == "s.pt"
    with pytest.raises(BundleError, match="not a folder"):
        resolve_checkpoints(tmp_path / "nowhere")
    # No bundle: the explicit paths alone, as before.
    assert resolve_checkpoints(None, "t", "s", "c") == ("t", "s", "c")
    assert resolve_checkpoints("", "t", "s", None, critic_required=False) == ("t", "s", None)
    with pytest.raises(ValueError, match=r"planner\.rapid\.checkpoint=.*planner\.rapid\.student_checkpoint"):
        resolve_checkpoints(None, teacher="t")
    with pytest.raises(ValueError, match="critic"):
        resolve_checkpoints(None, "t", "s")


# ------------------------------------------------------------------------------------------------ with devkit
@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    data = require_path(OFFICIAL_FEATURES / "data")
    maps = tmp_path_factory.mktemp("maps") / "maps"
    shutil.copytree(data / "maps", maps)  # the devkit writes `.maplocks/` into the maps root
    for path in maps.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    return data, maps


@pytest.fixture(scope="module")
def small_teacher(tmp_path_factory):
    from rapid_planner.models.diffusion_planner import DiffusionPlannerConfig
    from rapid_planner.teacher import Teacher

    path = tmp_path_factory.mktemp("ckpt") / "teacher_small.pt"
    Teacher.untrained(DiffusionPlannerConfig.small(), seed=0).save(path)
    return path


def _compose(overrides):
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from rapid_planner.nuplan.run_simulation import hydra_overrides

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="nuplan.planning.script.config.simulation", version_base=None):
        return compose(config_name="default_simulation", overrides=hydra_overrides(overrides))


@pytest.mark.slow
@needs_devkit
@pytest.mark.nuplan
def test_hydra_instantiates_both_planners(roots, small_teacher, monkeypatch):
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate
    from omegaconf.errors import MissingMandatoryValue

    from rapid_planner.nuplan.planners import DiffusionPlannerPlanner, RAPiDPlanner

    data, maps = roots
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(data))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(maps))
    monkeypatch.setenv("NUPLAN_EXP_ROOT", str(maps.parent / "exp"))
    cfg = _compose(["+simulation=synthetic_closed_loop_reactive_agents", "planner=diffusion_planner",
                    f"planner.diffusion_planner.checkpoint_path={small_teacher}", "scenario_filter=val14"])
    assert cfg.scenario_builder.data_root.endswith("nuplan-v1.1/splits/test")
    assert cfg.observation._target_.endswith("IDMAgents") and len(cfg.scenario_filter.scenario_tokens) == 1118
    planner = instantiate(cfg.planner.diffusion_planner)
    assert isinstance(planner, DiffusionPlannerPlanner)
    assert planner._checkpoint_path == str(small_teacher) and planner._num_threads == 1
    assert planner.requires_scenario is False and planner.observation_type().__name__ == "DetectionsTracks"

    cfg = _compose(["+simulation=closed_loop_nonreactive_agents", "planner=rapid", "planner.rapid.teacher_checkpoint=t",
                    "planner.rapid.student_checkpoint=s", "planner.rapid.critic_checkpoint=c", "planner.rapid.nfe=1"])
    rapid = instantiate(cfg.planner.rapid)
    assert isinstance(rapid, RAPiDPlanner)
    assert rapid._deploy == {"num_candidates": 32, "nfe": 1, "selection": "critic"}
    assert (rapid._teacher_checkpoint, rapid._student_checkpoint, rapid._critic_checkpoint) == ("t", "s", "c")

    # The single override: one bundle folder; an explicit path still wins over the bundle's file.
    bundle = maps.parent / "bundle"
    bundle.mkdir(exist_ok=True)
    for name in ("teacher.pt", "student.pt", "critic.pt"):
        (bundle / name).write_bytes(b"x")  # only resolved here; nothing is loaded before initialize()
    cfg = _compose(["+simulation=closed_loop_nonreactive_agents", "planner=rapid", f"planner.rapid.checkpoint={bundle}",
                    f"planner.rapid.teacher_checkpoint={small_teacher}"])
    rapid = instantiate(cfg.planner.rapid)
    assert (rapid._teacher_checkpoint, rapid._student_checkpoint, rapid._critic_checkpoint) == (
        str(small_teacher), str(bundle / "student.pt"), str(bundle / "critic.pt"))
    with pytest.raises(InstantiationException, match=r"critic\.pt is missing"):
        (bundle / "critic.pt").unlink()
        instantiate(cfg.planner.rapid)
    with pytest.raises(InstantiationException, match=r"planner\.rapid\.checkpoint="):
        cfg = _compose(["+simulation=closed_loop_nonreactive_agents", "planner=rapid"])
        instantiate(cfg.planner.rapid)
    with pytest.raises(MissingMandatoryValue):
        cfg = _compose(["+simulation=closed_loop_nonreactive_agents", "planner=diffusion_planner"])
        instantiate(cfg.planner.diffusion_planner)


def _devkit_scenarios(data, maps, tokens):
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES

    logs = sorted(str(p) for p in (data / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
    mapping = ScenarioMapping({name: (15.0, -3.0) for name in DEVKIT_MAPPED_TYPES}, 0.5)
    builder = NuPlanScenarioBuilder(str(data), str(maps), str(data), logs, "nuplan-maps-v1.0",
                                    scenario_mapping=mapping)
    flt = ScenarioFilter(None, list(tokens), None, None, None, None, None, None, False, True, False)
    return builder.get_scenarios(flt, Sequential())


@pytest.fixture(scope="module")
def rapid_checkpoints(small_teacher):
    """(teacher, student, critic) paths: untrained networks sized for the small teacher, in one bundle folder."""
    pytest.importorskip("rapid_planner.deploy", reason="rapid_planner/deploy.py (RAPiDPolicy) is not written yet")
    from rapid_planner.models.critic import Critic, CriticConfig, save_critic
    from rapid_planner.models.student import ConsistencyStudent, save_student
    from rapid_planner.teacher import Teacher

    teacher = Teacher.from_checkpoint(small_teacher)
    folder = small_teacher.parent / "bundle"
    folder.mkdir()
    shutil.copyfile(small_teacher, folder / "teacher.pt")
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    save_student(folder / "student.pt", ConsistencyStudent.from_teacher(teacher))
    ego = teacher.state_normalizer
    config = CriticConfig.for_teacher(teacher.config.hidden_dim, state_mean=ego.mean[0, 0].tolist(),
                                      state_std=ego.std[0, 0].tolist(), hidden_dim=64)
    save_critic(folder / "critic.pt", Critic(config))
    # A critic that also reads the ego's speed, acceleration and yaw rate (issue 18): the adapter must pass them.
    ego_config = CriticConfig.for_teacher(teacher.config.hidden_dim, state_mean=ego.mean[0, 0].tolist(),
                                          state_std=ego.std[0, 0].tolist(), hidden_dim=64, ego_dynamics=True)
    save_critic(folder / "critic_ego.pt", Critic(ego_config))
    return folder / "teacher.pt", folder / "student.pt", folder / "critic.pt"


def _devkit_simulation(scenario):
    """A devkit Simulation of `scenario`: log observations, perfect tracking, no callbacks, 2 s of history."""
    from nuplan.planning.simulation.callback.multi_callback import MultiCallback
    from nuplan.planning.simulation.controller.perfect_tracking import PerfectTrackingController
    from nuplan.planning.simulation.observation.tracks_observation import TracksObservation
    from nuplan.planning.simulation.simulation import Simulation
    from nuplan.planning.simulation.simulation_setup import SimulationSetup
    from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
        StepSimulationTimeController,
    )

    setup = SimulationSetup(StepSimulationTimeController(scenario), TracksObservation(scenario),
                            PerfectTrackingController(scenario), scenario)
    simulation = Simulation(setup, MultiCallback([]), simulation_history_buffer_duration=2.0)
    return simulation


def _first_devkit_plan(planner, scenario) -> np.ndarray:
    """The planner's first plan under the devkit: [80, 3] rear-axle x, y, heading after the current state."""
    simulation = _devkit_simulation(scenario)
    planner.initialize(simulation.initialize())
    states = planner.compute_trajectory(simulation.get_planner_input()).get_sampled_trajectory()[1:]
    return np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])


def _first_harness_plan(planner, data, maps, scenario) -> np.ndarray:
    """The harness planner's first plan of the same scenario, on the reader's scene."""
    from rapid_planner.data.scene_builder import NuPlanDataset

    planner.initialize(None)
    return planner.compute_plan(NuPlanDataset(data, maps, "mini").builder(scenario.token, (0,)).build(0))


def _simulate(planner, scenario, steps):
    """`steps` closed-loop steps of a devkit Simulation (perfect tracking); checks every returned trajectory."""
    simulation = _devkit_simulation(scenario)
    initialization = simulation.initialize()
    planner.initialize(initialization)
    for _ in range(steps):
        planner_input = simulation.get_planner_input()
        current = planner_input.history.current_state[0]
        trajectory = planner.compute_trajectory(planner_input)
        states = trajectory.get_sampled_trajectory()
        assert len(states) == 81
        assert states[0] is current
        times = np.array([s.time_point.time_us for s in states]) - current.time_point.time_us
        np.testing.assert_allclose(times, np.arange(81) * 100_000, atol=1)  # the devkit truncates float seconds
        xy = np.array([[s.rear_axle.x, s.rear_axle.y] for s in states])
        assert np.all(np.isfinite(xy)) and np.abs(xy[1:] - xy[0]).max() < 500.0
        simulation.propagate(trajectory)
    assert simulation.get_planner_input().iteration.index == steps
    return initialization


def _check_report(planner, steps):
    from nuplan.planning.simulation.planner.planner_report import MLPlannerReport

    report = planner.generate_planner_report()
    assert isinstance(report, MLPlannerReport)
    assert len(report.compute_trajectory_runtimes) == len(report.feature_building_runtimes) == steps
    assert len(report.inference_runtimes) == steps
    total, parts = np.array(report.compute_trajectory_runtimes), np.add(report.feature_building_runtimes,
                                                                         report.inference_runtimes)
    assert np.all(parts > 0) and np.all(parts <= total)
    assert planner.generate_planner_report().compute_trajectory_runtimes == []  # cleared


@needs_devkit
@pytest.mark.nuplan
def test_teacher_planner_drives_a_devkit_simulation(roots, small_teacher):
    from rapid_planner.policy import model_cache
    from rapid_planner.nuplan.planners import DiffusionPlannerPlanner

    data, maps = roots
    (scenario,) = _devkit_scenarios(data, maps, SCENARIO_TOKENS[:1])
    model_cache.clear()
    planner = DiffusionPlannerPlanner(checkpoint_path=str(small_teacher), device="cpu", num_threads=1)
    initialization = _simulate(planner, scenario, steps=4)

    # A second planner of the same process reuses the loaded network.
    other = DiffusionPlannerPlanner(checkpoint_path=str(small_teacher), device="cpu")
    other.initialize(initialization)
    assert other._step.model is planner._step.model and model_cache.size() == 1

    # Pickled (as the devkit's simulation log does) without the network or the map.
    clone = pickle.loads(pickle.dumps(planner))
    assert clone._step is None and clone._adapter is None
    assert clone._checkpoint_path == str(small_teacher)
    assert len(pickle.dumps(planner)) < 50_000
    _check_report(planner, steps=4)
    model_cache.clear()


@needs_devkit
@pytest.mark.nuplan
def test_rapid_planner_drives_a_devkit_simulation(roots, rapid_checkpoints):
    from rapid_planner.policy import model_cache
    from rapid_planner.nuplan.planners import RAPiDPlanner

    data, maps = roots
    (scenario,) = _devkit_scenarios(data, maps, SCENARIO_TOKENS[:1])
    teacher, student, critic = (str(p) for p in rapid_checkpoints)
    model_cache.clear()
    planner = RAPiDPlanner(teacher, student, critic, num_candidates=8, nfe=2, device="cpu", num_threads=1)
    planner_initialization = _simulate(planner, scenario, steps=3)
    assert planner._step.model.config.num_candidates == 8 and planner._step.model.critic is not None
    assert planner.last_timings["total"] > 0
    # The same networks named by their bundle folder: the same files, so the process's cached policy is reused.
    bundled = RAPiDPlanner(checkpoint=str(Path(teacher).parent), num_candidates=8, nfe=2, device="cpu")
    bundled.initialize(planner_initialization)
    # Two entries: the teacher network (shared with the teacher baseline) and the RAPiD policy built on it.
    assert bundled._step.model is planner._step.model and model_cache.size() == 2
    assert len(pickle.dumps(planner)) < 50_000
    _check_report(planner, steps=3)
    with pytest.raises(ValueError, match="critic_checkpoint"):
        RAPiDPlanner(teacher, student, None, selection="critic")
    model_cache.clear()


@needs_devkit
@pytest.mark.nuplan
@pytest.mark.parametrize("kind", ["teacher", "rapid", "rapid-ego-critic"])
def test_harness_and_devkit_planners_give_the_same_plan(roots, small_teacher, rapid_checkpoints, kind):
    """The same scene and seed plan the same in the harness (`sim.planner`) and under the devkit (`nuplan.planners`):
    both wrap one `PolicyStep` and draw each scenario's noise from a CPU generator seeded at `initialize`."""
    from rapid_planner.nuplan import planners as devkit_planners
    from rapid_planner.sim import learned_planner as harness_planners

    data, maps = roots
    (scenario,) = _devkit_scenarios(data, maps, SCENARIO_TOKENS[:1])
    teacher, student, critic = (str(p) for p in rapid_checkpoints)
    if kind == "teacher":
        devkit = devkit_planners.DiffusionPlannerPlanner(checkpoint_path=teacher, device="cpu", seed=3)
        harness = harness_planners.TeacherPlanner(checkpoint=teacher, device="cpu", seed=3)
    else:
        if kind == "rapid-ego-critic":
            critic = str(Path(critic).with_name("critic_ego.pt"))
        devkit = devkit_planners.RAPiDPlanner(teacher, student, critic, num_candidates=8, device="cpu", seed=3)
        harness = harness_planners.RAPiDPlanner(teacher, student, critic, device="cpu", seed=3, num_candidates=8)
    theirs = _first_devkit_plan(devkit, scenario)
    ours = _first_harness_plan(harness, data, maps, scenario)
    assert ours.shape == theirs.shape == (80, 3)
    assert np.abs(ours - theirs).max() < 1e-3  # the two scenes agree to 1e-6 (test_scene_adapter_parity)
    if kind != "teacher":
        assert devkit._step.model.critic.config.ego_dynamics == (kind == "rapid-ego-critic")


@needs_devkit
@pytest.mark.nuplan
def test_devkit_rapid_planner_with_pdm_selection_needs_no_critic(roots, rapid_checkpoints):
    """planner.rapid.selection=pdm: no critic, the scorer ranks the K candidates on the devkit's scene, the same
    pick and plan as the harness planner on the reader's scene."""
    from rapid_planner.nuplan import planners as devkit_planners
    from rapid_planner.policy import model_cache
    from rapid_planner.sim import learned_planner as harness_planners

    data, maps = roots
    (scenario,) = _devkit_scenarios(data, maps, SCENARIO_TOKENS[:1])
    teacher, student, _ = (str(p) for p in rapid_checkpoints)
    model_cache.clear()
    devkit = devkit_planners.RAPiDPlanner(teacher, student, None, num_candidates=8, device="cpu", seed=3,
                                          selection="pdm")
    theirs = _first_devkit_plan(devkit, scenario)
    assert devkit._step.model.critic is None and "pdm_ms" in devkit.last_timings
    harness = harness_planners.RAPiDPlanner(teacher, student, None, device="cpu", seed=3, num_candidates=8,
                                            selection="pdm")
    ours = _first_harness_plan(harness, data, maps, scenario)
    assert np.abs(ours - theirs).max() < 1e-3
    assert int(harness.last.index[0]) == int(harness.last.scores[0].argmax())
    model_cache.clear()


@needs_devkit
@pytest.mark.nuplan
def test_devkit_rapid_planner_with_cascade_selection(roots, rapid_checkpoints):
    """planner.rapid.selection=cascade (deploy_overrides.cascade_top): needs the critic; the scorer's pick among the
    critic's best, the same pick and plan as the harness planner on the reader's scene."""
    from rapid_planner.nuplan import planners as devkit_planners
    from rapid_planner.policy import model_cache
    from rapid_planner.sim import learned_planner as harness_planners

    data, maps = roots
    (scenario,) = _devkit_scenarios(data, maps, SCENARIO_TOKENS[:1])
    teacher, student, critic = (str(p) for p in rapid_checkpoints)
    with pytest.raises(ValueError, match="critic"):
        devkit_planners.RAPiDPlanner(teacher, student, None, selection="cascade")
    model_cache.clear()
    devkit = devkit_planners.RAPiDPlanner(teacher, student, critic, num_candidates=8, device="cpu", seed=3,
                                          selection="cascade", deploy_overrides={"cascade_top": 3})
    theirs = _first_devkit_plan(devkit, scenario)
    assert devkit._step.model.config.cascade_top == 3 and "pdm_ms" in devkit.last_timings
    harness = harness_planners.RAPiDPlanner(teacher, student, critic, device="cpu", seed=3, num_candidates=8,
                                            selection="cascade", cascade_top=3)
    ours = _first_harness_plan(harness, data, maps, scenario)
    assert np.abs(ours - theirs).max() < 1e-3
    top = np.argsort(-harness.last.scores[0].double().numpy())[:3]
    assert int(harness.last.index[0]) in top.tolist()
    model_cache.clear()


@pytest.fixture(scope="module")
def synthetic_tokens(synthetic_tiny):
    """Scenarios of the tiny synthetic test split that `scenario_filter=synthetic_test` selects (types, 15 s apart)."""
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.data.scenarios import ScenarioFilter

    spec = yaml.safe_load((CONFIG / "scenario_filter" / "synthetic_test.yaml").read_text())
    flt = ScenarioFilter(scenario_types=spec["scenario_types"], timestamp_threshold_s=spec["timestamp_threshold_s"])
    tokens = [s.token for s in NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "test", flt).scenarios]
    assert len(tokens) >= 2, "the tiny synthetic test split should hold at least two benchmark-type scenarios"
    return tuple(tokens[:2])


RUNS = [  # (data, planner, agents, worker): official_features (nuplan_mini builder) and the tiny synthetic town
    ("official", "diffusion_planner", "nonreactive", "sequential"),
    ("official", "diffusion_planner", "nonreactive", "single_machine_thread_pool"),
    ("official", "diffusion_planner", "nonreactive", "ray_distributed"),
    ("official", "rapid", "reactive", "sequential"),
    ("synthetic", "diffusion_planner", "nonreactive", "sequential"),
    ("synthetic", "diffusion_planner", "reactive", "sequential"),
    ("synthetic", "rapid", "nonreactive", "sequential"),
    ("synthetic", "rapid", "reactive", "sequential"),
]
CLS_METRICS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
               "driving_direction_compliance", "ego_progress_along_expert_route", "time_to_collision_within_bound",
               "speed_limit_compliance", "ego_is_comfortable")


@needs_devkit
@pytest.mark.nuplan
@pytest.mark.slow
@pytest.mark.parametrize("data, planner, agents, worker", RUNS, ids=["-".join(run) for run in RUNS])
def test_nuplan_run_simulation(roots, small_teacher, request, tmp_path, data, planner, agents, worker):
    import pandas as pd

    if worker == "ray_distributed":
        pytest.importorskip("ray", reason="ray is not installed")
    if data == "synthetic":  # the project's synthetic experiment: scenario_builder / scenario_filter synthetic_test
        root = request.getfixturevalue("synthetic_tiny")
        env_roots = dict(NUPLAN_DATA_ROOT=str(root), NUPLAN_MAPS_ROOT=str(root / "maps"))
        all_tokens = request.getfixturevalue("synthetic_tokens")
        overrides = [f"+simulation=synthetic_closed_loop_{agents}_agents"]
    else:
        official, maps = roots
        env_roots = dict(NUPLAN_DATA_ROOT=str(official), NUPLAN_MAPS_ROOT=str(maps))
        all_tokens = SCENARIO_TOKENS
        overrides = [f"+simulation=closed_loop_{agents}_agents", "scenario_builder=nuplan_mini",
                     "scenario_filter=all_scenarios"]
    env = dict(os.environ, **env_roots, NUPLAN_EXP_ROOT=str(tmp_path))
    two = worker == "sequential" and planner == "diffusion_planner" and agents == "nonreactive"
    tokens = all_tokens if two else all_tokens[:1]
    if planner == "rapid":
        teacher, student, critic = request.getfixturevalue("rapid_checkpoints")
        if data == "synthetic":  # the single override: the bundle folder
            overrides += ["planner=rapid", f"planner.rapid.checkpoint={Path(teacher).parent}"]
        else:
            overrides += ["planner=rapid", f"planner.rapid.teacher_checkpoint={teacher}",
                          f"planner.rapid.student_checkpoint={student}", f"planner.rapid.critic_checkpoint={critic}"]
        name = "RAPiDPlanner"
    else:
        overrides += ["planner=diffusion_planner", f"planner.diffusion_planner.checkpoint_path={small_teacher}"]
        name = "DiffusionPlannerPlanner"
    overrides += [f"scenario_filter.scenario_tokens=[{','.join(tokens)}]", f"worker={worker}",
                  "experiment_name=plugin_test"]
    if worker == "ray_distributed":
        overrides += ["worker.threads_per_node=2", "number_of_gpus_allocated_per_simulation=0"]
    elif not (two and data == "official"):  # the metric summary (plots) once is enough
        overrides += ["main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]"]
    out = subprocess.run([sys.executable, "-m", "rapid_planner.nuplan.run_simulation", "run_simulation", *overrides],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (report_file,) = tmp_path.rglob("runner_report.parquet")
    report = pd.read_parquet(report_file)
    assert sorted(report.scenario_name) == sorted(tokens)
    assert report.succeeded.all(), report.error_message.tolist()
    assert (report.planner_name == name).all()
    assert (report.inference_runtimes_median > 0).all() and (report.feature_building_runtimes_median > 0).all()
    run_dir = report_file.parent
    assert len(list((run_dir / "metrics").glob("*.parquet"))) > 0
    (aggregate_file,) = (run_dir / "aggregator_metric").glob("*.parquet")
    if data == "synthetic":  # every CLS metric file scores every scenario; the aggregate has the final score
        for metric in CLS_METRICS:
            scores = pd.read_parquet(run_dir / "metrics" / f"{metric}.parquet")
            assert sorted(scores.scenario_name) == sorted(tokens), metric
            assert scores.metric_score.between(0.0, 1.0).all(), metric
        aggregate = pd.read_parquet(aggregate_file)
        assert f"closed_loop_{agents}_agents" in aggregate_file.name
        final = aggregate[aggregate.scenario == "final_score"]
        assert len(final) == 1 and final.num_scenarios.iloc[0] == len(tokens)
        assert 0.0 <= final.score.iloc[0] <= 1.0
