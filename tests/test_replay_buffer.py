"""Stage 1 replay buffer on the official_features data (split mini) with a tiny untrained teacher: shapes, rewards
equal to `score()` on the same scene and action, stored states equal to the encoder summary, balance, resume,
worker-count independence and refusal of non-finite shards."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.geometry.angles import wrap_angle_atan2
from rapid_planner.geometry.frames import ego_to_global, global_to_ego
from rapid_planner.training.replay_buffer import (SOURCES, SUBSCORES, BufferConfig, ReplayBufferError, build_buffer,
                                                  load_buffer, normalize_plan, read_shard, shard_path)

DATA = OFFICIAL_FEATURES / "data"


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def teacher_path(tmp_path_factory):
    from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
    from rapid_planner.teacher import Teacher

    path = tmp_path_factory.mktemp("teacher") / "teacher.pt"
    Teacher.untrained(DiffusionPlannerConfig.tiny(), seed=0).save(path)
    return path


def config(out, teacher, **kw) -> BufferConfig:
    require_path(DATA)
    base = dict(data_root=str(DATA), maps_root=str(DATA / "maps"), split="mini", teacher=str(teacher), out=str(out),
                max_scenarios=2, step_stride=12, sim_duration_s=3.0, seed=0)
    return BufferConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def built(tmp_path_factory, teacher_path):
    """A two-scenario buffer with both sources."""
    cfg = config(tmp_path_factory.mktemp("buffer") / "buf", teacher_path)
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # as every test runs (module fixtures are set up before `one_thread`): a rebuild in a
    try:  # test must reproduce these float16 states bit for bit, and other thread counts round differently
        summary = build_buffer(cfg, progress=False)
    finally:
        torch.set_num_threads(n)
    return cfg, summary, load_buffer(cfg.out)


def test_shapes_balance_and_outputs(built):
    cfg, summary, buf = built
    from rapid_planner.models.critic import critic_state_dim

    n = len(buf)
    assert n == summary["transitions"] > 0
    assert buf.state.shape == buf.next_state.shape == (n, critic_state_dim(32))
    assert buf.state.dtype == torch.float16
    assert buf.action.shape == (n, 80, 4) and buf.reward.shape == (n,)
    assert buf.subscores.shape == (n, len(SUBSCORES))
    counts = [int((buf.source == i).sum()) for i in range(len(SOURCES))]
    assert counts[0] == counts[1] > 0  # balanced 50/50
    for sid in range(2):  # per scenario as well
        m = buf.scenario == sid
        assert int((buf.source[m] == 0).sum()) == int((buf.source[m] == 1).sum())
    assert len(buf.scenario_tokens) == 2
    assert (buf.reward >= 0).all() and (buf.reward <= 1).all()
    cfg_path = Path(cfg.out)
    assert (cfg_path / "rewards.png").stat().st_size > 0
    summary_file = json.loads((cfg_path / "summary.json").read_text())
    assert set(summary_file["per_source"]) == set(SOURCES)
    assert summary_file["bytes_per_transition"] > 0


def test_log_rewards_equal_the_scorer_and_are_high(built, teacher_path):
    from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch
    from rapid_planner.features.ego_dynamics import ego_dynamics
    from rapid_planner.models.critic import critic_state
    from rapid_planner.scoring.pdm_scorer import score
    from rapid_planner.teacher import Teacher

    cfg, _, buf = built
    ds = NuPlanDataset(cfg.data_root, cfg.maps_root, split="mini",
                       config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))
    teacher = Teacher.from_checkpoint(teacher_path)
    log_rows = torch.nonzero(buf.source == 0).flatten()
    shard = read_shard(shard_path(cfg.out, 0))
    for row in log_rows[:3].tolist():
        token = buf.scenario_tokens[int(buf.scenario[row])]
        scene = ds.build_scene(token, int(buf.iteration[row]))
        origin = scene.ego.rear_axle[-1]
        expert = scene.ego_future.rear_axle[:80]
        # the stored action is the log's future, in the ego frame, metres and normalised
        local = int(torch.nonzero((shard["source"] == 0) & (shard["iteration"] == buf.iteration[row])
                                  & (shard["scenario"] == buf.scenario[row])).flatten()[0])
        expert_ego = global_to_ego(expert, origin, wrap_angle_atan2)
        np.testing.assert_allclose(shard["action_m"][local].numpy(), expert_ego, atol=1e-4)
        np.testing.assert_allclose(buf.action[row].numpy(), normalize_plan(expert_ego, teacher.state_normalizer),
                                   atol=1e-5)
        # the reward is score() of that scene and action
        r = score(scene, torch.as_tensor(expert[None]))
        assert buf.reward[row].item() == pytest.approx(float(r.total[0]), abs=1e-6)
        assert buf.subscores[row, SUBSCORES.index("ttc")].item() == pytest.approx(float(r.ttc[0]), abs=1e-6)
        # the stored state is the critic summary of the frozen encoder on that scene (float16 storage)
        fc = FeatureConfig.from_model_config(teacher.config)
        s = critic_state(teacher.encode(teacher.normalize(to_torch(build_features_batch([scene], fc)))))[0]
        torch.testing.assert_close(buf.state[row].float(), s, atol=2e-2, rtol=2e-3)
        # and the scene context of s (format 4), from which a critic computes the plan interactions
        from rapid_planner.features.plan_interactions import plan_context

        ctx = plan_context(to_torch(build_features_batch([scene], fc)))[0]
        torch.testing.assert_close(buf.context[row].float(), ctx, atol=5e-2, rtol=1e-3)
        # the ego's dynamics of s and of s' (the log's next scene) are stored beside the summary
        np.testing.assert_array_equal(buf.ego_dynamics[row].numpy(), ego_dynamics(scene))
        following = scene if bool(buf.done[row]) else ds.build_scene(token, int(buf.iteration[row]) + 1)
        np.testing.assert_array_equal(buf.next_ego_dynamics[row].numpy(), ego_dynamics(following))
    log_r = buf.reward[buf.source == 0]
    assert log_r.median() > 0.9  # the log is an expert
    assert log_r.mean() > 0.8


def test_teacher_rewards_equal_the_scorer_on_the_simulated_scene(built):
    cfg, _, buf = built
    rows = torch.nonzero(buf.source == 1).flatten()
    # teacher transitions start at iteration 0 of the rollout, with s' the next simulated step (not done)
    assert int(buf.iteration[rows].min()) == 0
    assert not bool(buf.done[rows[:-1]].any()) or bool(buf.done[rows].sum() <= 2)
    # a rebuilt rollout gives the same plan and reward (seeded teacher noise)
    from rapid_planner.scoring.pdm_scorer import score
    from rapid_planner.training.replay_buffer import _ShardBuilder

    builder = _ShardBuilder(cfg)
    scenes, plans, _ = builder.teacher_steps(builder.dataset.scenario(buf.scenario_tokens[0]),
                                             torch.Generator().manual_seed(cfg.seed * 1_000_003 + 0))
    shard = read_shard(shard_path(cfg.out, 0))
    m = torch.nonzero(shard["source"] == 1).flatten()
    k = int(shard["iteration"][m[1]])
    step = [i for i, s in enumerate(scenes) if s.iteration == k][0]
    # progress is normalised against the expert's plan of the log at the same iteration (progress_reference="log")
    log_scenes, log_plans, _ = builder.log_steps(builder.dataset.scenario(buf.scenario_tokens[0]))
    expert = [p for sc, p in zip(log_scenes, log_plans) if sc.iteration == k][0]
    assert expert is not None
    r = score(scenes[step], torch.as_tensor(np.stack([plans[step], expert])))
    assert shard["reward"][m[1]].item() == pytest.approx(float(r.total[0]), abs=1e-6)
    assert shard["subscores"][m[1], SUBSCORES.index("progress")].item() == pytest.approx(float(r.progress[0]),
                                                                                         abs=1e-6)
    from rapid_planner.features.ego_dynamics import ego_dynamics

    np.testing.assert_array_equal(shard["ego_dynamics"][m[1]].numpy(), ego_dynamics(scenes[step]))  # simulated ego
    origin = scenes[step].ego.rear_axle[-1]
    np.testing.assert_allclose(ego_to_global(shard["action_m"][m[1]].double().numpy(), origin, wrap_angle_atan2),
                               plans[step], atol=1e-3)


def test_progress_reference_scores_a_creeping_plan_low(built):
    """Scored alone, a plan that stands still gets progress 1 (normalised over itself); against the expert's plan
    it gets only the braking distance the tracker still covers, relative to the expert's, and the expert keeps 1."""
    from rapid_planner.training.replay_buffer import _ShardBuilder

    cfg, _, _ = built
    builder = _ShardBuilder(cfg)
    scenes, plans, usable = builder.log_steps(builder.dataset.scenario(builder.dataset.scenarios[0].token))
    k = next(i for i in usable if np.linalg.norm(plans[i][-1, :2] - plans[i][0, :2]) > 20.0)
    still = np.repeat(scenes[k].ego.rear_axle[-1][None], 80, axis=0).astype(np.float64)
    progress = SUBSCORES.index("progress")
    _, alone = builder.reward(scenes[k], still)
    _, against = builder.reward(scenes[k], still, plans[k])
    _, expert = builder.reward(scenes[k], plans[k], still)
    assert alone[progress] == 1.0
    assert against[progress] < 0.5
    assert expert[progress] == pytest.approx(1.0)


