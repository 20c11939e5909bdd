"""`rapid diagnose`: the diversity metrics on plans with known answers, and the teacher diagnosis end to end."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rapid_planner.diagnostics import diversity as dv

T = np.arange(1, 81) * 0.1  # 8 s at 10 Hz


def _plan(speed=10.0, lateral=0.0, change_at_s=2.0, stop_at_s=None):
    """Ego-frame poses [80, 3]: straight at `speed`, a smooth `lateral` move over 3 s from `change_at_s`, and a
    linear brake to standstill ending at `stop_at_s`."""
    v = np.full_like(T, speed)
    if stop_at_s is not None:
        v = np.clip(speed * (stop_at_s - T) / stop_at_s, 0.0, None)
    x = np.cumsum(v * 0.1)
    u = np.clip((T - change_at_s) / 3.0, 0.0, 1.0)
    y = lateral * (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def test_spread_is_zero_for_equal_plans_and_half_the_gap_for_two():
    p = _plan()
    assert dv.cross_sample_spread(np.stack([p, p, p])) == 0.0
    shifted = p + [0.0, 2.0, 0.0]
    assert dv.cross_sample_spread(np.stack([p, shifted])) == pytest.approx(1.0)


def test_oracle_gain_and_disagreement():
    assert dv.oracle_gain(np.array([0.2, 0.4, 0.9])) == pytest.approx(0.9 - 0.5)
    assert dv.disagreement([1, 1, 1, 1]) == 0.0
    assert dv.disagreement([0, 1]) == 1.0
    assert dv.disagreement([0, 0, 1, 1]) == pytest.approx(4 / 6)  # 4 of the 6 pairs differ
    assert dv.disagreement([3]) == 0.0
    assert dv.disagreement(np.array([[0, 1], [0, 1], [0, 0]])) == pytest.approx(2 / 3)  # rows are joint labels


def test_path_labels_split_a_lane_change_from_keeping_the_lane_not_a_slower_car():
    keep, slow, change = _plan(10.0), _plan(6.0), _plan(10.0, lateral=3.5)
    labels = dv.path_labels(np.stack([keep, slow, change, keep]))
    assert labels[0] == labels[1] == labels[3] != labels[2]
    # a plan standing still shares its (empty) path with anyone
    assert len(set(dv.path_labels(np.stack([_plan(0.0), change])))) == 1


def test_stop_labels_tell_yielding_from_going():
    labels = dv.stop_labels(np.stack([_plan(8.0), _plan(8.0, stop_at_s=5.0), _plan(0.0)]))
    assert labels.tolist() == [False, True, True]


def test_junction_labels_count_entering_a_junction_the_ego_is_not_in():
    box = np.array([[40.0, -5.0], [50.0, -5.0], [50.0, 5.0], [40.0, 5.0]])
    around_ego = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    go, stop = _plan(8.0), _plan(8.0, stop_at_s=4.0)  # 64 m vs 16 m
    labels = dv.junction_labels(np.stack([go, stop]), [box, around_ego], np.zeros(3))
    assert labels.tolist() == [True, False]
    out = dv.manoeuvre_disagreement(np.stack([go, stop]), np.stack([go, stop]), [box], np.zeros(3))
    assert out == {"path": 0.0, "stop": 1.0, "junction": 1.0, "any": 1.0}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """teacher.pt (its DiT perturbed: plans depend on the noise), student.pt, critic.pt, untrained, tiny."""
    import torch

    from rapid_planner.models.critic import Critic, CriticConfig, save_critic
    from rapid_planner.models.student import ConsistencyStudent, save_student
    from student_helpers import perturbed_teacher

    folder = tmp_path_factory.mktemp("bundle")
    teacher = perturbed_teacher()
    teacher.save(folder / "teacher.pt")
    torch.manual_seed(0)
    save_student(folder / "student.pt", ConsistencyStudent.from_teacher(teacher))
    ego = teacher.state_normalizer
    save_critic(folder / "critic.pt", Critic(CriticConfig.for_teacher(
        teacher.config.hidden_dim, state_mean=ego.mean[0, 0].tolist(), state_std=ego.std[0, 0].tolist())))
    return folder


def test_diagnose_teacher_writes_the_table(synthetic_tiny, bundle, tmp_path, capsys):
    from rapid_planner.cli import main

    ckpt = bundle / "teacher.pt"
    out = tmp_path / "diag"
    argv = ["diagnose", "teacher", "--teacher", str(ckpt), "--data-root", str(synthetic_tiny), "--maps-root",
            str(synthetic_tiny / "maps"), "--split", "val", "--per-type", "1", "--max-scenarios", "3",
            "--num-samples", "4", "--temperatures", "0.5", "1.0", "--out", str(out), "--no-progress",
            "--device", "cpu"]
    assert main(argv) == 0
    result = json.loads((out / "diagnose.json").read_text())
    assert set(result["summary"]) == {"teacher T=0.5", "teacher T=1"}
    rows = result["rows"]["teacher T=1"]
    assert len(rows) == 3 and all(0.0 <= r["oracle_gain"] <= 1.0 and r["spread_m"] > 0.0 for r in rows)
    # a hotter sampler spreads its samples wider (same noise, scaled)
    hot = result["summary"]["teacher T=1"]["spread_m"]["mean"]
    cold = result["summary"]["teacher T=0.5"]["spread_m"]["mean"]
    assert hot > cold
    assert "| teacher T=0.5 | 3 |" in capsys.readouterr().out
    # the same seed gives the same rows
    assert main(argv[:-5] + ["--out", str(tmp_path / "again"), "--no-progress", "--device", "cpu"]) == 0
    again = json.loads((tmp_path / "again" / "diagnose.json").read_text())
    assert again["rows"] == result["rows"]


def test_diagnose_teacher_names_a_missing_checkpoint(synthetic_tiny, tmp_path):
    from rapid_planner.cli import main

    with pytest.raises(SystemExit, match="does not exist"):
        main(["diagnose", "teacher", "--teacher", str(tmp_path / "nope.pt"), "--data-root", str(synthetic_tiny),
              "--maps-root", str(synthetic_tiny / "maps"), "--out", str(tmp_path / "d")])


def test_diagnose_student_scores_the_candidate_its_critic_picks(synthetic_tiny, bundle, tmp_path):
    from rapid_planner.cli import main

    out = tmp_path / "student"
    assert main(["diagnose", "student", "--checkpoint", str(bundle), "--data-root", str(synthetic_tiny),
                 "--maps-root", str(synthetic_tiny / "maps"), "--split", "val", "--per-type", "1", "--max-scenarios",
                 "2", "--num-candidates", "6", "--nfe-sweep", "1", "2", "--out", str(out), "--no-progress",
                 "--device", "cpu"]) == 0
    result = json.loads((out / "diagnose.json").read_text())
    assert list(result["rows"]) == ["expert", "teacher K=6 T=0.5", "RAPiD K=6 NFE=1 critic", "RAPiD K=6 NFE=2 critic"]
    rows = result["rows"]["RAPiD K=6 NFE=2 critic"]
    assert len(rows) == 2
    for r in rows:
        assert r["score_mean"] <= r["score_best"] and r["score_chosen"] <= r["score_best"] + 1e-12
        assert r["chosen_gain"] == pytest.approx(r["score_chosen"] - r["score_mean"])
        assert r["moved_m"] > 0.0 and r["roughness_mps2"] > 0.0 and 0.0 <= r["comfort_chosen"] <= 1.0
    assert all("moved_m" not in r for r in result["rows"]["RAPiD K=6 NFE=1 critic"])
    expert = result["rows"]["expert"]
    assert all(r["spread_m"] == 0.0 and r["ade_mean_m"] < 1e-9 for r in expert)
    assert "roughness_mps2" in (out / "diagnose.md").read_text()
    with pytest.raises(SystemExit, match="needs --critic"):
        main(["diagnose", "student", "--teacher", str(bundle / "teacher.pt"), "--student", str(bundle / "student.pt"),
              "--data-root", str(synthetic_tiny), "--maps-root", str(synthetic_tiny / "maps"), "--out", str(out)])


def test_roughness_is_the_acceleration_of_a_plan():
    t = np.arange(1, 81) * 0.1
    straight = np.stack([10.0 * t, np.zeros_like(t)], axis=1)
    assert dv.roughness(straight[None]) == pytest.approx(0.0, abs=1e-9)
    braking = np.stack([10.0 * t - 0.5 * 2.0 * t ** 2, np.zeros_like(t)], axis=1)  # 2 m/s² from the origin on
    assert dv.roughness(braking[None]) == pytest.approx(2.0)
    noisy = straight + np.random.default_rng(0).normal(0.0, 0.05, straight.shape)
    assert dv.roughness(noisy[None]) > 5.0  # 5 cm of white noise per pose is ~10 m/s² of "acceleration"
    assert dv.mean_displacement(straight[None], (straight + [0.0, 3.0])[None]) == pytest.approx(3.0)


def test_loss_floors_of_the_paper_preconditioning_are_far_above_the_boundary_ones():
    """`student_fit.distillation_fit`: every term beside its floor; the boundary student's floors are near 0."""
    import torch

    from rapid_planner.diagnostics.student_fit import distillation_fit
    from rapid_planner.models.student import ConsistencyStudent
    from student_helpers import perturbed_teacher, raw_batch

    teacher = perturbed_teacher()
    batch = raw_batch(12)
    samples = [{k: v[i] for k, v in batch.items() if isinstance(v, torch.Tensor)} for i in range(12)]
    fits = {pre: distillation_fit(teacher, ConsistencyStudent.from_teacher(teacher, preconditioning=pre, dropout=0.0),
                                  samples, num_samples=12, batch_size=4, seed=1)
            for pre in ("edm", "boundary")}
    for fit in fits.values():
        assert set(fit) == {"cd", "anchor", "init"} and all(v["n"] == 12 and v["loss"] >= 0 for v in fit.values())
    for term in ("cd", "anchor", "init"):
        assert fits["boundary"][term]["floor"] < 0.2 * fits["edm"][term]["floor"]
    # at initialisation the boundary student is the teacher's ego denoiser: its warm-start term is far below EDM's
    assert fits["boundary"]["init"]["loss"] < 0.5 * fits["edm"]["init"]["loss"]
    again = distillation_fit(teacher, ConsistencyStudent.from_teacher(teacher, dropout=0.0), samples,
                             num_samples=12, batch_size=4, seed=1)
    assert again == fits["boundary"]  # seeded


