"""`rapid bench scorer` runs end to end with each named scorer (few repeats) and prints a row per K; no timings."""
from __future__ import annotations

import pytest

from rapid_planner.cli import build_parser
from rapid_planner.scoring.config import SCORERS


@pytest.mark.parametrize("scorer", ["run_time", "pdm_closed"])
def test_bench_scorer_prints_a_row_per_k_with_the_named_scorer(scorer, capsys):
    args = build_parser().parse_args(["bench", "scorer", "--k", "2", "4", "--repeats", "1", "--scorer", scorer])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert f"scorer {scorer};" in out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["2"], ["4"])]
    assert [r[0] for r in rows] == ["2", "4"] and all(float(x) > 0 for r in rows for x in r[1:])


def test_bench_scorer_refuses_an_unknown_scorer(capsys):
    assert "diffusion_es" in SCORERS
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "scorer", "--scorer", "hindsight"])
    assert "invalid choice" in capsys.readouterr().err
