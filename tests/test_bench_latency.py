"""`rapid bench latency`: the official planner path beside teacher and RAPiD (or its skip, with the reason), the
compiled-student row, the allocator line, and the JSON's keys. Tiny model, one repetition: no timing assertions."""
from __future__ import annotations

import json

import pytest

from rapid_planner.benchmarks import official as official_module
from rapid_planner.allocator import allocator_status, preloaded_allocator
from rapid_planner.benchmarks.rapid import _main, run
from rapid_planner.cli import build_parser
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.models.diffusion_planner.checkpoint_io import official_args_dict, read_args_json
from rapid_planner.teacher import Teacher

QUICK = dict(repeats=1, warmup=0, threads=1, nfe_sweep=(), k_sweep=())


def official_importable() -> bool:
    try:
        official_module.import_official()
        return True
    except official_module.OfficialUnavailable:
        return False


def test_official_path_is_skipped_with_the_reason_when_not_importable(monkeypatch):
    monkeypatch.setattr(official_module, "OFFICIAL_MODEL", "diffusion_planner_not_installed.model")
    lines = []
    result = run("tiny", print_fn=lines.append, **QUICK)
    skipped = [line for line in lines if "official planner path: skipped" in line]
    assert len(skipped) == 1 and "No module named 'diffusion_planner_not_installed'" in skipped[0]
    assert "diffusion_planner_not_installed" in result["official_skipped"]
    assert "official" not in result and "ratio_official_rapid" not in result
    assert {"teacher", "rapid", "ratio_step"} <= set(result)


@pytest.mark.skipif(not official_importable(), reason="the official DiffusionPlanner code is not importable here")
def test_official_path_is_timed_beside_teacher_and_rapid():
    lines = []
    result = run("tiny", print_fn=lines.append, **QUICK)
    o, r, t = result["official"], result["rapid"], result["teacher"]
    assert set(o) == {"features", "normalize", "encoder", "sampler", "output", "total", "step"}
    assert o["step"] == o["features"] + o["total"] and all(o[s] > 0 for s in ("encoder", "sampler"))
    assert result["ratio_official_rapid"] == o["step"] / r["step"]
    assert result["ratio_official_teacher"] == o["step"] / t["step"]
    assert any("official / RAPiD" in line for line in lines)


def test_json_has_the_new_keys(tmp_path, monkeypatch):
    monkeypatch.setattr(official_module, "OFFICIAL_MODEL", "diffusion_planner_not_installed.model")
    path = tmp_path / "latency.json"
    args = build_parser().parse_args(["bench", "latency", "--model", "tiny", "--threads", "1", "--repeats", "1",
                                      "--warmup", "0", "--nfe-sweep", "--k-sweep", "--json", str(path)])
    assert args.official is True and not hasattr(args, "compile_student")  # the DeployConfig default: off
    assert _main(args) == 0
    result = json.loads(path.read_text())
    assert result["allocator"] == allocator_status()
    assert "official_skipped" in result and "rapid_compiled" not in result
    assert {"teacher", "rapid", "ratio_step", "ratio_model", "ratio_decoder"} <= set(result)
    other = build_parser().parse_args(["bench", "latency", "--no-official", "--compile-student"])
    assert other.official is False and other.compile_student is True


@pytest.mark.slow  # compiles the tiny student (tens of seconds on a cold compiler cache)
def test_compiled_student_row_or_its_skip():
    lines = []
    result = run("tiny", official=False, compile_student=True, print_fn=lines.append, **QUICK)
    if "rapid_compiled_skipped" in result:
        assert any("RAPiD compiled: skipped" in line for line in lines)
        return
    c = result["rapid_compiled"]
    assert c["step"] == c["features"] + c["total"] and result["compile_warmup_s"] > 0
    assert result["ratio_rapid_compiled"] == result["rapid"]["step"] / c["step"]
    assert "official_skipped" not in result and "official" not in result


def test_a_preloaded_allocator_is_read_from_the_process_maps(tmp_path):
    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 00000000 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n"
                    "7f02-7f03 r-xp 00000000 08:01 2 /usr/lib/x86_64-linux-gnu/libtcmalloc.so.4.5.10\n"
                    "7f04-7f05 rw-p 00000000 00:00 0\n")
    assert preloaded_allocator(maps) == "tcmalloc (/usr/lib/x86_64-linux-gnu/libtcmalloc.so.4.5.10)"
    maps.write_text("7f00-7f01 r-xp 00000000 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert preloaded_allocator(maps) is None
    assert preloaded_allocator(tmp_path / "absent") is None


def test_official_args_dict_reads_back_as_the_same_model_and_normalisers(tmp_path):
    teacher = Teacher.untrained(PRESETS["tiny"](), seed=0)
    path = tmp_path / "args.json"
    path.write_text(json.dumps(official_args_dict(teacher.config, teacher.observation_normalizer,
                                                  teacher.state_normalizer)))
    args = read_args_json(path)
    assert args.config == teacher.config
    assert args.observation_normalizer == teacher.observation_normalizer
    assert args.state_normalizer.to_dict() == teacher.state_normalizer.to_dict()