def test_scm_loss_floors_show_the_velocity_output_cannot_fit_its_anchor():
    """The sCM student's fit adds L_diff beside its floor: the paper's velocity output must reproduce cos t · z per
    pose (floor ||cos t z||²), the x0 output only the boundary skip's copy (a floor near 0)."""
    import torch

    from rapid_planner.diagnostics.student_fit import distillation_fit
    from rapid_planner.models.student import ConsistencyStudent
    from student_helpers import perturbed_teacher, raw_batch

    teacher = perturbed_teacher()
    batch = raw_batch(8)
    samples = [{k: v[i] for k, v in batch.items() if isinstance(v, torch.Tensor)} for i in range(8)]
    fits = {out: distillation_fit(teacher, ConsistencyStudent.from_teacher(teacher, "scm", scm_output=out),
                                  samples, num_samples=8, batch_size=4, seed=1)
            for out in ("x0", "velocity")}
    for fit in fits.values():
        assert set(fit) == {"cd", "anchor", "init", "diff"}
    velocity, x0 = fits["velocity"]["diff"], fits["x0"]["diff"]
    assert velocity["floor"] > 10.0  # 320 dims of cos² t z²: tens to hundreds per sample
    assert velocity["loss"] > 0.5 * velocity["floor"]  # the blind velocity network sits near its floor
    assert x0["floor"] < 0.05 * x0["loss"]  # the x0 output's anchor ||f - a0||² holds almost no noise to fit


