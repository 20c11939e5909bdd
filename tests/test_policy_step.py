"""The one planning step of the learned planners (`rapid_planner.policy.policy_step`) and the harness planners that
wrap it: global-frame plans equal to the policy's own output, per-scene noise streams (a scene's plan does not
depend on its batch), re-seeding per scenario, and the harness RAPiD planner closed loop."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch
from rapid_planner.geometry.frames import ego_to_global
from rapid_planner.models.critic import Critic, CriticConfig, save_critic
from rapid_planner.models.student import ConsistencyStudent, save_student
from rapid_planner.policy import model_cache
from rapid_planner.policy.policy_step import PolicyStep, TeacherStep, load_rapid_step
from rapid_planner.sim.learned_planner import RAPiDPlanner, TeacherPlanner
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from student_helpers import perturbed_teacher


@pytest.fixture(scope="module")
def dataset(official_mini):
    return official_mini


@pytest.fixture(scope="module")
def scenes(dataset):
    """Three scenes of different scenarios (different agents and maps around the ego)."""
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"][:3]
    return [dataset.builder(s.token, (0,)).build(0) for s in tagged]


@pytest.fixture(scope="module")
def teacher():
    return perturbed_teacher()  # its DiT is not zero: plans depend on the noise


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, teacher):
    """teacher.pt, student.pt, critic.pt of untrained networks sized for the tiny teacher."""
    folder = tmp_path_factory.mktemp("bundle")
    teacher.save(folder / "teacher.pt")
    torch.manual_seed(0)
    save_student(folder / "student.pt", ConsistencyStudent.from_teacher(teacher))
    ego = teacher.state_normalizer
    config = CriticConfig.for_teacher(teacher.config.hidden_dim, state_mean=ego.mean[0, 0].tolist(),
                                      state_std=ego.std[0, 0].tolist())
    save_critic(folder / "critic.pt", Critic(config))
    return folder


@pytest.fixture
def fresh_cache():
    model_cache.clear()
    yield
    model_cache.clear()


def _rapid(bundle, **overrides):
    return load_rapid_step(str(bundle / "teacher.pt"), str(bundle / "student.pt"), str(bundle / "critic.pt"), "cpu",
                           **{"num_candidates": 8, **overrides})


def test_teacher_step_equals_the_teacher_in_the_global_frame(teacher, scenes):
    step = TeacherStep(teacher)
    out = step.plan(scenes[:1], [PolicyStep.generator(5)])
    raw = to_torch(build_features_batch(scenes[:1], FeatureConfig.from_model_config(teacher.config)))
    direct = teacher.plan(raw, noise=teacher.noise(1, torch.Generator().manual_seed(5)))[0].double().numpy()
    np.testing.assert_array_equal(out.ego_plans[0], direct)
    np.testing.assert_array_equal(out.plans[0], ego_to_global(direct, scenes[0].ego.current))
    assert out.plans.shape == (1, teacher.config.future_len, 3)
    assert out.timings["feature_ms"] > 0 and out.timings["inference_ms"] > 0


def test_rapid_step_equals_the_policy(bundle, scenes, fresh_cache):
    step = _rapid(bundle)
    out = step.plan(scenes[:1], [PolicyStep.generator(2)])
    policy = RAPiDPolicy.from_checkpoints(bundle / "teacher.pt", bundle / "student.pt", bundle / "critic.pt",
                                          num_candidates=8)
    raw = to_torch(build_features_batch(scenes[:1], step.feature_config))
    direct = policy.plan(raw, generator=torch.Generator().manual_seed(2))
    np.testing.assert_array_equal(out.ego_plans[0], direct.ego_plan[0].double().numpy())
    assert out.candidates.shape == (1, 8, 80, 4) and out.scores.shape == (1, 8)
    assert int(out.index[0]) == int(out.scores[0].argmax())
    assert {"feature_ms", "inference_ms", "normalize", "encoder", "sampler", "critic", "total"} <= set(out.timings)


def test_a_critic_that_reads_the_ego_dynamics_gets_each_scenes_own(bundle, teacher, scenes, fresh_cache, tmp_path):
    from rapid_planner.features.ego_dynamics import ego_dynamics_batch

    ego = teacher.state_normalizer
    config = CriticConfig.for_teacher(teacher.config.hidden_dim, state_mean=ego.mean[0, 0].tolist(),
                                      state_std=ego.std[0, 0].tolist(), ego_dynamics=True)
    torch.manual_seed(1)
    critic = Critic(config)
    with torch.no_grad():  # make Q depend visibly on the ego dynamics (an untrained head barely does)
        critic.state_std[-6:] = 0.01
    path = save_critic(tmp_path / "critic.pt", critic)
    step = load_rapid_step(str(bundle / "teacher.pt"), str(bundle / "student.pt"), str(path), device="cpu",
                           num_candidates=8)
    out = step.plan(scenes, [PolicyStep.generator(3) for _ in scenes])
    dynamics = torch.from_numpy(ego_dynamics_batch(scenes))
    assert len({tuple(d.tolist()) for d in dynamics}) == len(scenes)  # the scenes' egos move differently
    raw = to_torch(build_features_batch(scenes, step.feature_config))
    policy = step.model
    with torch.inference_mode():
        encoded = policy.teacher.encode(policy.normalize(raw))
        expected = policy.critic.q(policy.critic.state_input(encoded, dynamics), out.candidates)
        still = policy.critic.q(policy.critic.state_input(encoded, torch.zeros_like(dynamics)), out.candidates)
    torch.testing.assert_close(out.scores, expected, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(out.scores, still, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="reads the ego's dynamics"):
        policy.plan(raw)


@pytest.mark.parametrize("kind", ["teacher", "rapid", "rapid-random"])
def test_a_scenes_plan_does_not_depend_on_its_batch(kind, teacher, bundle, scenes, fresh_cache):
    """Each scene draws its noise from its own generator: alone or batched with others, the same plan."""
    step = TeacherStep(teacher) if kind == "teacher" else _rapid(
        bundle, selection="random" if kind == "rapid-random" else "critic")
    seeds = [11, 12, 13]
    batched = step.plan(scenes, [PolicyStep.generator(s) for s in seeds])
    for b, (scene, seed) in enumerate(zip(scenes, seeds)):
        alone = step.plan([scene], [PolicyStep.generator(seed)])
        np.testing.assert_allclose(batched.plans[b], alone.plans[0], atol=1e-4)
        if batched.index is not None:
            assert int(batched.index[b]) == int(alone.index[0])
    reordered = step.plan(scenes[::-1], [PolicyStep.generator(s) for s in seeds[::-1]])
    np.testing.assert_allclose(reordered.plans[::-1], batched.plans, atol=1e-4)


def test_generators_must_match_the_scenes(teacher, scenes):
    with pytest.raises(ValueError, match="3 scenes but 1 generators"):
        TeacherStep(teacher).plan(scenes, [PolicyStep.generator(0)])


def test_rapid_and_teacher_share_the_cached_teacher(bundle, fresh_cache):
    from rapid_planner.policy.policy_step import load_teacher_step

    rapid = _rapid(bundle)
    again = _rapid(bundle, seed=7)  # the seed is the caller's noise stream, not part of the cached policy
    assert again.model is rapid.model
    assert load_teacher_step(str(bundle / "teacher.pt"), "cpu").teacher is rapid.teacher
    assert model_cache.size() == 2


def test_harness_rapid_planner_closed_loop(dataset, bundle, fresh_cache):
    """The harness RAPiD planner (every number of the README goes through it): the plans it returns are the
    step's, each scenario replays its noise from `seed`, another seed gives other candidates."""
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"]
    paths = dict(teacher=str(bundle / "teacher.pt"), student=str(bundle / "student.pt"),
                 critic=str(bundle / "critic.pt"))
    planner = RAPiDPlanner(**paths, device="cpu", seed=1, num_candidates=8)
    config = SimulationConfig(duration_s=0.5)
    first = run_scenario(dataset, tagged[0], planner, config)
    assert first.planner_name == "rapid" and first.plans.shape == (5, 80, 3) and np.isfinite(first.plans).all()
    assert all({"feature_ms", "inference_ms", "encoder", "sampler", "critic"} <= set(r) for r in first.planner_reports)
    assert planner.last.candidates.shape == (1, 8, 80, 4)
    assert np.hypot(*(first.plans[:, 0, :2] - first.ego_states[:, :2]).T).max() < 50.0
    run_scenario(dataset, tagged[1], planner, config)  # another scenario in between
    replay = run_scenario(dataset, tagged[0], planner, config)
    np.testing.assert_array_equal(replay.plans, first.plans)
    other = run_scenario(dataset, tagged[0], RAPiDPlanner(**paths, device="cpu", seed=2, num_candidates=8), config)
    assert np.abs(other.plans - first.plans).max() > 1e-6


