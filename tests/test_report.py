"""`rapid report` on small hand-written results folders (real results.parquet through `write_outputs`, real JSON
layouts), and the bird's-eye-view pictures of `rapid_planner.viz` on hand-built scenes."""
from __future__ import annotations

import json
import re
import statistics
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import pytest

from rapid_planner.data.scene import (
    Agents,
    AgentType,
    EgoHistory,
    MapContext,
    MapLane,
    Scene,
    StaticObjects,
)
from rapid_planner.report import ReportError, build_report, resolution_cells, resolution_verdict
from rapid_planner.sim.simulate import METRIC_COLUMNS, write_outputs
from rapid_planner.viz import SceneStyle, plot_scene, save_scene_png

PNG = b"\x89PNG\r\n\x1a\n"
# matplotlib 3.8's font / mathtext parsers call pyparsing names that pyparsing 3.3 deprecates
pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning:matplotlib"),
              pytest.mark.filterwarnings("ignore::DeprecationWarning:pyparsing")]


# ------------------------------------------------------------------------------------------------ fake results
def make_records(scores: Sequence[Optional[float]], failed: int = 0, ep: float = 0.9) -> List[dict]:
    """Scenario records as `simulate_one` writes them: ok rows with the given CLS (None: that scenario failed), then
    `failed` failures."""
    records = []
    for i, score in enumerate(scores):
        if score is None:
            records.append({"token": f"t{i}", "scenario_type": "s", "log_name": "l", "map_name": "m",
                            "status": "failed", "error": "ValueError: no route", "simulation_s": 0.5})
            continue
        metrics = {c: 1.0 for c in METRIC_COLUMNS}
        metrics.update(score=float(score), ego_progress_along_expert_route=ep)
        records.append({"token": f"t{i}", "scenario_type": "s", "log_name": "l", "map_name": "m", "status": "ok",
                        "steps": 150, "simulation_s": 1.0, "metrics_s": 0.1, "planner_ms_mean": 5.0,
                        "step_ms_mean": 6.0, **metrics})
    for j in range(failed):
        records.append({"token": f"f{j}", "status": "failed", "error": "RuntimeError: boom", "simulation_s": 0.5})
    return records


def write_sim(results: Path, name: str, planner: str, agents: str, scores: Sequence[float], failed: int = 0,
              options: Optional[dict] = None, label: Optional[str] = None) -> Path:
    folder = results / "sim" / name
    (folder / "scenarios").mkdir(parents=True)
    info = {"planner": planner, "checkpoint": None, "checkpoints": {}, "agents": agents, "duration_s": 15.0,
            "split": "test"}
    if options is not None:
        info["options"] = options
    if label:
        info["label"] = label
    (folder / "run.json").write_text(json.dumps(info))
    write_outputs(make_records(scores, failed), folder)
    return folder


def rapid_options(k: int = 32, nfe: int = 2, selection: str = "critic", seed: int = 0) -> dict:
    return {"seed": seed, "num_candidates": k, "nfe": nfe, "selection": selection}


