"""`rapid …` console commands.

Each command lives in the module that implements it; that module exposes `register(subparsers)`, which adds its
sub-parser and sets `func`. Benchmarks go under `rapid bench <what>` the same way.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

# Modules that register a top-level `rapid <command>`.
COMMAND_MODULES: List[str] = [
    "rapid_planner.data.synthetic.generate",
    "rapid_planner.training.feature_cache",
    "rapid_planner.training.teacher_training",
    "rapid_planner.training.replay_buffer",
    "rapid_planner.training.iql",
    "rapid_planner.sim.simulate",
    "rapid_planner.training.distillation",
    "rapid_planner.report",
    "rapid_planner.render_scenes",
]

# Modules that register a `rapid bench <what>` benchmark.
BENCH_MODULES: List[str] = [
    "rapid_planner.benchmarks.features",
    "rapid_planner.benchmarks.teacher",
    "rapid_planner.benchmarks.data",
    "rapid_planner.benchmarks.scorer",
    "rapid_planner.benchmarks.rapid",
    "rapid_planner.benchmarks.simulate",
]


def build_parser() -> argparse.ArgumentParser:
    """The full `rapid` argument parser."""
    parser = argparse.ArgumentParser(prog="rapid", description="RAPiD: a real-time learned planner for nuPlan")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    bench = sub.add_parser("bench", help="latency benchmarks (medians; compare ratios measured in one run)")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    for name in BENCH_MODULES:
        importlib.import_module(name).register(bench_sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Console entry point of `rapid`."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