def test_teacher_planner_continues_a_given_stream(teacher, scenes):
    """The replay buffer's rollouts continue one noise stream across scenarios: not re-seeded at initialize."""
    seeded = TeacherPlanner(teacher=teacher, seed=4)
    shared = TeacherPlanner(teacher=teacher, generator=PolicyStep.generator(4))
    seeded.initialize(None)
    shared.initialize(None)
    first = seeded.compute_plan(scenes[0])
    np.testing.assert_array_equal(shared.compute_plan(scenes[0]), first)
    seeded.initialize(None)  # re-seeded: the same plan again
    shared.initialize(None)  # continues its stream: another plan
    np.testing.assert_array_equal(seeded.compute_plan(scenes[0]), first)
    assert np.abs(shared.compute_plan(scenes[0]) - first).max() > 1e-6


def test_pdm_selection_picks_the_best_scored_candidate(bundle, scenes, fresh_cache):
    """selection "pdm": the same K candidates as every selection, the driven one the scorer ranks first on its scene,
    its scores and time in the output; without a scene selector the step refuses to build."""
    from rapid_planner.scoring.pdm_selection import pdm_scores, pdm_selector

    step = _rapid(bundle, selection="pdm", scene_selector=pdm_selector())
    gens = lambda: [PolicyStep.generator(s) for s in (3, 4)]  # noqa: E731
    out = step.plan(scenes[:2], gens())
    random = _rapid(bundle, selection="random").plan(scenes[:2], gens())
    torch.testing.assert_close(out.candidates, random.candidates)  # selection does not change the draw
    ego = step.model.to_ego_plan(out.candidates).double().numpy()
    for b, scene in enumerate(scenes[:2]):
        s = pdm_scores(scene, ego[b])
        np.testing.assert_allclose(out.scores[b].numpy(), s)
        assert int(out.index[b]) == int(np.argmax(s))
        np.testing.assert_array_equal(out.ego_plans[b], ego[b, int(out.index[b])])
        np.testing.assert_allclose(out.plans[b], ego_to_global(ego[b, int(out.index[b])], scene.ego.current))
    assert out.timings["pdm_ms"] > 0 and out.timings["inference_ms"] >= out.timings["pdm_ms"]
    with pytest.raises(ValueError, match="scene_selector"):
        _rapid(bundle, selection="pdm")


