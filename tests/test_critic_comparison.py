"""Scene-bootstrap errors of the diagnose's figures and `rapid diagnose critic-compare` (issue 18)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rapid_planner.diagnostics import critic_comparison as cc
from rapid_planner.diagnostics import critic_ranking
from rapid_planner.diagnostics.scene_bootstrap import (bootstrap_se, median_ignoring_nan, paired_difference,
                                                       ratio_of_sums)


def _mean(x):
    return x.mean(-1)


def test_bootstrap_se_of_a_mean_is_the_textbook_standard_error():
    values = np.random.default_rng(1).normal(0.0, 2.0, size=400)
    expected = values.std(ddof=1) / np.sqrt(len(values))
    assert bootstrap_se(values, _mean) == pytest.approx(expected, rel=0.1)
    assert bootstrap_se(values, _mean) == bootstrap_se(values, _mean)  # seeded: a report reproduces
    assert np.isnan(bootstrap_se(values[:1], _mean))


def test_pairing_removes_what_the_scenes_share():
    rng = np.random.default_rng(2)
    scene = rng.normal(0.0, 1.0, size=300)  # a large per-scene effect both pickers see
    a, b = scene + 0.3 + rng.normal(0.0, 0.05, 300), scene + rng.normal(0.0, 0.05, 300)
    paired = paired_difference(a, b, _mean)
    unpaired = np.hypot(bootstrap_se(a, _mean), bootstrap_se(b, _mean))
    assert paired["difference"] == pytest.approx(a.mean() - b.mean())
    assert paired["se"] < unpaired / 5 and paired["se"] == pytest.approx(0.05 * np.sqrt(2 / 300), rel=0.2)
    shifted = paired_difference(b + 0.1, b, _mean)
    assert shifted["difference"] == pytest.approx(0.1) and shifted["se"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="differ in shape"):
        paired_difference(a, b[:-1], _mean)


def test_statistics_skip_uncounted_scenes_and_sum_before_dividing():
    assert median_ignoring_nan(np.array([0.1, np.nan, 0.5, 0.9])) == pytest.approx(0.5)
    assert np.isnan(median_ignoring_nan(np.array([np.nan, np.nan])))
    gains = np.array([[1.0, 2.0], [0.0, 6.0]])  # per scene (gain, gap)
    assert ratio_of_sums(gains) == pytest.approx(1.0 / 8.0)  # Σ gain / Σ gap, not the mean of the ratios


def _rows(n, seed, spearman_shift=0.0, gain_share=0.5, gap_scale=1.0):
    rng = np.random.default_rng(seed)
    gaps = np.random.default_rng(99).uniform(0.05, 0.3, n) * gap_scale  # the candidate sets: shared by all critics
    rows = []
    for i in range(n):
        rho = float(np.clip(rng.normal(0.4, 0.2) + spearman_shift, -1, 1))
        gain = float(gaps[i] * np.clip(rng.normal(gain_share, 0.2), -1, 1))
        rows.append({"scenario_token": f"t{i:03d}", "scenario_type": "x", "spearman_full": rho,
                     "spearman_deployed": rho - 0.1, "pdm_std_full": 0.3, "pdm_std_deployed": 0.01 if i == 0 else 0.2,
                     "gap": float(gaps[i]), "gain": gain, "regret": float(gaps[i] - gain), "pdm_best": 1.0, "q_std_deployed": 0.1,
                     "pdm_mean": 1.0 - float(gaps[i])})
    return rows


def _write(tmp_path, name, rows, scorer="run_time"):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "diagnose.json").write_text(json.dumps({"scorer": scorer, "rows": rows}))
    return folder


def test_summary_carries_the_errors_and_counts_only_spreading_sets():
    rows = _rows(80, 3)
    s = critic_ranking.summarize(rows)
    assert s["spearman_deployed"]["scenes"] == 79  # scene 0's deployed set does not spread
    values = critic_ranking.spearman_values(rows, "spearman_deployed", "pdm_std_deployed")
    assert np.isnan(values[0]) and s["spearman_deployed"]["median"] == pytest.approx(np.median(values[1:]))
    assert 0 < s["spearman_full"]["se"] < 0.1 and 0 < s["gap_closed_se"] < 0.2
    line = critic_ranking.summary_row("all", s)
    assert f"{s['spearman_full']['median']:.3f} ± {s['spearman_full']['se']:.3f}" in line
    old = {k: v for k, v in s.items() if k != "gap_closed_se"}  # a diagnose.json written before the errors
    old["spearman_full"] = {k: v for k, v in s["spearman_full"].items() if k != "se"}
    assert f"| {s['spearman_full']['median']:.3f} (" in critic_ranking.summary_row("all", old)


def test_compare_pairs_the_critics_and_judges_the_targets(tmp_path, capsys):
    from rapid_planner.cli import main

    base = _write(tmp_path, "shipped", _rows(200, 4, spearman_shift=0.0, gain_share=0.2))
    better = _write(tmp_path, "better", _rows(200, 5, spearman_shift=0.45, gain_share=0.8))
    same = _write(tmp_path, "same", _rows(200, 6, spearman_shift=0.0, gain_share=0.2))
    out = tmp_path / "cmp" / "compare.md"
    assert main(["diagnose", "critic-compare", str(better), str(same), "--baseline", str(base),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.with_suffix(".json").read_text())
    assert out.read_text() == printed and result["baseline"] == "shipped"
    b, s, x = (result["critics"][n] for n in ("better", "same", "shipped"))
    assert b["spearman_full"]["target"] == "met" and x["spearman_full"]["target"] == "missed"
    assert b["gap_closed"]["target"] == "met" and x["gap_closed"]["target"] == "missed"
    assert b["spearman_full"]["resolved"] and b["spearman_full"]["difference"] == pytest.approx(
        b["spearman_full"]["value"] - x["spearman_full"]["value"])
    assert b["regret"]["difference"] < 0 and b["regret"]["resolved"]
    assert not s["spearman_full"]["resolved"] and "not resolved" in printed
    assert "difference" not in x["spearman_full"]  # the baseline is not paired with itself
    assert "| better − shipped | **+" in printed


def test_compare_refuses_what_cannot_be_paired(tmp_path):
    base = _write(tmp_path, "base", _rows(20, 7))
    fewer = _write(tmp_path, "fewer", _rows(19, 7))
    other_sets = _write(tmp_path, "other_sets", _rows(20, 7, gap_scale=1.5))
    reward = _write(tmp_path, "reward", _rows(20, 7), scorer="reward")
    with pytest.raises(ValueError, match="not the scenes of base"):
        cc.run([str(fewer)], str(base))
    with pytest.raises(ValueError, match="not the same candidate sets"):
        cc.run([str(other_sets)], str(base))
    with pytest.raises(ValueError, match="compare diagnoses of one scorer"):
        cc.run([str(reward)], str(base))
    with pytest.raises(ValueError, match="share a name"):
        cc.run([str(base)], str(tmp_path / "base" / "diagnose.json"), names=("a", "a"))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "diagnose.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"broken/diagnose.json: not readable as JSON"):
        cc.run([str(tmp_path / "broken")], str(base))
    with pytest.raises(ValueError, match=r"missing/diagnose.json: no such file"):
        cc.load_diagnose(tmp_path / "missing")
    (tmp_path / "norows").mkdir()
    (tmp_path / "norows" / "diagnose.json").write_text(json.dumps({"summary": {}}))
    with pytest.raises(ValueError, match="no per-scene rows"):
        cc.load_diagnose(tmp_path / "norows")


def test_cli_names_the_problem(tmp_path):
    from rapid_planner.cli import main

    base = _write(tmp_path, "base", _rows(10, 8))
    with pytest.raises(SystemExit, match="rapid diagnose critic-compare: .*no such file"):
        main(["diagnose", "critic-compare", str(tmp_path / "nothing"), "--baseline", str(base)])


def test_the_baseline_alone_is_judged_against_the_targets(tmp_path, capsys):
    from rapid_planner.cli import main

    base = _write(tmp_path, "base", _rows(200, 9, gain_share=0.2))
    assert main(["diagnose", "critic-compare", "--baseline", str(base)]) == 0
    printed = capsys.readouterr().out
    assert "| base | " in printed and "(missed ≥ 0.5)" in printed and "Paired difference" not in printed
