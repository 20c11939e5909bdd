"""The modified PDM scorer on small hand-built scenes (`rapid_planner.scoring.synthetic.road_scene`)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
import torch

from rapid_planner.data.scene import AgentType, TrafficLight
from rapid_planner.dynamics.vehicle import EGO_STATE_DIM
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.geometry.boxes import box_corners, box_distance, boxes_overlap
from rapid_planner.geometry.polygon_index import PolygonIndex
from rapid_planner.scoring.config import ScorerConfig, pdm_closed, run_time_selection
from rapid_planner.scoring.observation import build_observation
from rapid_planner.scoring.pdm_scorer import score
from rapid_planner.scoring.synthetic import candidate_fan, road_scene

DT = 0.1
T = np.arange(1, 81) * DT
VEHICLE, PEDESTRIAN = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN)


def straight(speed_profile: np.ndarray, y: float = 0.0) -> np.ndarray:
    """Rear-axle poses [80, 3] along +x from the origin with speeds [80] (m/s)."""
    x = np.cumsum(speed_profile * DT)
    return np.stack([x, np.full_like(x, y), np.zeros_like(x)], -1)


def const(v: float) -> np.ndarray:
    return straight(np.full(80, v))


def run(scene, *cands, config=None):
    return score(scene, torch.as_tensor(np.stack(cands)), config or ScorerConfig())


def states_from_xy(x: np.ndarray, y: np.ndarray, v: float) -> torch.Tensor:
    """Hand-made simulated states [1, T, 11] at constant speed and heading 0."""
    s = torch.zeros(1, len(x), EGO_STATE_DIM, dtype=torch.float64)
    s[0, :, S.X], s[0, :, S.Y], s[0, :, S.VELOCITY_X] = torch.as_tensor(x), torch.as_tensor(y), v
    return s


def test_polygon_index_matches_shapely_on_a_non_convex_polygon():
    ring = np.array([[0, 0], [10, 0], [10, 10], [5, 3], [0, 10]], dtype=np.float64)
    square = np.array([[20, 0], [25, 0], [25, 5], [20, 5]], dtype=np.float64)
    index = PolygonIndex([ring, square], cell_size=3.0)
    pts = np.random.default_rng(0).uniform(-2, 27, (4000, 2))
    got = index.contains(torch.as_tensor(pts)).numpy()
    for j, r in enumerate([ring, square]):
        expected = shapely.contains_xy(shapely.Polygon(r), pts[:, 0], pts[:, 1])
        assert (got[:, j] == expected).all()


def test_polygon_index_in_global_coordinates_triangulates_each_ring_once():
    """Rings in UTM-sized coordinates with the ego's `origin` subtracted: the same membership as the local rings
    (exact, as shapely says), and a ring met again (the next planning step) comes from the triangulation cache."""
    from rapid_planner.geometry import polygon_index

    origin = np.array([664_321.25, 3_997_512.75])
    ring = np.array([[0, 0], [10, 0], [10, 10], [5, 3], [0, 10]], dtype=np.float64)
    square = np.array([[20, 0], [25, 0], [25, 5], [20, 5]], dtype=np.float64)
    pts = np.random.default_rng(1).uniform(-2, 27, (4000, 2))
    before = polygon_index._triangles.cache_info()
    index = PolygonIndex([ring + origin, np.zeros((2, 2)), square + origin], cell_size=3.0, origin=origin)
    got = index.contains(torch.as_tensor(pts)).numpy()
    assert got.shape == (4000, 3) and not got[:, 1].any()  # a degenerate ring keeps its slot, never contains
    for j, r in ((0, ring), (2, square)):
        assert (got[:, j] == shapely.contains_xy(shapely.Polygon(r), pts[:, 0], pts[:, 1])).all()
    moved = origin + [3.0, -1.0]  # the next step: the ego moved, the map did not
    again = PolygonIndex([ring + origin, square + origin], cell_size=3.0, origin=moved)
    after = polygon_index._triangles.cache_info()
    assert after.hits - before.hits == 2 and after.misses - before.misses <= 2
    shifted = again.contains(torch.as_tensor(pts - [3.0, -1.0])).numpy()
    np.testing.assert_array_equal(shifted, got[:, [0, 2]])


def test_box_overlap_and_distance():
    a = box_corners(torch.zeros(2, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64), 4.0, 2.0)
    b = box_corners(torch.tensor([5.0, 0.0], dtype=torch.float64), torch.tensor(math.pi / 4, dtype=torch.float64),
                    2.0, 2.0)
    assert not bool(boxes_overlap(a, b))
    assert float(box_distance(a, b)) == pytest.approx(5.0 - 2.0 - math.sqrt(2.0), abs=1e-9)
    c = box_corners(torch.tensor([2.5, 0.5], dtype=torch.float64), torch.tensor(0.3, dtype=torch.float64), 2.0, 1.0)
    assert bool(boxes_overlap(a, c)) and float(box_distance(a, c)) == 0.0


def test_free_road_scores_high():
    r = run(road_scene(10.0), const(10.0))
    assert float(r.multiplicative[0]) == 1.0
    assert float(r.ttc[0]) == 1.0 and float(r.comfort[0]) == 1.0 and float(r.proximity[0]) == 1.0
    # LF is the best single lane's time-mean (Diffusion-ES): the route is split into lanes at x = 30 and 50
    assert float(r.lane_following[0]) > 0.85
    assert float(r.total[0]) > 0.95


def test_head_on_collision_scores_zero():
    scene = road_scene(10.0, agents=[(30.0, 0.0, math.pi, 10.0, VEHICLE)])
    r = run(scene, const(10.0))
    assert float(r.no_collision[0]) == 0.0
    assert float(r.total[0]) == 0.0
    assert int(r.collision_step[0]) < 20


def test_being_rear_ended_is_not_at_fault():
    scene = road_scene(5.0, agents=[(-9.0, 0.0, 0.0, 15.0, VEHICLE)])
    r = run(scene, const(5.0))
    assert float(r.no_collision[0]) == 1.0
    assert int(r.collision_step[0]) == 41  # no at-fault collision


def test_static_object_hit_scores_half():
    scene = road_scene(10.0, statics=[(20.0, 0.0, 0.0)])
    r = run(scene, const(10.0))
    assert float(r.no_collision[0]) == 0.5
    # a vehicle standing still is an agent: hitting it scores 0
    r_vehicle = run(road_scene(10.0, agents=[(20.0, 0.0, 0.0, 0.0, VEHICLE)]), const(10.0))
    assert float(r_vehicle.no_collision[0]) == 0.0


def test_leaving_the_drivable_area_scores_zero():
    scene = road_scene(8.0)
    off = straight(np.full(80, 8.0))
    off[:, 1] = -8.0 * np.clip(T / 3.0, 0, 1) ** 2
    off[:, 2] = np.arctan2(np.gradient(off[:, 1]), np.gradient(off[:, 0]))
    r = run(scene, const(8.0), off)
    assert r.drivable_area.tolist() == [1.0, 0.0]
    assert float(r.total[1]) == 0.0
    # the Diffusion-ES rule: when every candidate is off-road, DA does not discriminate
    assert float(run(scene, off).drivable_area[0]) == 1.0
    assert float(run(scene, off, config=pdm_closed()).drivable_area[0]) == 0.0


def _veer(scene_speed: float, after_s: float) -> np.ndarray:
    """Straight at `scene_speed`, then 1.5 m to the right over 3 s from `after_s` on: the right corners leave the
    road, the centre stays in the lane (no oncoming travel)."""
    plan = straight(np.full(80, scene_speed))
    plan[:, 1] = -1.5 * np.clip((T - after_s) / 3.0, 0, 1) ** 2
    plan[:, 2] = np.arctan2(np.gradient(plan[:, 1]), np.gradient(plan[:, 0]))
    return plan


def test_run_time_selection_keeps_the_latest_leaver_of_the_road_and_the_centred_plan():
    scene = road_scene(8.0)
    early, late = _veer(8.0, 0.0), _veer(8.0, 1.5)
    # the reward (Diffusion-ES): all compliant, so DA cannot tell the two apart
    assert run(scene, early, late).drivable_area.tolist() == [1.0, 1.0]
    assert run(scene, early, late, config=replace(ScorerConfig(), all_offroad="zero")).drivable_area.tolist() == [0, 0]
    r = run(scene, early, late, config=run_time_selection())
    da = r.drivable_area.tolist()
    assert da[1] == 1.0 and 0.0 < da[0] < 0.8, da
    assert float(r.total[1]) > float(r.total[0])
    # with one candidate on the road the rule does not apply: the leavers score 0 as always
    assert run(scene, early, late, const(8.0), config=run_time_selection()).drivable_area.tolist() == [0.0, 0.0, 1.0]
    # the run-time scorer also multiplies by [LANE]: a plan 0.6 m off the centerline (on the road) loses to the
    # centred one by its share of 10 m, where the reward tells them apart only through lane following
    offset = straight(np.full(80, 8.0), y=-0.6)
    reward, at_run_time = run(scene, const(8.0), offset), run(scene, const(8.0), offset, config=run_time_selection())
    assert reward.drivable_area.tolist() == [1.0, 1.0] and at_run_time.drivable_area.tolist() == [1.0, 1.0]
    assert float(reward.centerline[1]) == 1.0 and 0.94 < float(at_run_time.centerline[1]) < 0.98
    assert float(reward.total[0] - reward.total[1]) < 0.005
    assert float(at_run_time.total[0] - at_run_time.total[1]) > 0.03
    # the selector ranks with the run-time rules
    from rapid_planner.scoring.pdm_selection import pdm_selector
    ego = np.stack([early, late])[None]
    index, scores = pdm_selector()([scene], ego)
    assert int(index[0]) == 1 and scores[0, 1] > scores[0, 0]
    with pytest.raises(ValueError, match="all_offroad"):
        ScorerConfig(all_offroad="sometimes")
    # the deployed rules are named (DeployConfig.pdm_rules): "reward" is PDM selection as it was before stop 37
    from rapid_planner.policy.deploy_config import DeployConfig
    from rapid_planner.scoring.pdm_selection import scene_selector_for
    _, reward_scores = scene_selector_for("pdm", "reward")([scene], ego)
    _, run_time_scores = scene_selector_for("pdm", DeployConfig(selection="pdm").pdm_rules)([scene], ego)
    np.testing.assert_allclose(run_time_scores, scores)
    assert reward_scores[0, 0] > run_time_scores[0, 0] + 0.2  # the reward calls the early leaver compliant too
    assert scene_selector_for("critic", "reward") is None
    with pytest.raises(ValueError, match="pdm rules"):
        scene_selector_for("pdm", "hindsight")
    with pytest.raises(ValueError, match="pdm_rules"):
        DeployConfig(pdm_rules="hindsight")
    from rapid_planner.policy.deploy_config import PDM_RULES
    from rapid_planner.scoring.pdm_selection import SCORER_RULES
    assert set(PDM_RULES) == set(SCORER_RULES)  # the torch-free names the command line offers are the table's keys


@pytest.mark.parametrize("metres, expected", [(3.0, 0.5), (7.0, 0.0), (1.0, 1.0)])
def test_driving_in_the_oncoming_lane(metres, expected):
    """Start in the oncoming lane (y = 4) at 5 m/s and return after `metres` of oncoming travel."""
    scene = road_scene(5.0, ego_pose=(0.0, 4.0, 0.0))
    steps = np.arange(41)
    x = 0.5 * steps
    y = np.where(steps <= round(metres / 0.5), 4.0, 0.0)
    r = score(scene, states_from_xy(x, y, 5.0), ScorerConfig())
    assert float(r.driving_direction[0]) == expected


def test_overspeeding_lowers_the_speed_term_as_the_formula_says():
    scene = road_scene(16.0)
    r = run(scene, const(16.0), const(14.0))  # the second slows down from 16 to 14 m/s
    speeds = torch.hypot(r.states[..., S.VELOCITY_X], r.states[..., S.VELOCITY_Y])
    expected = torch.clamp(1 - torch.clamp(speeds - 15.0, min=0).sum(-1) * 0.1 / (2.23 * 4.0), min=0.0)
    assert torch.allclose(r.speed_limit, expected, atol=1e-12)
    assert 0.3 < float(r.speed_limit[0]) < 0.7
    assert float(r.speed_limit[0]) < float(r.speed_limit[1]) < 1.0
    assert float(run(road_scene(14.0), const(14.0)).speed_limit[0]) == 1.0
    assert float(run(scene, const(16.0), config=pdm_closed()).speed_limit[0]) == 1.0


def test_jerky_candidate_fails_comfort():
    scene = road_scene(10.0)
    jerky = straight(10.0 + 3.0 * np.sin(2 * np.pi * T / 1.2))
    r = run(scene, const(10.0), jerky)
    assert r.comfort.tolist() == [1.0, 0.0]
    assert float(r.total[1]) < float(r.total[0])


def test_tailgating_lowers_proximity_and_ttc():
    lead_x = 4.049 + 6.0 + 2.25  # lead box centre: 6 m ahead of the ego's front bumper
    scene = road_scene(10.0, agents=[(lead_x, 0.0, 0.0, 10.0, VEHICLE)])
    obs = build_observation(scene)
    assert obs.lead_object == 0
    # the lead is also forecast at 0.8 × its speed: following means settling at 8 m/s
    follow = straight(np.maximum(10.0 - 2.0 * T, 8.0))
    tailgate = straight(10.0 + 0.7 * T)
    r = score(scene, torch.as_tensor(np.stack([follow, tailgate])), ScorerConfig(), observation=obs)
    assert float(r.proximity[0]) == 1.0 and float(r.ttc[0]) == 1.0
    assert float(r.proximity[1]) < 1.0
    assert float(r.ttc[1]) == 0.0
    assert float(r.total[1]) < float(r.total[0])


def test_progress_is_normalised_over_candidates():
    scene = road_scene(8.0)
    r = run(scene, const(8.0), straight(np.maximum(8.0 - 1.0 * T, 4.0)), straight(np.maximum(8.0 - 4.0 * T, 0.0)))
    assert float(r.progress.max()) == 1.0
    best = float(r.progress_raw[0])
    assert float(r.progress[1]) == pytest.approx(float(r.progress_raw[1]) / best)
    assert 0.3 < float(r.progress[1]) < 0.9
    # braking to a stop: least progress, normalised by the same best candidate
    assert float(r.progress[2]) == pytest.approx(float(r.progress_raw[2]) / best)
    assert float(r.progress[2]) < float(r.progress[1])


def test_progress_against_a_reference_scores_each_candidate_as_in_a_pair():
    """progress_reference=r: every candidate's score equals its score in the pair (candidate, r)."""
    scene = road_scene(8.0)
    fast, mid, slow = const(8.0), straight(np.maximum(8.0 - 1.0 * T, 4.0)), straight(np.maximum(8.0 - 4.0 * T, 0.0))
    together = score(scene, torch.as_tensor(np.stack([fast, mid, slow])), ScorerConfig(), progress_reference=1)
    for i, cand in enumerate((fast, mid, slow)):
        pair = run(scene, cand, mid)
        assert float(together.total[i]) == pytest.approx(float(pair.total[0]), abs=1e-12)
    assert float(together.progress[0]) == 1.0 and float(together.progress[1]) == 1.0  # faster than r: capped at 1
    assert float(together.progress[2]) < 1.0