def test_spearman_has_the_known_answers():
    from rapid_planner.rank_correlation import spearman

    a = np.array([0.1, 0.5, 0.3, 0.9])
    assert spearman(a, a * 10 + 1) == pytest.approx(1.0)
    assert spearman(a, -a) == pytest.approx(-1.0)
    assert np.isnan(spearman(a, np.ones(4)))
    assert spearman(torch.tensor(a), torch.tensor(a ** 3)) == pytest.approx(1.0)  # tensors rank the same
    with pytest.raises(ValueError, match="differ in length"):
        spearman(a, a[:3])


def test_bench_precision_compares_the_bf16_step_with_the_fp32_one(synthetic_tiny, bundle, tmp_path):
    from rapid_planner.cli import main

    path = tmp_path / "precision.json"
    assert main(["bench", "precision", "--checkpoint", str(bundle), "--data-root", str(synthetic_tiny),
                 "--maps-root", str(synthetic_tiny / "maps"), "--split", "val", "--per-type", "1",
                 "--max-scenarios", "2", "--num-candidates", "6", "--json", str(path), "--no-progress",
                 "--device", "cpu"]) == 0
    result = json.loads(path.read_text())
    rows = result["rows"]
    assert len(rows) == 2 and result["summary"]["pick_changed"]["n"] == 2
    for r in rows:
        assert r["encoding_max_abs"] > 0.0  # bf16 arithmetic moves the encoding ...
        assert 0.0 <= r["plan_change_8s_m"] <= r["plan_change_max_m"] and r["pick_changed"] in (0.0, 1.0)
        assert -1.0 <= r["q_rank_corr"] <= 1.0 and r["ms_fp32"] > 0.0 and r["ms_bf16"] > 0.0



