"""The `rapid` command line: generated flags and their help, recipes, the shared conventions, a light parser."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rapid_planner.cli import BENCHMARKS, COMMANDS, build_parser, main
from rapid_planner.cli_options import RecipeError, config_from_args, field_comments
from rapid_planner.policy.deploy_config import DeployConfig
from rapid_planner.training.distillation_config import DistillConfig
from rapid_planner.training.feature_cache_config import CacheConfig
from rapid_planner.training.iql_config import IQLConfig
from rapid_planner.training.replay_buffer_config import BufferConfig
from rapid_planner.training.teacher_training_config import TeacherTrainConfig

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes" / "synthetic-small"
# (command, config dataclass, the fields it exposes) of every command whose flags are generated
GENERATED = [
    ("cache-features", CacheConfig, None), ("train-teacher", TeacherTrainConfig, None),
    ("build-buffer", BufferConfig, None), ("train-critic", IQLConfig, None), ("distill", DistillConfig, None),
    ("simulate", DeployConfig, ("num_candidates", "nfe", "selection", "clip", "noise_scale", "skip_noise")),
]
MACHINE = ("device", "workers", "progress")


def _help(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def _squeezed(text: str) -> str:
    return "".join(text.split())  # argparse re-wraps help text (also after hyphens)


@pytest.mark.parametrize("argv", [[c.name] for c in COMMANDS] + [["bench", c.name] for c in BENCHMARKS])
def test_every_command_has_help(argv, capsys):
    text = _help(capsys, *argv)
    assert text.startswith(f"usage: rapid {' '.join(argv)}")


@pytest.mark.parametrize("command,cls,fields", GENERATED)
def test_generated_flags_carry_the_field_comment(command, cls, fields, capsys):
    text = _squeezed(_help(capsys, command))
    comments = field_comments(cls)
    names = fields or [f.name for f in dataclasses.fields(cls) if f.name not in MACHINE]
    for name in names:
        assert comments[name], name
        assert _squeezed(f"--{name.replace('_', '-')}") in text, name
        assert _squeezed(comments[name]) in text, (name, comments[name])


def test_distill_flags_say_what_they_are(capsys):
    text = " ".join(_help(capsys, "distill").split())
    assert "--w-q X w_q (β), weight of the normalised critic term" in text
    assert "(default: 0.05)" in text
    assert "help=" not in text and "default 0.05" not in text


def test_train_critic_exposes_every_config_field():
    parser = build_parser()
    args = parser.parse_args(["train-critic", "--buffer", "b", "--out", "o", "--reward-scale", "2", "--grad-clip",
                              "1.5", "--num-layers", "3", "--dropout", "0.1", "--log-every", "5",
                              "--no-balance-sources", "--held-out-fraction", "0.2"])
    config = config_from_args(IQLConfig, args, "train-critic")
    assert (config.reward_scale, config.grad_clip, config.num_layers, config.dropout, config.log_every) == \
        (2.0, 1.5, 3, 0.1, 5)
    assert config.balance_sources is False and config.held_out_fraction == 0.2
    assert config.steps == IQLConfig().steps and config.device == IQLConfig().device


def test_recipe_then_command_line_override(tmp_path):
    recipe = tmp_path / "critic.yaml"
    recipe.write_text("steps: 4000\nhidden_dim: 128\nbalance_sources: false\nlr: 1\n")
    args = build_parser().parse_args(["train-critic", "--buffer", "b", "--out", "o", "--config", str(recipe),
                                      "--steps", "7"])
    config = config_from_args(IQLConfig, args, "train-critic")
    assert config.steps == 7  # the flag wins over the recipe
    assert config.hidden_dim == 128 and config.balance_sources is False
    assert config.lr == 1.0 and isinstance(config.lr, float)
    assert config.batch_size == IQLConfig().batch_size  # neither: the dataclass default


def test_unknown_recipe_key_names_file_and_key(tmp_path):
    recipe = tmp_path / "distill.yaml"
    recipe.write_text("steps: 10\nbatch_sise: 32\n")
    with pytest.raises(RecipeError) as error:
        main(["distill", "--teacher", "t.pt", "--cache", "c", "--config", str(recipe)])
    assert str(recipe) in str(error.value) and "batch_sise" in str(error.value)


def test_recipe_value_of_the_wrong_type_is_an_error(tmp_path):
    recipe = tmp_path / "teacher.yaml"
    recipe.write_text("epochs: six\n")
    args = build_parser().parse_args(["train-teacher", "--cache", "c", "--out", "o", "--config", str(recipe)])
    with pytest.raises(RecipeError, match="epochs"):
        config_from_args(TeacherTrainConfig, args, "train-teacher")


# The Makefile's stage settings before they became recipes (and the sCM student, shipped since): the recipes must
# give exactly these runs.
OLD_FLAGS = {  # recipe: (config, the command without stage settings, the old Makefile settings)
    "cache.yaml": (CacheConfig, ["cache-features", "--data-root", "d", "--maps-root", "m", "--out", "o"],
                   ["--model-config", "small"]),
    "teacher.yaml": (TeacherTrainConfig, ["train-teacher", "--cache", "c", "--out", "o"],
                     ["--model", "small", "--epochs", "6", "--batch-size", "32", "--ema-warmup",
                      "--val-every-steps", "500", "--seed", "3407"]),
    "buffer.yaml": (BufferConfig, ["build-buffer", "--data-root", "d", "--maps-root", "m", "--teacher", "t",
                                   "--student", "s", "--out", "o"],
                    ["--split", "train", "--max-scenarios", "64", "--step-stride", "5", "--sim-agents", "log",
                     "--teacher-samples", "8", "--student-samples", "16", "--perturbations"]),
    "critic.yaml": (IQLConfig, ["train-critic", "--buffer", "b", "--out", "o"], ["--steps", "4000",
                                                                                "--hidden-dim", "128", "--gamma", "0"]),
    "distill.yaml": (DistillConfig, ["distill", "--teacher", "t", "--cache", "c"],
                     ["--student", "scm", "--steps", "3000", "--batch-size", "32"]),
}


@pytest.mark.parametrize("name", sorted(OLD_FLAGS))
def test_recipes_give_the_runs_of_the_old_flags(name):
    cls, base, old = OLD_FLAGS[name]
    parser = build_parser()
    with_flags = config_from_args(cls, parser.parse_args(base + old), base[0])
    with_recipe = config_from_args(cls, parser.parse_args(base + ["--config", str(RECIPES / name)]), base[0])
    assert with_recipe == with_flags != cls(**{f.name: getattr(with_flags, f.name) for f in dataclasses.fields(cls)
                                               if f.name in ("data_root", "maps_root", "teacher", "student", "out",
                                                             "cache", "buffer")})
    assert set(yaml.safe_load((RECIPES / name).read_text())) <= {f.name for f in dataclasses.fields(cls)}


def test_makefile_passes_every_recipe():
    makefile = (ROOT / "Makefile").read_text()
    for recipe in RECIPES.glob("*.yaml"):
        assert f"--config $(RECIPE)/{recipe.name}" in makefile, recipe.name
    assert "_ARGS" not in makefile and "--checkpoints" not in makefile


def test_building_the_parser_imports_no_heavy_module():
    code = ("import sys; from rapid_planner.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'matplotlib', 'shapely', 'pandas') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_one_spelling_of_the_shared_options():
    parser = build_parser()
    for argv, names in ((["build-buffer", "--data-root", "d", "--maps-root", "m", "--out", "o"],
                         ("device", "workers", "progress")),
                        (["cache-features", "--data-root", "d", "--maps-root", "m", "--out", "o"],
                         ("workers", "progress", "max_scenarios")),
                        (["simulate", "--data-root", "d", "--maps-root", "m", "--planner", "idm", "--out", "o"],
                         ("device", "workers", "max_scenarios", "checkpoint", "teacher", "student", "critic")),
                        (["train-teacher", "--cache", "c", "--out", "o"], ("device", "progress")),
                        (["train-critic", "--buffer", "b", "--out", "o"], ("device", "progress")),
                        (["distill", "--cache", "c"], ("device", "progress", "checkpoint")),
                        (["render-scenes", "--data-root", "d", "--maps-root", "m", "--out", "o"],
                         ("device", "checkpoint", "teacher", "student", "critic")),
                        (["bench", "latency"], ("device", "checkpoint", "teacher", "student", "critic"))):
        args = parser.parse_args(argv)
        for name in names:
            assert hasattr(args, name), (argv[0], name)
        assert getattr(args, "device", "auto") == "auto" and getattr(args, "workers", 1) == 1
        assert getattr(args, "progress", True) is True


def test_sampler_defaults_come_from_deploy_config():
    deploy, parser = DeployConfig(), build_parser()
    for argv in (["simulate", "--data-root", "d", "--maps-root", "m", "--planner", "rapid", "--out", "o"],
                 ["render-scenes", "--data-root", "d", "--maps-root", "m", "--out", "o"], ["bench", "latency"]):
        config = config_from_args(DeployConfig, parser.parse_args(argv), argv[0])
        assert (config.num_candidates, config.nfe, config.selection) == (deploy.num_candidates, deploy.nfe,
                                                                         deploy.selection)


def test_devkit_planner_yaml_keeps_deploy_config_defaults():
    rapid = yaml.safe_load((ROOT / "config" / "planner" / "rapid.yaml").read_text())["rapid"]
    deploy = DeployConfig()
    assert (rapid["num_candidates"], rapid["nfe"], rapid["selection"]) == (deploy.num_candidates, deploy.nfe,
                                                                           deploy.selection)


def test_bundle_needs_a_folder_and_names_the_missing_file(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "teacher.pt").write_bytes(b"")
    base = ["simulate", "--data-root", "d", "--maps-root", "m", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit, match="not a folder"):
        main(base + ["--planner", "teacher", "--checkpoint", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="student.pt"):
        main(base + ["--planner", "rapid", "--checkpoint", str(tmp_path / "b")])
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_simulate_takes_a_bundle_folder(synthetic_tiny, tmp_path):
    import torch

    from rapid_planner.benchmarks.rapid import build
    from rapid_planner.models.critic import save_critic
    from rapid_planner.models.student import save_student

    torch.manual_seed(0)
    teacher, student, critic = build("tiny", "cpu")
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    paths = {"teacher": str(teacher.save(bundle / "teacher.pt")),
             "student": str(save_student(bundle / "student.pt", student)),
             "critic": str(save_critic(bundle / "critic.pt", critic))}
    out = tmp_path / "run"
    common = ["simulate", "--data-root", str(synthetic_tiny), "--maps-root", str(synthetic_tiny / "maps"),
              "--split", "test", "--planner", "rapid", "--max-scenarios", "1", "--duration", "0.5",
              "--num-candidates", "2", "--device", "cpu", "--out", str(out)]
    assert main(common + ["--checkpoint", str(bundle)]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["checkpoints"] == paths
    assert run["options"]["num_candidates"] == 2 and run["options"]["nfe"] == DeployConfig().nfe
    records = [json.loads(p.read_text()) for p in (out / "scenarios").glob("*.json")]
    assert len(records) == 1 and records[0]["status"] == "ok", records
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing) == 1 and timing[0]["wall_s"] > 0 and timing[0]["already_done"] == 0
    assert timing[0]["scenarios"] == 1 and timing[0]["workers"] == 1
    # the three files named one by one are the same run (the folder is accepted, nothing re-simulated)
    assert main(common + [f"--{role}={path}" for role, path in paths.items()]) == 0
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing) == 2 and timing[1]["already_done"] == 1  # the resume is appended, not overwritten


def test_latency_sweep_help_names_the_benchmark_defaults(capsys):
    from rapid_planner.benchmarks.rapid import K_SWEEP, NFE_SWEEP

    text = " ".join(_help(capsys, "bench", "latency").split())
    assert f"(default: {' '.join(map(str, NFE_SWEEP))})" in text and f"(default: {' '.join(map(str, K_SWEEP))})" in text