def test_done_only_at_the_end_of_each_trajectory(built):
    _, _, buf = built
    for sid in range(2):
        for src in range(2):
            m = (buf.scenario == sid) & (buf.source == src)
            its = buf.iteration[m]
            done = buf.done[m]
            assert not done[its < its.max()].any()
    # s' = s exactly where done
    d = buf.done
    if d.any():
        assert torch.equal(buf.state[d], buf.next_state[d])
    assert not torch.equal(buf.state[~d], buf.next_state[~d])


def test_resume_skips_finished_shards_and_rebuilds_identically(tmp_path, built, teacher_path):
    cfg, _, buf = built
    out = tmp_path / "copy"
    shutil.copytree(cfg.out, out)
    cfg2 = config(out, teacher_path)
    first = shard_path(out, 0)
    mtime = first.stat().st_mtime_ns
    shard_path(out, 1).unlink()
    summary = build_buffer(cfg2, progress=False)
    assert first.stat().st_mtime_ns == mtime  # untouched
    assert summary["built_now"] == int((buf.scenario == 1).sum())  # only the missing shard
    again = load_buffer(out)
    for key in ("reward", "action", "state", "next_state", "done", "source", "iteration"):
        assert torch.equal(getattr(again, key), getattr(buf, key)), key
    with pytest.raises(ReplayBufferError, match="another configuration"):
        build_buffer(config(out, teacher_path, step_stride=5), progress=False)