def test_cascade_selection_rescores_the_critics_best_candidates(bundle, scenes, fresh_cache):
    """selection "cascade": the critic's Q̄ of the same K candidates, the scorer's pick among the critic's
    `cascade_top` best (progress over those); top 1 is the critic's pick, top K the pdm selection's."""
    from rapid_planner.policy.policy_step import cascade_candidates
    from rapid_planner.scoring.pdm_selection import pdm_scores, pdm_selector

    gens = lambda: [PolicyStep.generator(s) for s in (3, 4)]  # noqa: E731
    critic = _rapid(bundle, selection="critic").plan(scenes[:2], gens())
    pdm = _rapid(bundle, selection="pdm", scene_selector=pdm_selector()).plan(scenes[:2], gens())
    out = _rapid(bundle, selection="cascade", cascade_top=3, scene_selector=pdm_selector()).plan(scenes[:2], gens())
    torch.testing.assert_close(out.candidates, critic.candidates)
    torch.testing.assert_close(out.scores, critic.scores)  # the critic's values of all K are reported
    ego = _rapid(bundle, selection="critic").model.to_ego_plan(out.candidates).double().numpy()
    q = critic.scores.double().numpy()
    for b, scene in enumerate(scenes[:2]):
        top = np.argsort(-q[b])[:3]
        assert q[b, top].min() >= np.delete(q[b], top).max()
        assert int(out.index[b]) == int(top[np.argmax(pdm_scores(scene, ego[b, top]))])
        np.testing.assert_array_equal(out.ego_plans[b], ego[b, int(out.index[b])])
    assert out.timings["pdm_ms"] > 0
    one = _rapid(bundle, selection="cascade", cascade_top=1, scene_selector=pdm_selector()).plan(scenes[:2], gens())
    every = _rapid(bundle, selection="cascade", cascade_top=50, scene_selector=pdm_selector()).plan(scenes[:2], gens())
    torch.testing.assert_close(one.index, critic.index)
    for b in range(2):  # all K scored: a pick of the pdm selection's best score (ties are broken in another order)
        assert float(pdm.scores[b, int(every.index[b])]) == float(pdm.scores[b].max())
    np.testing.assert_array_equal(cascade_candidates(np.array([[0.1, 0.3, 0.3, 0.2]]), 3), [[1, 2, 3]])
    with pytest.raises(ValueError, match="scene_selector"):
        _rapid(bundle, selection="cascade")
    with pytest.raises(ValueError, match="needs a critic"):
        load_rapid_step(str(bundle / "teacher.pt"), str(bundle / "student.pt"), None, "cpu", selection="cascade",
                        scene_selector=pdm_selector())
    with pytest.raises(ValueError, match="cascade_top"):
        _rapid(bundle, selection="cascade", cascade_top=0, scene_selector=pdm_selector())