def table(md: str, heading: str) -> Dict[str, List[str]]:
    """The rows (first cell → the other cells) of the table under `### heading`."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("### ") and heading in line)
    rows: Dict[str, List[str]] = {}
    for line in lines[start + 1:]:
        if line.startswith("#"):
            break
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def table_order(md: str, heading: str) -> List[str]:
    return list(table(md, heading))[1:]  # without the header row


def write_png(path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [0, 1])
    fig.savefig(path, dpi=20)
    plt.close(fig)
    return path


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG


# ------------------------------------------------------------------------------------------------ report
def test_closed_loop_table_means_failures_and_seed_noise(tmp_path):
    results = tmp_path / "results"
    write_sim(results, "teacher_nr", "teacher", "log", [0.9, 0.7, 0.8], failed=1, options={"seed": 0})
    write_sim(results, "teacher_r", "teacher", "idm", [0.6, 0.5], options={"seed": 0})
    seed_scores = {0: [0.80, 0.70], 1: [0.90, 0.86], 2: [0.71, 0.70]}
    for seed, scores in seed_scores.items():
        write_sim(results, f"rapid_nr_s{seed}", "rapid", "log", scores, options=rapid_options(seed=seed))
    write_sim(results, "log_nr", "log_replay", "log", [0.95, 0.93, 0.97, 0.99])
    md = build_report(results, tmp_path / "out", title="Fake").read_text()

    assert md.startswith("# Fake\n")
    nr = table(md, "Non-reactive")
    header = nr["planner"]
    cls, ep = header.index("CLS"), header.index("EP")
    assert nr["teacher"][cls] == f"{np.mean([0.9, 0.7, 0.8, 0.0]):.4f}"  # the failed scenario counts as CLS 0
    assert nr["teacher"][header.index("scenarios")] == "4"
    assert nr["teacher"][header.index("failed")] == "1"
    assert nr["teacher"][ep] == f"{np.mean([0.9, 0.9, 0.9, 0.0]):.4f}"  # and as 0 in every metric
    assert nr["log replay"][cls] == f"{np.mean([0.95, 0.93, 0.97, 0.99]):.4f}"
    assert nr["IDM"][0] == "not run"

    per_seed = [float(np.mean(s)) for s in seed_scores.values()]
    expected = f"{statistics.mean(per_seed):.4f} ± {statistics.stdev(per_seed):.4f}"  # sample std, ddof 1
    rapid = nr["RAPiD (K=32, NFE=2, critic)"]
    assert rapid[cls] == expected
    assert rapid[header.index("seeds")] == "3"
    assert rapid[header.index("failed")] == "0"
    assert re.search(r"RAPiD \(K=32, NFE=2, critic\), NR: mean ± sample std \(ddof 1\) over 3 seeds \(0, 1, 2\)", md)

    r = table(md, "Reactive")
    assert r["teacher"][cls] == f"{np.mean([0.6, 0.5]):.4f}"
    assert r["RAPiD (K=32, NFE=2, critic)"][0] == "not run"

    side = table(md, "side by side")
    assert side["teacher"] == [f"{np.mean([0.9, 0.7, 0.8, 0.0]):.4f}", f"{np.mean([0.6, 0.5]):.4f}"]
    failures = md[md.index("### Failed scenarios"):]
    assert "- `teacher_nr` (1 of 4):" in failures and "  - `f0`: RuntimeError: boom" in failures
    assert "rapid_nr_s0" not in failures  # runs without failures are not listed
    assert side["RAPiD (K=32, NFE=2, critic)"] == [f"{expected} (n=3)", "not run"]


def test_ablations_in_sweep_order_with_bench_latency(tmp_path):
    results = tmp_path / "results"
    # folder names sort differently from K (k1, k32, k64, k8) and from NFE
    cls_by_k = {64: 0.83, 8: 0.78, 32: 0.81, 1: 0.60}
    for k, score in cls_by_k.items():
        write_sim(results, f"k{k}_nr", "rapid", "log", [score], options=rapid_options(k=k))
        write_sim(results, f"k{k}_r", "rapid", "idm", [score - 0.1], options=rapid_options(k=k))
    write_sim(results, "nfe8", "rapid", "log", [0.74], options=rapid_options(nfe=8))
    write_sim(results, "nfe1", "rapid", "log", [0.70], options=rapid_options(nfe=1))
    write_sim(results, "sel_random", "rapid", "log", [0.66], options=rapid_options(selection="random"))
    write_sim(results, "sel_none", "rapid", "log", [0.62], options=rapid_options(selection="none"))
    write_sim(results, "scm", "rapid", "log", [0.77], options=rapid_options(), label="sCM")
    bench = {"device": "cpu, 1 threads",
             "teacher": {"features": 3.0, "normalize": 0.5, "encoder": 40.0, "sampler": 50.0, "total": 90.5,
                         "step": 93.5},
             "rapid": {"features": 3.0, "normalize": 0.5, "encoder": 41.0, "sampler": 11.5, "critic": 2.0,
                       "total": 55.0, "wall": 55.2, "step": 58.0},
             "ratio_step": 93.5 / 58.0, "ratio_model": 90.5 / 55.0, "ratio_decoder": 50.0 / 11.5,
             "nfe_sampler_ms": {"1": 6.0, "2": 11.3, "4": 21.3, "8": 39.1},
             "k_sweep_ms": {"1": {"sampler": 5.0, "critic": 1.0, "total": 47.0},
                            "8": {"sampler": 7.0, "critic": 1.5, "total": 49.5},
                            "32": {"sampler": 11.5, "critic": 2.0, "total": 55.0}}}
    (results / "bench").mkdir()
    (results / "bench" / "latency.json").write_text(json.dumps(bench))
    (results / "machine.json").write_text(json.dumps({"cpu": "2-core test box", "torch": "2.13.0"}))
    out = tmp_path / "out"
    md = build_report(results, out).read_text()

    best = table(md, "Best-of-K")
    assert table_order(md, "Best-of-K") == ["K=1", "K=8", "K=32", "K=64"]
    for k, score in cls_by_k.items():
        assert best[f"K={k}"][:2] == [f"{score:.4f}", f"{score - 0.1:.4f}"]
    assert best["K=8"][2] == "7.00 + 1.50"
    assert best["K=64"][2] == "–"  # not in the bench's K sweep
    assert is_png(out / "figures" / "cls_vs_k.png")

    nfe = table(md, "Student calls")
    assert table_order(md, "Student calls") == ["NFE=1", "NFE=2", "NFE=8"]
    assert nfe["NFE=1"] == ["0.7000", "not run", "6.00"]
    assert nfe["NFE=2"] == ["0.8100", "0.7100", "11.30"]
    assert nfe["NFE=8"][2] == "39.10"

    assert table_order(md, "Selection rule") == ["none (K=1)", "random", "critic"]
    assert table(md, "Selection rule")["random"][0] == "0.6600"
    variants = table(md, "Student variants")
    assert variants["sCM"] == ["0.7700", "not run", "32", "2", "critic"]
    assert variants["reference (no label)"][0] == "0.8100"

    section = md[md.index("## 5. Latency"):md.index("## 6.")]
    assert "- cpu: 2-core test box" in section and "cpu, 1 threads" in section
    assert "| decoder (sampler) | 50.00 | 11.50 |" in section
    assert "| critic | – | 2.00 |" in section
    assert f"complete step {93.5 / 58.0:.2f}×" in section and f"decoder only {50.0 / 11.5:.2f}×" in section
    assert is_png(out / "figures" / "latency_stages.png")


def test_paired_difference_and_evaluation_set_labels(tmp_path):
    results = tmp_path / "results"
    write_sim(results, "teacher", "teacher", "log", [0.5, 1.0, 0.0, 0.8], options={"seed": 0})
    for seed, scores in {0: [0.6, 1.0, 1.0, 0.0], 1: [0.8, 1.0, 1.0, 0.0]}.items():
        write_sim(results, f"rapid_s{seed}", "rapid", "log", scores, options=rapid_options(seed=seed))
    # a wider evaluation set: its label is carried by a teacher run too, so its RAPiD run joins the main table
    write_sim(results, "teacher_wide", "teacher", "log", [0.5, 0.5, 0.5, 0.5, 0.5], options={"seed": 0}, label="wide")
    write_sim(results, "rapid_wide", "rapid", "log", [1.0, 0.5, 0.5, 0.5, 0.0], options=rapid_options(),
              label="wide")
    write_sim(results, "rapid_variant", "rapid", "log", [0.1, 0.1], options=rapid_options(), label="variant")
    md = build_report(results, tmp_path / "out").read_text()

    nr = table(md, "Non-reactive")
    assert "RAPiD (K=32, NFE=2, critic) (wide)" in nr and "teacher (wide)" in nr
    assert not any("variant" in name for name in nr)
    variants = table(md, "Student variants")
    assert "variant" in variants and "wide" not in variants
    paired = table(md, "paired over scenarios")
    # main: per-scenario seed means 0.7, 1, 1, 0 minus 0.5, 1, 0, 0.8 -> +0.2, 0, +1, -0.8
    d = np.array([0.2, 0.0, 1.0, -0.8])
    se = d.std(ddof=1) / 2
    assert paired["main"][1:] == ["4", f"{d.mean():+.4f} ± {se:.4f}", f"{2 * se:.4f}", "not resolved", "2 / 1 / 1"]
    w = np.array([0.5, 0.0, 0.0, 0.0, -0.5])
    sw = w.std(ddof=1) / np.sqrt(5)
    assert paired["wide"][1:] == ["5", f"{w.mean():+.4f} ± {sw:.4f}", f"{2 * sw:.4f}", "not resolved", "1 / 1 / 3"]


def test_resolution_wording():
    assert resolution_verdict(0.10, 0.02, "RAPiD better", "RAPiD worse") == "RAPiD better"
    assert resolution_verdict(-0.10, 0.02, "RAPiD better", "RAPiD worse") == "RAPiD worse"
    assert resolution_verdict(0.03, 0.02, "RAPiD better", "RAPiD worse") == "not resolved"
    assert resolution_verdict(-0.04, 0.02, "RAPiD better", "RAPiD worse") == "not resolved"  # |mean| = 2 SE
    assert resolution_verdict(0.0, 0.0, "a", "b") == "not resolved"
    assert resolution_verdict(float("nan"), 0.1, "a", "b") == "not resolved"
    assert resolution_cells({"mean": 0.05, "se": 0.01, "n": 400}, "a", "b") == ["400", "+0.0500 ± 0.0100", "0.0200",
                                                                                   "a"]
    assert resolution_cells(None, "a", "b")[-1] == "fewer than 2 common scenarios"


def test_every_paired_comparison_states_its_resolution(tmp_path):
    """RAPiD − teacher and critic − random / none on synthetic per-scenario scores: a clear difference is resolved, a
    small one is "not resolved"; a scenario that failed on one side pairs as CLS 0."""
    rng = np.random.default_rng(0)
    base = rng.uniform(0.3, 0.7, size=40)
    results = tmp_path / "results"
    write_sim(results, "teacher-log", "teacher", "log", base.tolist(), options={"seed": 0})
    write_sim(results, "rapid-log", "rapid", "log", (base + 0.2 + rng.normal(0, 0.05, 40)).tolist(),
              options=rapid_options())
    write_sim(results, "teacher-idm", "teacher", "idm", base.tolist(), options={"seed": 0})
    rapid_r = (base + rng.normal(0, 0.2, 40)).tolist()
    rapid_r[0] = None  # failed: 0 − base[0] in the pairing
    write_sim(results, "rapid-idm", "rapid", "idm", rapid_r, options=rapid_options())
    write_sim(results, "random-log", "rapid", "log", (base + 0.2 + rng.normal(0, 0.05, 40) - 0.15).tolist(),
              options=rapid_options(selection="random"))
    write_sim(results, "none-log", "rapid", "log", (base + 0.2 + rng.normal(0, 0.2, 40)).tolist(),
              options=rapid_options(selection="none"))
    md = build_report(results, tmp_path / "out").read_text()

    paired = table(md, "RAPiD − teacher, paired")
    assert paired["evaluation set"][:5] == ["agents", "scenarios", "paired difference ± SE", "resolvable (2 SE)",
                                            "verdict"]
    rows = {cells[1]: cells[2:] for cells in ([c.strip() for c in line.strip("|").split("|")]
                                              for line in md.splitlines() if line.startswith("| main |"))}
    assert rows["NR"][3] == "RAPiD better"
    mean, se = (float(x) for x in rows["NR"][1].split(" ± "))
    assert mean > 2 * se and float(rows["NR"][2]) == pytest.approx(2 * se, abs=1e-4)
    d = np.array([0.0 - base[0]] + [a - b for a, b in zip(rapid_r[1:], base[1:])])
    assert rows["R"][:2] == ["40", f"{d.mean():+.4f} ± {d.std(ddof=1) / np.sqrt(40):.4f}"]
    assert rows["R"][3] == "not resolved"

    selection = table(md, "Selection rule, paired")
    assert selection["critic − random"][4] == "critic better"
    assert selection["critic − none"][4] == "not resolved"
    assert float(selection["critic − none"][3]) > abs(float(selection["critic − none"][2].split(" ± ")[0]))


def test_missing_parts_say_not_run(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    out = tmp_path / "out"
    md = build_report(results, out).read_text()
    for line in ("Closed-loop simulation: not run", "RAPiD ablations: not run", "Sub-metric comparison: not run",
                 "Replay buffer: not run", "Latency benchmark: not run", "Scenario pictures: not run",
                 "Critic ranking: not run", "Student: not run"):
        assert line in md
    assert not (out / "figures").exists()


def test_corrupt_files_are_errors_naming_them(tmp_path):
    results = tmp_path / "results"
    folder = write_sim(results, "teacher_nr", "teacher", "log", [0.8])
    bad = folder / "results.parquet"
    bad.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(ReportError, match=re.escape(str(bad))):
        build_report(results, tmp_path / "out")
    bad.unlink()
    write_outputs(make_records([0.8]), folder)
    (results / "bench").mkdir()
    latency = results / "bench" / "latency.json"
    latency.write_text("{ not json")
    with pytest.raises(ReportError, match=re.escape(str(latency))):
        build_report(results, tmp_path / "out")

    from rapid_planner.cli import main

    latency.unlink()
    (folder / "run.json").write_text(json.dumps({"planner": "magic", "agents": "log"}))
    with pytest.raises(SystemExit, match=re.escape(str(folder / "run.json"))):
        main(["report", "--results", str(results), "--out", str(tmp_path / "out")])


def _critic_diagnosis(regrets: Sequence[float]) -> dict:
    from rapid_planner.diagnostics.critic_ranking import summarize

    rows = [{"scenario_token": f"s{i}", "scenario_type": "t", "spearman_full": 0.5, "spearman_deployed": -0.1,
             "pdm_std_full": 0.3, "pdm_std_deployed": 0.1, "q_std_deployed": 0.04, "regret": r, "gap": 0.2,
             "gain": 0.2 - r, "pdm_picked": 0.9 - r} for i, r in enumerate(regrets)]
    return {"config": {"split": "val", "num_samples": 32}, "source": {"critic": "c.pt", "data_root": "d"},
            "summary": summarize(rows), "rows": rows}


def _student_diagnosis(offset: float) -> dict:
    def rows(score):
        return [{"scenario_token": f"s{i}", "score_mean": score + 0.1 * i, "score_chosen": score + 0.1 * i + 0.05,
                 "roughness_mps2": 2.0, "roughness_chosen_mps2": 2.5, "comfort_mean": 0.9, "moved_m": None}
                for i in range(3)]
    return {"config": {}, "rows": {"expert": rows(0.9), "teacher K=32 T=0.5": rows(0.5),
                                   "RAPiD K=32 NFE=2 critic": rows(0.5 + offset)}}


def test_diagnostics_section_sets_critic_and_student_runs_side_by_side(tmp_path):
    results = tmp_path / "results"
    for name, regrets in (("shipped", [0.1, 0.3]), ("ego", [0.0, 0.1])):
        folder = results / "diagnose" / "critic" / name
        folder.mkdir(parents=True)
        (folder / "diagnose.json").write_text(json.dumps(_critic_diagnosis(regrets)))
    student = results / "diagnose" / "student" / "spline"
    student.mkdir(parents=True)
    (student / "diagnose.json").write_text(json.dumps(_student_diagnosis(0.02)))
    (student / "loss_floors.json").write_text(json.dumps({"fit": {"cd": {"loss": 0.5, "loss_se": 0.01,
                                                                          "floor": 1.0, "floor_se": 0.02,
                                                                          "ratio": 0.5}}}))
    md = build_report(results, tmp_path / "out").read_text()
    section = md[md.index("## 8."):md.index("## Simulation runs read")]
    # every scene ranks alike (0.5, -0.1), so the medians' bootstrap SE is 0
    assert "| `ego` | 2 | 0.500 ± 0.000 (2; 0.300) | -0.100 ± 0.000 (2; 0.100) | 0.050 ± 0.050 |" in section
    assert "| `shipped` | 2 |" in section and "0.200 ± 0.100" in section
    # the picks paired scene by scene against the first run (no `bundle` here): ego picks +0.1 and +0.2 better
    assert "| `shipped` − `ego` | 2 | -0.1500 ± 0.0500 | 0.1000 | `shipped` picks worse |" in section
    # the student's candidates against the teacher's on the same scenes: +0.02 on each, so SE 0
    assert "| spline | RAPiD K=32 NFE=2 critic | 3 | 2.00 ± 0.00 | 2.50 ± 0.00 | 0.620 ± 0.058 | 0.020 ± 0.000 |" in section
    assert "| spline | cd | 0.5000 ± 0.0100 | 1.0000 ± 0.0200 | 0.500 |" in section
    (student / "diagnose.json").write_text(json.dumps({"config": {}}))
    with pytest.raises(ReportError, match=re.escape(str(student / "diagnose.json"))):
        build_report(results, tmp_path / "out")


def test_teacher_diversity_runs_are_tabled_per_noise_scale(tmp_path):
    results = tmp_path / "results"
    folder = results / "diagnose" / "teacher" / "five-town"
    folder.mkdir(parents=True)

    def stat(mean, se=0.01, n=4):
        return {"mean": mean, "se": se, "max": mean, "n": n}

    summary = {f"teacher T={t}": {"spread_m": stat(0.5 * t), "oracle_gain": stat(0.04 * t), "score_mean": stat(0.78),
                                  "score_best": stat(0.8), "disagree_path": stat(0.03), "disagree_stop": stat(0.0),
                                  "disagree_junction": stat(0.01), "ade_mean_m": stat(5.0), "min_ade_m": stat(4.0)}
               for t in (0.5, 1)}
    (folder / "diagnose.json").write_text(json.dumps({"config": {"split": "test"}, "source": {"data_root": "data/large"},
                                                      "summary": summary, "rows": []}))
    md = build_report(results, tmp_path / "out").read_text()
    section = md[md.index("### The teacher's diversity"):md.index("## Simulation runs read")]
    assert ("| `five-town` | `large` test | teacher T=0.5 | 4 | 0.250 ± 0.010 | 0.020 ± 0.010 | 0.780 / 0.800 | "
            "0.030 / 0.000 / 0.010 | 5.000 / 4.000 |") in section
    assert "| `five-town` | `large` test | teacher T=1 | 4 | 0.500 ± 0.010 | 0.040 ± 0.010 |" in section
    (folder / "diagnose.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ReportError, match=re.escape(str(folder / "diagnose.json"))):
        build_report(results, tmp_path / "out")


def test_runs_table_sums_each_folders_wall_time(tmp_path):
    from rapid_planner.sim.simulate import record_timing

    results = tmp_path / "results"
    timed = write_sim(results, "teacher_nr", "teacher", "log", [0.8, 0.6])
    write_sim(results, "idm_nr", "idm", "log", [0.9, 0.7])
    record_timing(timed, {"wall_s": 600.0})
    record_timing(timed, {"wall_s": 300.0})  # a resumed run: the folder's time is the sum
    md = build_report(results, tmp_path / "out").read_text()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in md.splitlines() if line.startswith("| `")}
    assert rows["`teacher_nr`"][-1] == "15.0" and rows["`idm_nr`"][-1] == "–"
    assert "Wall time of the 1 of 2 runs that recorded it" in md and ": 0.25 h." in md
    (timed / "timing.json").write_text("[{\"no_wall\": 1}]")
    with pytest.raises(ReportError, match=re.escape(str(timed / "timing.json"))):
        build_report(results, tmp_path / "out")


def test_figures_are_pngs_and_linked(tmp_path, capsys):
    from rapid_planner.cli import main

    results = tmp_path / "results"
    write_sim(results, "teacher_nr", "teacher", "log", [0.8, 0.9], options={"seed": 0})
    write_sim(results, "rapid_r", "rapid", "idm", [0.7], options=rapid_options())
    write_sim(results, "unfinished", "idm", "log", [0.5])
    (results / "sim" / "unfinished" / "results.parquet").unlink()
    summary = {"transitions": 1200, "scenarios": 10, "bytes_per_transition": 1546.0, "state_dim": 384,
               "state_dtype": "float16",
               "per_source": {"log": {"count": 700, "reward_mean": 0.8123, "reward_min": 0.0, "reward_median": 0.9,
                                      "fraction_zero": 0.05, "subscore_means": {"no_collision": 0.97}},
                              "teacher": {"count": 500, "reward_mean": 0.7011, "reward_min": 0.0,
                                          "reward_median": 0.75, "fraction_zero": 0.1,
                                          "subscore_means": {"no_collision": 0.93}}}}
    (results / "buffer").mkdir()
    (results / "buffer" / "summary.json").write_text(json.dumps(summary))
    write_png(results / "buffer" / "rewards.png")
    write_png(results / "scenes" / "b_turn.png")
    write_png(results / "scenes" / "a_follow.png")
    out = tmp_path / "out"
    assert main(["report", "--results", str(results), "--out", str(out), "--title", "T"]) == 0
    assert "report.md" in capsys.readouterr().out
    md = (out / "report.md").read_text()

    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert {"figures/submetrics.png", "figures/buffer_rewards.png", "figures/scenes/a_follow.png",
            "figures/scenes/b_turn.png"} <= set(links)
    assert links.index("figures/scenes/a_follow.png") < links.index("figures/scenes/b_turn.png")
    for link in links:
        assert is_png(out / link), link
    assert (out / "figures" / "scenes" / "a_follow.png").read_bytes() == \
        (results / "scenes" / "a_follow.png").read_bytes()
    assert "| log | 700 | 0.8123 | 0.9000 | 0.0000 | 0.0500 |" in md
    assert "| teacher | 0.9300 |" in md  # sub-score means
    assert "1,200 transitions from 10 scenarios" in md
    assert "`unfinished`: no results.parquet (not finished), skipped" in md
    assert not list(out.rglob(".*.tmp"))  # atomic writes left no temporary files

    (results / "scenes" / "c_bad.png").write_bytes(b"GIF89a")
    with pytest.raises(ReportError, match=re.escape(str(results / "scenes" / "c_bad.png"))):
        build_report(results, out)


# ------------------------------------------------------------------------------------------------ pictures
def small_scene() -> Scene:
    """Ego at (100, 50) heading +y; one route lane and one other lane; a vehicle 10 m ahead, a pedestrian, a cone."""
    t = 3
    ego = EgoHistory(np.arange(t, dtype=np.int64) * 100_000, np.tile([100.0, 50.0, np.pi / 2], (t, 1)),
                     np.tile([5.0, 0.0], (t, 1)), np.zeros((t, 2)), np.zeros(t), np.zeros(t))
    y = np.linspace(20.0, 90.0, 8)
    route_lane = MapLane("1", False, "rb_route", np.stack([np.full(8, 100.0), y], 1),
                         np.stack([np.full(8, 98.25), y], 1), np.stack([np.full(8, 101.75), y], 1), 13.4)
    other_lane = MapLane("2", False, "rb_other", np.stack([np.full(8, 96.5), y[::-1]], 1),
                         np.stack([np.full(8, 98.25), y[::-1]], 1), np.stack([np.full(8, 94.75), y[::-1]], 1), 13.4)
    pose = np.zeros((2, t, 3))
    pose[0] = [100.0, 60.0, np.pi / 2]  # vehicle, 10 m ahead of the ego, same heading
    pose[1] = [90.0, 55.0, 0.0]  # pedestrian
    agents = Agents(["v", "p"], np.array([AgentType.VEHICLE, AgentType.PEDESTRIAN]), pose, np.zeros((2, t, 2)),
                    np.tile([[[2.0, 4.0]], [[0.6, 0.6]]], (1, t, 1)), np.ones((2, t), bool))
    static = StaticObjects(["c"], np.array([2]), np.array([[103.0, 45.0, 0.0]]), np.array([[0.5, 0.5]]))
    return Scene(ego, agents, static, MapContext([route_lane, other_lane], crosswalks=[
        np.array([[95.0, 70.0], [105.0, 70.0], [105.0, 73.0], [95.0, 73.0]])]), ["rb_route"],
        mission_goal=np.array([100.0, 80.0, np.pi / 2]))


def candidates(k: int = 5, f: int = 20) -> np.ndarray:
    s = np.linspace(0.5, 30.0, f)
    return np.stack([np.stack([s, 0.002 * (i - k // 2) * s ** 2, np.zeros(f)], -1) for i in range(k)])


def test_plot_scene_draws_in_the_ego_frame():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    cand = candidates()
    fig, ax = plt.subplots()
    plot_scene(small_scene(), candidates_m=cand, selected=3, q=np.linspace(0, 1, 5), ax=ax, radius=40.0)
    boxes = [p.vertices for c in ax.collections if hasattr(c, "get_paths") and not hasattr(c, "get_segments")
             for p in c.get_paths()]
    bounds = [(v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()) for v in boxes]
    # the vehicle 10 m ahead along +y (global) is at x = 10 in the ego frame, 4 m long along x, 2 m wide
    assert any(np.allclose(b, (8.0, 12.0, -1.0, 1.0)) for b in bounds), bounds
    # the ego box: rear axle at the origin, 1.127 m rear overhang, 4.049 m to the front bumper
    assert any(np.allclose(b, (-1.127, 4.049, -1.1485, 1.1485)) for b in bounds), bounds
    # crosswalk 20-23 m ahead, 5 m either side
    assert any(np.allclose(b, (20.0, 23.0, -5.0, 5.0)) for b in bounds), bounds

    lines = [c for c in ax.collections if hasattr(c, "get_segments")]
    route = [c for c in lines if len(c.get_segments()) and
             np.allclose(c.get_colors()[0][:3], to_rgba(SceneStyle().route_color)[:3])]
    assert len(route) == 1 and len(route[0].get_segments()) == 1
    assert np.allclose(route[0].get_segments()[0][:, 1], 0.0)  # the route lane runs along the ego's x axis
    q_lines = [c for c in lines if c.get_array() is not None]
    assert len(q_lines) == 1 and np.allclose(q_lines[0].get_array(), np.linspace(0, 1, 5))
    thick = [line for line in ax.get_lines() if line.get_linewidth() == SceneStyle().selected_width]
    assert len(thick) == 1 and np.allclose(thick[0].get_xydata(), cand[3, :, :2])
    assert ax.get_xlim() == (-40.0, 40.0)
    plt.close(fig)

    with pytest.raises(ValueError, match="candidates_m"):
        plot_scene(small_scene(), candidates_m=np.zeros((4, 10)))
    with pytest.raises(ValueError, match="selected=7"):
        plot_scene(small_scene(), candidates_m=cand, selected=7)
    plt.close("all")


def test_save_scene_png_busy_scene(tmp_path):
    from rapid_planner.benchmarks.features import busy_scene

    path = save_scene_png(tmp_path / "pics" / "busy.png", busy_scene(), candidates_m=candidates(32, 80),
                          selected=0, title="busy")
    assert is_png(path) and path.stat().st_size > 10_000
    assert sorted(p.name for p in path.parent.iterdir()) == ["busy.png"]  # no temporary file left


def test_reference_section_matches_configurations_across_checkpoints(tmp_path):
    """`--reference`: the same configuration in another folder (other checkpoint paths) is compared row by row."""
    ref, mine = tmp_path / "shipped", tmp_path / "reproduced"
    for folder, scores, ckpt in ((ref, [0.5, 1.0, 0.0, 0.8], "checkpoints/a"), (mine, [0.6, 1.0, 0.0, 0.0], "runs/b")):
        for name in ("teacher", "rapid"):
            path = write_sim(folder, f"{name}-s0", name, "log", scores, options=rapid_options() if name == "rapid"
                             else {"seed": 0})
            info = json.loads((path / "run.json").read_text())
            info["checkpoints"] = {"student": f"{ckpt}/student.pt"}
            (path / "run.json").write_text(json.dumps(info))
        write_sim(folder, "log_replay-log", "log_replay", "log", [1.0, 0.9, 0.8])
    write_sim(mine, "rapid-k8", "rapid", "log", [0.3, 0.3], options=rapid_options(k=8))  # only here: no row
    md = build_report(mine, tmp_path / "out", reference=ref).read_text()
    rows = table(md, "Closed loop against the reference")
    assert list(rows)[1:] == ["teacher", "RAPiD (K=32, NFE=2, critic)", "log replay"]
    d = np.array([0.1, 0.0, 0.0, -0.8])
    assert rows["teacher"][3] == f"{d.mean():+.4f}"
    se = d.std(ddof=1) / 2
    assert rows["teacher"][4:] == ["4", f"{d.mean():+.4f} ± {se:.4f}", f"{2 * se:.4f}", "not resolved",
                                   "yes"]  # |−0.175| ≤ 2 × 0.21
    assert rows["log replay"][3:] == ["+0.0000", "3", "+0.0000 ± 0.0000", "0.0000", "not resolved", "yes"]
    assert "3 of 3 rows within noise." in md
    # a clear difference is not within noise
    write_sim(mine, "idm-log", "idm", "log", [0.0, 0.0, 0.0, 0.1])
    write_sim(ref, "idm-log", "idm", "log", [1.0, 1.0, 1.0, 1.0])
    rows = table(build_report(mine, tmp_path / "out", reference=ref).read_text(), "Closed loop against the reference")
    assert rows["IDM"][7:] == ["lower here", "no"]
    # a difference under one CLS point agrees even when its standard error is smaller still
    write_sim(mine, "idm-idm", "idm", "idm", [0.505, 0.505, 0.505, 0.505])
    write_sim(ref, "idm-idm", "idm", "idm", [0.5, 0.5, 0.5, 0.5])
    rows = table(build_report(mine, tmp_path / "out", reference=ref).read_text(), "Closed loop against the reference")
    # the R row (the NR row's key is overwritten): resolved, yet under one point
    assert rows["IDM"][4:] == ["4", "+0.0050 ± 0.0000", "0.0000", "higher here", "yes"]
    with pytest.raises(ReportError, match="no such reference results folder"):
        build_report(mine, tmp_path / "out", reference=tmp_path / "missing")


def test_compare_two_runs_pairs_scenarios_and_counts_failures_as_zero(tmp_path, capsys):
    from rapid_planner.cli import main
    from rapid_planner.report import compare_markdown

    a = write_sim(tmp_path / "a", "rapid-new", "rapid", "log", [0.8, 0.9, None, 0.7], options=rapid_options())
    b = write_sim(tmp_path / "b", "rapid-old", "rapid", "log", [0.6, 0.9, 0.5, 0.7], options=rapid_options())
    text, numbers = compare_markdown(a, b)
    overall = numbers["rows"]["all"]
    d = np.array([0.2, 0.0, -0.5, 0.0])
    assert overall["n"] == 4 and overall["mean"] == pytest.approx(d.mean())
    assert overall["se"] == pytest.approx(d.std(ddof=1) / 2.0)
    assert "| all | 4 |" in text and "not resolved" in text
    assert set(numbers["rows"]) == {"all", "s"}  # one scenario type in the records
    assert main(["compare", str(a), str(b), "--json", str(tmp_path / "c.json")]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["rows"]["all"]["n"] == 4
    assert "rapid-new − rapid-old" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no run.json"):
        main(["compare", str(a), str(tmp_path)])