def test_non_finite_shards_are_refused_naming_the_shard(tmp_path, built):
    cfg, _, _ = built
    for key in ("reward", "state"):
        out = tmp_path / key
        shutil.copytree(cfg.out, out)
        path = shard_path(out, 1)
        shard = torch.load(path, weights_only=True)
        shard[key][0] = float("nan")
        torch.save(shard, path)
        with pytest.raises(ReplayBufferError, match=rf"shard_00001\.pt.*non-finite.*'{key}'"):
            load_buffer(out)


def test_missing_shard_and_folder_errors(tmp_path, built):
    cfg, _, _ = built
    with pytest.raises(ReplayBufferError, match="no buffer.json"):
        load_buffer(tmp_path)
    out = tmp_path / "partial"
    shutil.copytree(cfg.out, out)
    shard_path(out, 0).unlink()
    with pytest.raises(ReplayBufferError, match=r"shard_00000\.pt: shard missing"):
        load_buffer(out)


@pytest.mark.slow
def test_two_workers_and_the_cli_give_the_same_log_buffer(tmp_path, teacher_path):
    from rapid_planner.cli import main

    kw = dict(sources=("log",), step_stride=50)
    build_buffer(config(tmp_path / "one", teacher_path, **kw), progress=False)
    assert main(["build-buffer", "--data-root", str(DATA), "--maps-root", str(DATA / "maps"), "--split", "mini",
                 "--teacher", str(teacher_path), "--out", str(tmp_path / "two"), "--sources", "log",
                 "--max-scenarios", "2", "--step-stride", "50", "--sim-duration-s", "3", "--workers", "2",
                 "--no-progress"]) == 0
    a, b = load_buffer(tmp_path / "one"), load_buffer(tmp_path / "two")
    assert len(a) > 0 and set(a.source.tolist()) == {0}
    for key in ("reward", "action", "state", "next_state", "done", "iteration"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key


def test_many_actions_per_state_are_scored_against_the_same_reference(tmp_path, teacher_path):
    """teacher_samples + student candidates + perturbations: A alternatives per state, each reward the score the
    action gets in a pair with the expert's plan (as the executed action's), the executed row unchanged."""
    from rapid_planner.models.student import ConsistencyStudent, save_student
    from rapid_planner.scoring.pdm_scorer import score
    from rapid_planner.teacher import Teacher
    from rapid_planner.training.replay_buffer import ALT_KINDS, _ShardBuilder

    student = tmp_path / "student.pt"
    torch.manual_seed(0)
    save_student(student, ConsistencyStudent.from_teacher(Teacher.from_checkpoint(teacher_path)))
    cfg = config(tmp_path / "multi", teacher_path, max_scenarios=1, teacher_samples=2, student=str(student),
                 student_samples=3, perturbations=True)
    summary = build_buffer(cfg, progress=False)
    buf = load_buffer(cfg.out)
    a = 2 + 3 + 9
    assert summary["alternatives_per_state"] == a and buf.alt_action.shape == (len(buf), a, 80, 4)
    kinds = [ALT_KINDS[i] for i in buf.alt_kind[0].tolist()]
    assert kinds[:5] == ["teacher", "teacher", "student", "student", "student"] and kinds[5] == "lateral-1.5"
    assert float(torch.cat([buf.reward[:, None], buf.alt_reward], 1).std(1).mean()) > 0.0  # real spread
    # one log state: every alternative's reward is its score in the pair (action, expert), the expert's is its own
    builder = _ShardBuilder(cfg)
    row = int(torch.nonzero(buf.source == 0).flatten()[0])
    scene = builder.dataset.build_scene(buf.scenario_tokens[0], int(buf.iteration[row]))
    expert = scene.ego_future.rear_axle[:80]
    origin = scene.ego.rear_axle[-1]
    mean = builder.teacher.state_normalizer.mean[0, 0].double().numpy()
    std = builder.teacher.state_normalizer.std[0, 0].double().numpy()
    for j in (0, 2, 5, 12):
        xycs = buf.alt_action[row, j].double().numpy() * std + mean
        ego = np.concatenate([xycs[:, :2], np.arctan2(xycs[:, 3], xycs[:, 2])[:, None]], -1)
        glob = ego_to_global(ego, origin, wrap_angle_atan2)
        pair = score(scene, torch.as_tensor(np.stack([glob, expert])))
        assert buf.alt_reward[row, j].item() == pytest.approx(float(pair.total[0]), abs=2e-3)  # float16 actions
    assert buf.reward[row].item() == pytest.approx(float(score(scene, torch.as_tensor(expert[None])).total[0]),
                                                   abs=1e-6)
    # format 5: the alternatives' sub-scores are stored beside their totals (and make them up)
    assert buf.alt_subscores is not None and buf.alt_subscores.shape == (len(buf), a, len(SUBSCORES))
    col = {k: buf.alt_subscores[..., i] for i, k in enumerate(SUBSCORES)}
    weighted = (2 * col["progress"] + 5 * col["ttc"] + 5 * col["comfort"] + col["lane_following"]
                + 5 * col["proximity"]) / 18
    torch.testing.assert_close(col["multiplicative"] * weighted, buf.alt_reward, atol=1e-5, rtol=0)
    # progress normalised over each state's own actions: the rewards of scoring all of them as one candidate set
    per_state = buf.with_progress_per_state()
    actions = [buf.action[row].double().numpy()] + [buf.alt_action[row, j].double().numpy() for j in range(a)]
    plans = []
    for xycs in actions:
        xycs = xycs * std + mean
        ego = np.concatenate([xycs[:, :2], np.arctan2(xycs[:, 3], xycs[:, 2])[:, None]], -1)
        plans.append(ego_to_global(ego, origin, wrap_angle_atan2))
    plans[0] = expert  # the executed log action, exactly
    together = score(scene, torch.as_tensor(np.stack(plans))).total.float()
    got = torch.cat([per_state.reward[row, None], per_state.alt_reward[row]])
    torch.testing.assert_close(got, together, atol=3e-3, rtol=0)  # float16 actions
    assert float(per_state.reward[row]) <= float(buf.reward[row]) + 1e-6  # the expert is no longer its own best
    assert float((per_state.alt_reward - buf.alt_reward).abs().max()) > 0  # some plan outruns the expert


def test_progress_per_state_needs_the_alternatives_subscores(built):
    from dataclasses import replace

    buf = built[2]
    with pytest.raises(ReplayBufferError, match="format < 5"):
        replace(buf, alt_subscores=None).with_progress_per_state("old-buffer")


def test_a_run_time_buffer_is_scored_by_the_run_time_selections_rules(tmp_path, teacher_path):
    """scorer="run_time": every reward is the score of `run_time_selection()` (the latest leaver, [LANE]) on the same
    scene and action, the [LANE] multiplier marks the untrained teacher's drifting plans down, and the buffer's name
    for its scorer is what re-aggregation reads; an unknown name is refused."""
    from rapid_planner.scoring.config import run_time_selection
    from rapid_planner.scoring.pdm_scorer import score
    from rapid_planner.training.replay_buffer import _ShardBuilder, scorer_config

    cfg = config(tmp_path / "rt", teacher_path, max_scenarios=1, scorer="run_time")
    build_buffer(cfg, progress=False)
    buf = load_buffer(cfg.out)
    assert buf.manifest["config"]["scorer"] == "run_time"
    assert scorer_config("run_time") == run_time_selection()
    builder = _ShardBuilder(cfg)
    row = int(torch.nonzero(buf.source == 0).flatten()[0])
    scene = builder.dataset.build_scene(buf.scenario_tokens[0], int(buf.iteration[row]))
    expert = torch.as_tensor(scene.ego_future.rear_axle[:80][None])
    assert buf.reward[row].item() == pytest.approx(float(score(scene, expert, run_time_selection()).total[0]),
                                                   abs=1e-6)
    centerline = buf.subscores[:, SUBSCORES.index("centerline")]
    assert float(centerline[buf.source == 1].min()) < 1.0  # [LANE] is on (the reward's rules keep it at 1)
    with pytest.raises(ValueError, match="scorer must be one of"):
        config(tmp_path / "bad", teacher_path, scorer="run-time")
    with pytest.raises(ReplayBufferError, match="'pdm' is not one of"):
        scorer_config("pdm")