def test_harness_rapid_planner_with_cascade_selection(dataset, bundle, fresh_cache):
    """The harness planner wires the scene selector for "cascade" too; the critic is required."""
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"]
    planner = RAPiDPlanner(teacher=str(bundle / "teacher.pt"), student=str(bundle / "student.pt"),
                           critic=str(bundle / "critic.pt"), device="cpu", seed=1, num_candidates=8,
                           selection="cascade", cascade_top=2)
    result = run_scenario(dataset, tagged[0], planner, SimulationConfig(duration_s=0.3))
    assert np.isfinite(result.plans).all() and all("pdm_ms" in r for r in result.planner_reports)
    top = np.argsort(-planner.last.scores[0].double().numpy())[:2]
    assert int(planner.last.index[0]) in top.tolist()


def test_harness_rapid_planner_with_pdm_selection(dataset, bundle, fresh_cache):
    """The harness planner wires the scene selector itself: no critic needed, the scorer's pick is driven."""
    tagged = [s for s in dataset.scenarios if s.scenario_type != "unknown"]
    planner = RAPiDPlanner(teacher=str(bundle / "teacher.pt"), student=str(bundle / "student.pt"), critic=None,
                           device="cpu", seed=1, num_candidates=8, selection="pdm")
    result = run_scenario(dataset, tagged[0], planner, SimulationConfig(duration_s=0.3))
    assert np.isfinite(result.plans).all() and all("pdm_ms" in r for r in result.planner_reports)
    assert int(planner.last.index[0]) == int(planner.last.scores[0].argmax())
