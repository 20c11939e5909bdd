"""`rapid bench teacher` runs end to end (tiny config, few repeats) and reports every stage; no timing assertions."""
from __future__ import annotations

from rapid_planner.benchmarks.teacher import STAGES, run
from rapid_planner.cli import build_parser


def test_bench_teacher_reports_every_stage():
    lines = []
    rows = run("tiny", repeats=1, warmup=0, threads=[1], devices=["cpu"], print_fn=lines.append)
    assert len(rows) == 1 and rows[0]["threads"] == 1
    assert all(rows[0][s] > 0 for s in STAGES)
    assert "450,948 parameters" in lines[0] and "1 threads" in lines[1]


def test_bench_teacher_is_registered():
    args = build_parser().parse_args(["bench", "teacher", "--model", "small", "--threads", "1", "2"])
    assert args.model == "small" and args.threads == [1, 2] and callable(args.func)