def test_red_light_on_the_route_blocks():
    go = const(10.0)
    stop = straight(np.maximum(10.0 - 4.0 * T, 0.0))  # stops after 12.5 m, front bumper ≈ 16.5 m
    for light, expected_go in ((TrafficLight.RED, 0.0), (TrafficLight.GREEN, 1.0)):
        r = run(road_scene(10.0, light=light), go, stop)
        assert float(r.no_collision[0]) == expected_go
        assert float(r.no_collision[1]) == 1.0


def test_batched_equals_one_by_one():
    scene = road_scene(8.0, agents=[(40.0, 0.0, 0.0, 6.0, VEHICLE), (40.0, 4.0, math.pi, 6.0, VEHICLE),
                                    (15.0, -8.0, math.pi / 2, 1.0, PEDESTRIAN)], statics=[(30.0, 1.8, 0.0)])
    cands = torch.as_tensor(candidate_fan(scene, 12, seed=3))
    # DA's "all candidates off-road" rule and the progress normalisation are the only cross-candidate terms
    config = replace(ScorerConfig(), all_offroad="zero")
    obs = build_observation(scene, config)
    batched = score(scene, cands, config, observation=obs)
    per_term = ["no_collision", "drivable_area", "driving_direction", "speed_limit", "centerline", "progress_raw",
                "ttc", "comfort", "lane_following", "proximity", "collision_step", "ttc_step", "multiplicative"]
    singles = [score(scene, cands[i:i + 1], config, observation=obs) for i in range(len(cands))]
    for name in per_term:
        together = getattr(batched, name)
        alone = torch.cat([getattr(s, name) for s in singles])
        assert torch.allclose(together.double(), alone.double(), atol=1e-9), name
    assert torch.allclose(batched.states, torch.cat([s.states for s in singles]), atol=1e-10)
    # totals: the one-by-one terms with the batch's progress normalisation
    cat = {name: torch.cat([getattr(s, name) for s in singles]) for name in per_term}
    weighted = (2 * batched.progress + 5 * cat["ttc"] + 5 * cat["comfort"] + cat["lane_following"]
                + 5 * cat["proximity"]) / 18
    assert torch.allclose(batched.total, cat["multiplicative"] * weighted, atol=1e-12)
    assert len(set(batched.no_collision.tolist())) > 1 or len(set(batched.ttc.tolist())) > 1  # a varied batch


