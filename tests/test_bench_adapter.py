"""`rapid bench adapter`: with nuplan-devkit it times every stage on the tiny synthetic data; without, it says so."""
from __future__ import annotations

import importlib.util
import re

import pytest

from rapid_planner.cli import main

HAVE_DEVKIT = importlib.util.find_spec("nuplan") is not None


@pytest.mark.skipif(HAVE_DEVKIT, reason="nuplan-devkit is installed (this checks the message given without it)")
def test_without_the_devkit_it_exits_with_a_clear_message(tmp_path, capsys):
    assert main(["bench", "adapter", "--data-root", str(tmp_path)]) == 2
    assert "nuplan-devkit is not installed" in capsys.readouterr().err


@pytest.mark.nuplan
@pytest.mark.skipif(not HAVE_DEVKIT, reason="nuplan-devkit is not installed (run in the devkit venv)")
def test_bench_adapter_prints_every_stage_on_the_tiny_data(synthetic_tiny, capsys):
    assert main(["bench", "adapter", "--data-root", str(synthetic_tiny), "--scenarios", "1", "--steps", "8",
                 "--warmup", "2"]) == 0
    out = capsys.readouterr().out
    assert "1 scenarios, 6 timed steps" in out
    for stage in ("adapter (PlannerInput → Scene, cached)", "adapter uncached", "features (Scene → tensors)",
                  "reader (ScenarioSceneBuilder.build)", "reader features", "devkit path: adapter + features",
                  "reader path: reader + features"):
        line = next((row for row in out.splitlines() if row.startswith(stage)), None)
        assert line is not None, f"no {stage!r} row in:\n{out}"
    for stage in ("adapter (PlannerInput → Scene, cached)", "features (Scene → tensors)"):
        line = next(row for row in out.splitlines() if row.startswith(stage))
        assert float(line[44:].split()[0]) > 0, line
    assert re.search(r"ratios: devkit path / reader path \d+\.\d\d; adapter uncached / cached \d+\.\d\d", out)
    # either the official planner's feature building was timed, or the reason it was not is printed
    assert ("official DataProcessor.observation_adapter" in out) != ("official feature building skipped" in out)
    gap = float(re.search(r"feature difference: (\S+)", out).group(1))
    assert gap <= 1e-5  # the adapter's features equal the reader's on the same scene