def test_spearman_shares_ranks_between_ties():
    from rapid_planner.rank_correlation import spearman

    # ranks [2.5, 0, 2.5, 1] against [3, 0, 2, 1]
    assert spearman(np.array([0.3, 0.1, 0.3, 0.2]), np.array([4.0, 1.0, 3.0, 2.0])) == pytest.approx(
        np.corrcoef([2.5, 0, 2.5, 1], [3, 0, 2, 1])[0, 1])


class _PrefersShortPlans(__import__("torch").nn.Module):
    """A stand-in critic: Q̄ = −(normalised x of the plan's last pose): the shorter the plan, the better."""

    def q(self, s, a):
        return -a[..., -1, 0]

    def state_input(self, encoded, ego_dynamics=None, raw=None):
        from rapid_planner.models.critic import critic_state

        return critic_state(encoded)


def test_diagnose_critic_ranks_by_the_critics_values(synthetic_tiny, bundle, tmp_path, capsys):
    """The critic's pick, its regret and the per-source ranks follow the critic's own values; the identities of the
    table hold (gap = regret + gain); the full set holds the expert's and the teacher's perturbations."""
    import torch

    from rapid_planner.cli import main
    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.diagnostics import critic_ranking, sampler_diversity
    from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
    from rapid_planner.scoring.pdm_selection import pdm_scores

    out = tmp_path / "critic"
    argv = ["diagnose", "critic", "--checkpoint", str(bundle), "--data-root", str(synthetic_tiny), "--maps-root",
            str(synthetic_tiny / "maps"), "--split", "val", "--per-type", "1", "--max-scenarios", "2",
            "--num-candidates", "6", "--out", str(out), "--no-progress", "--device", "cpu"]
    assert main(argv) == 0
    result = json.loads((out / "diagnose.json").read_text())
    assert result["summary"]["scenes"] == 2 and "| all | 2 |" in capsys.readouterr().out
    for r in result["rows"]:
        assert r["regret"] >= 0.0 and r["gap"] == pytest.approx(r["regret"] + r["gain"])
        assert set(r["by_source"]) == set(critic_ranking.SOURCES)

    config = DiagnoseConfig(split="val", per_type=1, max_scenarios=2)
    scenes = sampler_diversity.load_scenes(str(synthetic_tiny), str(synthetic_tiny / "maps"), config)
    policy = RAPiDPolicy.from_checkpoints(bundle / "teacher.pt", bundle / "student.pt", _PrefersShortPlans(),
                                          num_candidates=6, measure_time=False)
    row = critic_ranking.scene_rows(policy, scenes[0], torch.Generator().manual_seed(0))
    out = policy.plan(critic_ranking.to_torch({k: v[None] for k, v in critic_ranking.build_features(
        scenes[0], critic_ranking.FeatureConfig.from_model_config(policy.teacher.config)).items()}),
        generator=torch.Generator().manual_seed(0))
    ego = policy.to_ego_plan(out.candidates[0]).double().numpy()
    pdm = pdm_scores(scenes[0], ego)
    shortest = int(np.argmin(ego[:, -1, 0]))
    assert row["pdm_picked"] == pytest.approx(pdm[shortest]) and row["pdm_best"] == pytest.approx(pdm.max())
    ranks = row["by_source"]
    assert ranks["expert stop"]["q_rank"] < ranks["expert speed×1.2"]["q_rank"]
    assert row["spearman_q_reach_deployed"] == pytest.approx(-1.0)  # this critic ranks by reach, backwards
    assert -1.0 <= row["spearman_pdm_reach_deployed"] <= 1.0 or np.isnan(row["spearman_pdm_reach_deployed"])
    assert set(critic_ranking.REACH_KEYS) <= set(result["summary"])
    # against the buffer's reward: the same plans, each plan's progress against the expert's (appended to the deployed)
    expert = critic_ranking.global_to_ego(scenes[0].ego_future.rear_axle[:ego.shape[1]], scenes[0].ego.current)
    ref = pdm_scores(scenes[0], np.concatenate([ego, expert[None]]), progress_reference=len(ego))[:len(ego)]
    assert row["gain_expert_ref"] == pytest.approx(ref[shortest] - ref.mean())
    from rapid_planner.scoring.config import hindsight
    from rapid_planner.scoring.pdm_selection import CandidateScoring
    with_expert = np.concatenate([ego, expert[None]])
    scoring = CandidateScoring(scenes[0], with_expert)  # one simulation, every set and rule
    np.testing.assert_allclose(scoring.scores(), pdm_scores(scenes[0], with_expert), atol=1e-12)
    np.testing.assert_allclose(scoring.scores(slice(len(ego))), pdm, atol=1e-12)
    np.testing.assert_allclose(scoring.scores(progress_reference=len(ego))[:len(ego)], ref, atol=1e-12)
    assert row["gap_expert_ref"] == pytest.approx(ref.max() - ref.mean())
    assert "expert_reference" in result["summary"] and "Against the buffer's reward" in (out_md := (
        tmp_path / "critic" / "diagnose.md").read_text()), out_md
    # against hindsight: the same plans scored with the log's agents; the critic's pick and PDM selection's
    hs = pdm_scores(scenes[0], ego, hindsight())
    np.testing.assert_allclose(scoring.scores(slice(len(ego)), forecast="log"), hs, atol=1e-12)
    assert row["gain_hindsight"] == pytest.approx(hs[shortest] - hs.mean())
    assert row["gain_hindsight_pdm_pick"] == pytest.approx(hs[int(np.argmax(pdm))] - hs.mean())
    assert row["gap_hindsight"] == pytest.approx(row["regret_hindsight"] + row["gain_hindsight"])
    assert "hindsight" in result["summary"] and "Against the hindsight score" in out_md
    # the cascade: the critic's m shortest plans re-scored as a set of their own, the best of them picked
    assert set(row["cascade"]) == {"2", "4"}  # m < K = 6
    for m in (2, 4):
        top = np.argsort(ego[:, -1, 0], kind="stable")[:m]
        pick = int(top[np.argmax(pdm_scores(scenes[0], ego[top]))])
        assert row["cascade"][str(m)] == pytest.approx(pdm[pick])
        assert row["cascade_gain_hindsight"][str(m)] == pytest.approx(hs[pick] - hs.mean())
    cascade = result["summary"]["cascade"]
    assert set(cascade) == {"2", "4"} and all(c["regret"]["mean"] >= 0 for c in cascade.values())
    assert "| cascade, m = 4 |" in out_md and "| PDM selection (m = K) | 1.00 |" in out_md
    # --scorer run_time: the same plans scored as PDM selection scores them at run time
    from rapid_planner.scoring.config import run_time_selection
    at_run_time = critic_ranking.scene_rows(policy, scenes[0], torch.Generator().manual_seed(0),
                                            scorer=run_time_selection())
    rt = pdm_scores(scenes[0], ego, run_time_selection())
    assert at_run_time["pdm_picked"] == pytest.approx(rt[shortest])
    assert at_run_time["pdm_best"] == pytest.approx(rt.max())
    full = critic_ranking.candidate_sets(policy, scenes[0], torch.Generator().manual_seed(0)).full
    full_rt, full_reward = pdm_scores(scenes[0], full, run_time_selection()), pdm_scores(scenes[0], full)
    assert not np.allclose(full_rt, full_reward)  # the [LANE] multiplier moves the expert's and its perturbations'
    assert at_run_time["pdm_std_full"] == pytest.approx(full_rt.std())
    assert row["pdm_std_full"] == pytest.approx(full_reward.std())
    assert main(argv[:-5] + ["--scorer", "run_time", "--out", str(tmp_path / "rt"), "--no-progress", "--device",
                             "cpu"]) == 0
    stored = json.loads((tmp_path / "rt" / "diagnose.json").read_text())
    assert stored["scorer"] == "run_time" and "run_time scorer" in (tmp_path / "rt" / "diagnose.md").read_text()
    with pytest.raises(ValueError, match="scorer must be one of"):
        critic_ranking.run(policy, scenes[:1], config, tmp_path / "bad", {}, progress=False, scorer="hindsight")


