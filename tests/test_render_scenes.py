"""`rapid render-scenes`: pictures of RAPiD's K candidates on the tiny synthetic dataset with untrained tiny models."""
from __future__ import annotations

import struct

import numpy as np
import pytest
import torch

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
K = 6
ITERATION = 5


def _png_size(path):
    """(width, height) from a PNG's IHDR chunk; fails when the file is not a PNG."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def dataset(synthetic_tiny):
    from rapid_planner.data.scene_builder import NuPlanDataset

    return NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "test")


@pytest.fixture(scope="module")
def models():
    from rapid_planner.benchmarks.rapid import build

    torch.manual_seed(0)
    return build("tiny", "cpu")


@pytest.fixture(scope="module")
def policy(models):
    from rapid_planner.deploy import RAPiDPolicy
    from rapid_planner.policy.deploy_config import DeployConfig

    return RAPiDPolicy(*models, DeployConfig(num_candidates=K, measure_time=False))


@pytest.fixture(scope="module")
def two_refs(dataset):
    """The first scenarios of two different types."""
    first = {}
    for ref in dataset.scenarios:
        first.setdefault(ref.scenario_type, ref)
    assert len(first) >= 2, "the tiny test split should hold several scenario types"
    return [first[t] for t in sorted(first)[:2]]


@pytest.fixture
def captured(monkeypatch):
    """Record what `render_scenes` hands to the picture writer (then write the picture as usual)."""
    import rapid_planner.render_scenes as rs

    calls = []
    real = rs.save_scene_png

    def spy(path, scene, **kwargs):
        calls.append({"path": path, "scene": scene, **kwargs})
        return real(path, scene, **kwargs)

    monkeypatch.setattr(rs, "save_scene_png", spy)
    return calls


def test_one_valid_png_per_scenario_named_by_type(dataset, policy, two_refs, tmp_path, captured):
    from rapid_planner.render_scenes import render_scenes

    out = tmp_path / "scenes"
    # one by ScenarioRef, one by token string
    paths = render_scenes(dataset, policy, [two_refs[0], two_refs[1].token], out, iteration=ITERATION, seed=0)

    assert [p.name for p in paths] == [f"{i:02d}_{r.scenario_type}.png" for i, r in enumerate(two_refs)]
    assert sorted(out.glob("*.png")) == sorted(paths)
    for path in paths:
        width, height = _png_size(path)
        assert width > 100 and height > 100
    # each picture shows its own scenario at the asked iteration, with all K candidates and the critic's choice
    assert len(captured) == 2
    for call, ref in zip(captured, two_refs):
        assert call["scene"].scenario_token == ref.token
        expected = dataset.build_scene(ref, ITERATION)
        np.testing.assert_array_equal(call["scene"].ego.current, expected.ego.current)
        cand, q, sel = call["candidates_m"], call["q"], call["selected"]
        assert cand.shape == (K, policy.student.future_len, 3) and np.all(np.isfinite(cand))
        assert q.shape == (K,)
        assert sel == int(np.argmax(q))
        assert ref.scenario_type in call["title"] and f"{q[sel]:.3f}" in call["title"]


def test_same_seed_gives_identical_candidates(dataset, policy, two_refs, tmp_path, captured):
    from rapid_planner.render_scenes import plan_candidates, render_scenes

    refs = two_refs[:1]
    render_scenes(dataset, policy, refs, tmp_path / "a", iteration=ITERATION, seed=3)
    # other planning in between (here with another seed) must not change what a seed gives
    scene = dataset.build_scene(refs[0], ITERATION)
    plan_candidates(policy, scene, seed=11)
    render_scenes(dataset, policy, refs, tmp_path / "b", iteration=ITERATION, seed=3)
    render_scenes(dataset, policy, refs, tmp_path / "c", iteration=ITERATION, seed=4)
    a, b, c = captured

    assert a["candidates_m"].tobytes() == b["candidates_m"].tobytes()
    assert a["q"].tobytes() == b["q"].tobytes() and a["selected"] == b["selected"]
    assert not np.array_equal(a["candidates_m"], c["candidates_m"])

    # what was plotted is the policy output of `plan_candidates` for that seed, byte for byte
    direct = plan_candidates(policy, scene, seed=3)
    again = plan_candidates(policy, scene, seed=3)
    assert torch.equal(direct.candidates, again.candidates) and torch.equal(direct.q, again.q)
    assert direct.candidates_m.numpy().tobytes() == a["candidates_m"].tobytes()
    assert direct.index == a["selected"]


def test_candidates_are_denormalised_to_metres(dataset, policy, two_refs):
    from rapid_planner.render_scenes import plan_candidates

    scene = dataset.build_scene(two_refs[0], ITERATION)
    result = plan_candidates(policy, scene, seed=0)
    k, f = K, policy.student.future_len
    assert result.candidates.shape == (k, f, 4) and result.candidates.abs().max() <= policy.config.clip
    # the selected candidate in metres is exactly the plan the policy drives
    torch.testing.assert_close(result.candidates_m[result.index], result.ego_plan, rtol=0, atol=0)
    # x, y = normalised * std + mean of the teacher's ego state normaliser; heading from (cos, sin)
    state = policy.teacher.state_normalizer
    mean, std = state.mean[0, 0].cpu(), state.std[0, 0].cpu()
    xy = result.candidates[..., :2] * std[:2] + mean[:2]
    torch.testing.assert_close(result.candidates_m[..., :2], xy)
    cs = result.candidates[..., 2:] * std[2:] + mean[2:]
    torch.testing.assert_close(result.candidates_m[..., 2], torch.atan2(cs[..., 1], cs[..., 0]))
    assert not torch.allclose(result.candidates_m[..., :2], result.candidates[..., :2])  # really metres
    assert result.chosen_q == pytest.approx(float(result.q.max()))


def test_picture_name_is_safe_and_ordered():
    from types import SimpleNamespace

    from rapid_planner.render_scenes import order_by_type, picture_name

    assert picture_name(3, "starting_left_turn") == "03_starting_left_turn.png"
    assert picture_name(12, "a/b c") == "12_a_b_c.png"
    assert picture_name(0, "") == "00_unknown.png"
    s = [SimpleNamespace(scenario_type=t, timestamp_us=ts, token=str(i))
         for i, (t, ts) in enumerate([("b", 5), ("a", 9), ("b", 1), ("c", 2)])]
    assert [(x.scenario_type, x.timestamp_us) for x in order_by_type(s)] == [("a", 9), ("b", 1), ("b", 5), ("c", 2)]
    assert [x.scenario_type for x in order_by_type(s, ["c", "a"])] == ["c", "a"]


def _args(root, out, *checkpoints, extra=()):
    """`checkpoints`: "role=path" items, each becomes --role path (or --checkpoint BUNDLE for "bundle=...")."""
    flags = [part for item in checkpoints for part in (f"--{item.split('=', 1)[0]}", item.split("=", 1)[1])]
    return ["render-scenes", "--data-root", str(root), "--maps-root", str(root / "maps"), "--split", "test",
            "--out", str(out), *[f if f != "--bundle" else "--checkpoint" for f in flags], *extra]


@pytest.fixture(scope="module")
def saved_checkpoints(models, tmp_path_factory):
    from rapid_planner.models.critic import save_critic
    from rapid_planner.models.student import save_student

    teacher, student, critic = models
    folder = tmp_path_factory.mktemp("ckpt")
    return {"teacher": str(teacher.save(folder / "teacher.pt")),
            "student": str(save_student(folder / "student.pt", student)),
            "critic": str(save_critic(folder / "critic.pt", critic))}


def test_cli_names_missing_checkpoint(synthetic_tiny, saved_checkpoints, tmp_path):
    from rapid_planner.cli import main

    ghost = tmp_path / "nowhere" / "teacher.pt"
    with pytest.raises(SystemExit) as err:
        main(_args(synthetic_tiny, tmp_path / "o", f"teacher={ghost}", f"student={saved_checkpoints['student']}"))
    assert str(ghost) in str(err.value) and "teacher" in str(err.value)

    ghost = tmp_path / "critic_missing.pt"
    with pytest.raises(SystemExit) as err:
        main(_args(synthetic_tiny, tmp_path / "o", f"teacher={saved_checkpoints['teacher']}",
                   f"student={saved_checkpoints['student']}", f"critic={ghost}"))
    assert str(ghost) in str(err.value) and "critic" in str(err.value)

    with pytest.raises(SystemExit) as err:
        main(_args(synthetic_tiny, tmp_path / "o", f"teacher={saved_checkpoints['teacher']}"))
    assert "student" in str(err.value)
    assert not (tmp_path / "o").exists()


def test_cli_renders_first_scenario_of_each_type(synthetic_tiny, dataset, saved_checkpoints, tmp_path, captured,
                                                 capsys):
    from rapid_planner.cli import main

    types = sorted({r.scenario_type for r in dataset.scenarios})[:2][::-1]  # asked order, not alphabetical
    out = tmp_path / "scenes"
    rc = main(_args(synthetic_tiny, out, *(f"{k}={v}" for k, v in saved_checkpoints.items()),
                    extra=["--scenario-types", *types, "no_such_type", "--iteration", str(ITERATION),
                           "--num-candidates", "4", "--seed", "2"]))
    assert rc == 0
    assert sorted(p.name for p in out.glob("*.png")) == [f"{i:02d}_{t}.png" for i, t in enumerate(types)]
    for path in out.glob("*.png"):
        _png_size(path)
    assert "no_such_type" in capsys.readouterr().out
    for call, t in zip(captured, types):
        assert call["scene"].scenario_type == t
        assert call["candidates_m"].shape[0] == 4 and call["q"].shape == (4,)