def test_bad_candidates_are_rejected():
    scene = road_scene(8.0)
    with pytest.raises(ValueError, match="non-finite"):
        score(scene, torch.full((1, 80, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="needs 40"):
        score(scene, torch.zeros(1, 10, 3, dtype=torch.float64))


def _with_log_future(scene, poses: np.ndarray, valid=None):
    """`scene` with its one agent's logged future set to `poses` [80, 3] (0.1 s apart, the first at 0.1 s)."""
    from rapid_planner.data.scene import Agents

    a = scene.agents
    n, f = len(a), len(poses)
    pose = np.broadcast_to(poses, (n, f, 3)).copy()
    seen = np.ones((n, f), bool) if valid is None else np.broadcast_to(valid, (n, f)).copy()
    scene.agents_future = Agents(list(a.track_ids), a.types.copy(), pose, np.zeros((n, f, 2)),
                                 np.broadcast_to(a.size[:, -1:], (n, f, 2)).copy(), seen)
    return scene


def test_hindsight_moves_the_agents_as_the_log_did():
    """A head-on car that the log shows turning off the road is a collision for the deployable scorer and none in
    hindsight; a parked car that the log shows pulling into the lane is the reverse."""
    from rapid_planner.scoring.config import hindsight

    head_on = road_scene(10.0, agents=[(30.0, 0.0, math.pi, 10.0, VEHICLE)])
    off_road = np.stack([np.full(80, 30.0), np.full(80, 40.0), np.full(80, math.pi)], -1)
    _with_log_future(head_on, off_road)
    assert float(run(head_on, const(10.0)).no_collision[0]) == 0.0
    assert float(run(head_on, const(10.0), config=hindsight()).no_collision[0]) == 1.0

    parked = road_scene(10.0, agents=[(25.0, -3.0, 0.0, 0.0, VEHICLE)])  # beside the lane, standing
    pulls_in = np.stack([np.full(80, 25.0), np.where(T < 0.5, -3.0, 0.0), np.zeros(80)], -1)
    _with_log_future(parked, pulls_in)
    assert float(run(parked, const(10.0)).no_collision[0]) == 1.0
    assert float(run(parked, const(10.0), config=hindsight()).no_collision[0]) == 0.0


def test_hindsight_drops_an_agent_the_log_has_lost_and_needs_the_future():
    from rapid_planner.scoring.config import hindsight

    ahead = road_scene(10.0, agents=[(30.0, 0.0, math.pi, 0.0, VEHICLE)])  # standing in the lane, head-on
    _with_log_future(ahead, np.tile([30.0, 0.0, math.pi], (80, 1)), valid=np.arange(80) < 3)  # lost after 0.3 s
    assert float(run(ahead, const(10.0), config=hindsight()).no_collision[0]) == 1.0
    ahead.agents_future = None
    with pytest.raises(ValueError, match="agents' future"):
        run(ahead, const(10.0), config=hindsight())
    with pytest.raises(ValueError, match="forecast"):
        ScorerConfig(forecast="oracle")