@pytest.mark.slow
def test_diagnose_critic_against_closed_loop_outcomes_computes_them_once(synthetic_tiny, bundle, tmp_path):
    """--closed-loop simulates every plan of the full set and writes the outcomes; --outcomes reuses them for the same
    plans (the same figures) and refuses them for others, naming the file."""
    from rapid_planner.cli import main

    base = ["diagnose", "critic", "--checkpoint", str(bundle), "--data-root", str(synthetic_tiny), "--maps-root",
            str(synthetic_tiny / "maps"), "--split", "val", "--per-type", "1", "--max-scenarios", "2",
            "--num-candidates", "4", "--no-progress", "--device", "cpu"]
    first = tmp_path / "first"
    assert main(base + ["--closed-loop", "log", "--commit-steps", "3", "--closed-loop-duration", "0.6",
                        "--out", str(first)]) == 0
    saved = json.loads((first / "outcomes-log.json").read_text())
    assert saved["config"] == {"agents": "log", "commit_steps": 3, "duration_s": 0.6, "batch_scenarios": None}
    from rapid_planner.geometry.plan_perturbations import PERTURBATIONS
    full = 4 + 2 + 2 * len(PERTURBATIONS)  # the deployed, the expert, a teacher plan, their perturbations
    assert [(len(s["outcomes"]), len(s["plans"])) for s in saved["scenes"]] == [(full, full)] * 2
    result = json.loads((first / "diagnose.json").read_text())
    assert "closed_loop" in result["summary"] and all("gain_closed_loop" in r for r in result["rows"])
    assert "closed-loop outcome" in (first / "diagnose.md").read_text()
    again = tmp_path / "again"
    assert main(base + ["--outcomes", str(first / "outcomes-log.json"), "--out", str(again)]) == 0
    assert json.loads((again / "diagnose.json").read_text())["summary"]["closed_loop"] == result["summary"][
        "closed_loop"]
    with pytest.raises(SystemExit, match="outcomes-log.json.*not the diagnose's"):
        main(base[:-5] + ["--num-candidates", "3", "--no-progress", "--device", "cpu", "--outcomes",
                          str(first / "outcomes-log.json"), "--out", str(tmp_path / "other")])
