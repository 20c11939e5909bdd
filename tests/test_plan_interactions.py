"""features.plan_interactions: the clearances and lane margins of ego plans, checked on scenes built by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rapid_planner.dynamics.vehicle import pacifica
from rapid_planner.features.plan_interactions import (DEFAULT_FEATURES, FEATURES_PER_TIME, MARGIN_CLAMP,
                                                      SAMPLE_STRIDE, context_dim, num_features, plan_context,
                                                      plan_interactions)

AGENTS, STATICS, LANES, POINTS, ROUTES = 4, 2, 3, 20, 2


def raw_scene(agents=(), statics=(), lanes=(), route=(), red=()) -> dict:
    """Raw DiffusionPlanner inputs [1, ...] with the given agents (x, y, heading, vx, vy, length, width), static
    objects (x, y, heading, length, width) and straight lanes ((x0, y0), (x1, y1), half width); `route` / `red`:
    indices of lanes on the route / with a red light."""
    nap = torch.zeros(1, AGENTS, 21, 11)
    for i, (x, y, h, vx, vy, length, width) in enumerate(agents):
        nap[0, i, -1, :8] = torch.tensor([x, y, math.cos(h), math.sin(h), vx, vy, width, length])
        nap[0, i, -1, 8] = 1.0
    st = torch.zeros(1, STATICS, 10)
    for i, (x, y, h, length, width) in enumerate(statics):
        st[0, i, :6] = torch.tensor([x, y, math.cos(h), math.sin(h), width, length])
    ln = torch.zeros(1, LANES, POINTS, 12)
    for i, ((x0, y0), (x1, y1), hw) in enumerate(lanes):
        t = torch.linspace(0, 1, POINTS)[:, None]
        p = torch.tensor([x0, y0]) + t * torch.tensor([x1 - x0, y1 - y0])
        d = torch.tensor([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
        normal = torch.stack([-d[1], d[0]])
        ln[0, i, :, :2] = p
        ln[0, i, :-1, 2:4] = p[1:] - p[:-1]
        ln[0, i, :, 4:6] = hw * normal
        ln[0, i, :, 6:8] = -hw * normal
        ln[0, i, :, 8 + (2 if i in red else 3)] = 1.0
    rl = torch.zeros(1, ROUTES, POINTS, 12)
    for j, i in enumerate(route):
        rl[0, j] = ln[0, i]
    return {"neighbor_agents_past": nap, "static_objects": st, "lanes": ln, "route_lanes": rl}


def straight_plan(speed: float, y: float = 0.0, heading: float = 0.0, steps: int = 80) -> torch.Tensor:
    """[steps, 3] rear-axle poses at constant speed along x (offset y, fixed heading)."""
    t = 0.1 * torch.arange(1, steps + 1, dtype=torch.float32)
    return torch.stack([speed * t, torch.full_like(t, y), torch.full_like(t, heading)], -1)


def features(raw, plans) -> torch.Tensor:
    """[K, S, 6] for plans [K, T, 3] of one scene."""
    f = plan_interactions(plan_context(raw), plans[None], AGENTS, STATICS, POINTS)[0]
    return f.reshape(plans.shape[0], -1, FEATURES_PER_TIME)


def test_context_and_feature_widths():
    raw = raw_scene()
    assert plan_context(raw).shape == (1, context_dim(AGENTS, STATICS, LANES, POINTS))
    f = plan_interactions(plan_context(raw), straight_plan(5.0)[None, None], AGENTS, STATICS, POINTS)
    assert f.shape == (1, 1, num_features(80)) and num_features(80) == FEATURES_PER_TIME * 80 // SAMPLE_STRIDE


def test_an_empty_scene_gives_the_clamp_everywhere():
    f = features(raw_scene(), torch.stack([straight_plan(5.0), straight_plan(0.0)]))
    torch.testing.assert_close(f[..., [0, 1, 2, 4, 5]], torch.full_like(f[..., [0, 1, 2, 4, 5]], MARGIN_CLAMP))
    torch.testing.assert_close(f[..., 3], torch.zeros_like(f[..., 3]))  # no lane: no heading error


def test_agent_clearance_follows_the_constant_velocity_forecast():
    ego = pacifica()
    # a car 12 m ahead driving away at 5 m/s: a plan at 5 m/s keeps its distance, one at 10 m/s closes in and hits
    raw = raw_scene(agents=[(12.0, 0.0, 0.0, 5.0, 0.0, 4.0, 2.0)])
    f = features(raw, torch.stack([straight_plan(5.0), straight_plan(10.0), straight_plan(0.0)]))
    gap0 = 12.0 - 2.0 - (ego.rear_axle_to_center + ego.length / 3.0)  # front disc centre to the car's rear
    radius = math.hypot(ego.length / 6.0, ego.half_width)
    torch.testing.assert_close(f[0, :, 0], torch.full((16,), gap0 - radius), atol=1e-4, rtol=0)
    assert float(f[1, 0, 0]) < float(f[0, 0, 0]) and float(f[1, 2, 0]) < 0.0  # closing at 5 m/s: contact by 1.5 s
    assert float(f[2, -1, 0]) == MARGIN_CLAMP  # standing still, the car drives away (clamped)
    # a car beside the plan's lane (7 m to the left) is passed, never touched
    side = features(raw_scene(agents=[(20.0, 7.0, 0.0, 0.0, 0.0, 4.0, 2.0)]), straight_plan(5.0)[None])[0, :, 0]
    assert float(side.min()) == pytest.approx(7.0 - 1.0 - radius, abs=1e-4)


def test_static_clearance_is_measured_against_objects_at_rest():
    f = features(raw_scene(statics=[(20.0, 0.0, 0.0, 1.0, 1.0)]), torch.stack([straight_plan(5.0),
                                                                              straight_plan(1.0)]))
    assert float(f[0, :, 1].min()) < 0.0  # drives through the cone
    assert float(f[1, :, 1].min()) > 0.0  # stops short of it
    torch.testing.assert_close(f[..., 0], torch.full_like(f[..., 0], MARGIN_CLAMP))  # no agents


def test_lane_route_and_red_margins_and_heading_error():
    lanes = [((-10.0, 0.0), (90.0, 0.0), 2.0), ((-10.0, 4.0), (90.0, 4.0), 2.0), ((-10.0, 40.0), (90.0, 40.0), 2.0)]
    raw = raw_scene(lanes=lanes, route=[0], red=[2])
    centre_offset = pacifica().rear_axle_to_center
    plans = torch.stack([straight_plan(5.0, y=0.0), straight_plan(5.0, y=4.0), straight_plan(5.0, y=-5.0),
                         straight_plan(5.0, y=0.0, heading=math.pi / 2)])
    f = features(raw, plans)
    torch.testing.assert_close(f[0, :, 2], torch.full((16,), -2.0), atol=1e-3, rtol=0)  # on the centerline
    torch.testing.assert_close(f[0, :, 4], torch.full((16,), -2.0), atol=1e-3, rtol=0)  # which is the route
    torch.testing.assert_close(f[1, :, 2], torch.full((16,), -2.0), atol=1e-3, rtol=0)  # on the next lane
    torch.testing.assert_close(f[1, :, 4], torch.full((16,), 2.0), atol=1e-3, rtol=0)  # 4 m off the route's centre
    torch.testing.assert_close(f[2, :, 2], torch.full((16,), 3.0), atol=1e-3, rtol=0)  # 3 m outside the road
    torch.testing.assert_close(f[0, :, 5], torch.full((16,), 38.0 - 2.0).clamp(max=MARGIN_CLAMP), atol=1e-3, rtol=0)
    torch.testing.assert_close(f[:3, :, 3], torch.zeros(3, 16), atol=1e-5, rtol=0)  # aligned with its lane
    # sideways: the box centre moves along y; the heading error is 1 − cos(90°) = 1
    torch.testing.assert_close(f[3, :, 3], torch.ones(16), atol=1e-5, rtol=0)
    assert float(f[3, 0, 2]) == pytest.approx(centre_offset - 2.0, abs=1e-3)


def test_route_progress_measures_the_distance_along_the_route():
    # the route bends: straight along x, then a lane going up along y; off-route lanes do not count
    lanes = [((-10.0, 0.0), (30.0, 0.0), 2.0), ((30.0, 0.0), (30.0, 90.0), 2.0), ((-10.0, -40.0), (90.0, -40.0), 2.0)]
    raw = raw_scene(lanes=lanes, route=[0, 1])
    diagonal = straight_plan(4.0, heading=math.pi / 4)
    diagonal[:, 1] = diagonal[:, 0] = diagonal[:, 0] / math.sqrt(2.0)  # 4 m/s at 45° to the route
    plans = torch.stack([diagonal, straight_plan(2.0), straight_plan(0.0),
                         straight_plan(5.0, heading=math.pi)])  # the last drives backwards, facing back
    plans[3, :, 0] = -plans[3, :, 0]
    names = (*DEFAULT_FEATURES, "route_progress")
    f = plan_interactions(plan_context(raw), plans[None], AGENTS, STATICS, POINTS, features=names)[0]
    assert f.shape == (4, num_features(80, names))
    f = f.reshape(4, 16, len(names))
    progress = f[..., -1]
    t = 0.5 * torch.arange(1, 17)
    torch.testing.assert_close(progress[1], 2.0 * t, atol=1e-3, rtol=0)  # stays on the straight part: all counts
    torch.testing.assert_close(progress[2], torch.zeros(16), atol=1e-5, rtol=0)
    assert bool((progress[3] < 0).all())  # backwards along the route
    # 45° off the route only the part along it counts (the box centre starts ahead of the rear axle, on the route)
    c = pacifica().rear_axle_to_center
    torch.testing.assert_close(progress[0, :4], (4.0 * t[:4] + c) / math.sqrt(2.0) - c, atol=1e-3, rtol=0)
    # the first six features are the same with or without it
    plain = plan_interactions(plan_context(raw), plans[None], AGENTS, STATICS, POINTS)[0].reshape(4, 16, -1)
    torch.testing.assert_close(f[..., :-1], plain)


def test_route_progress_without_a_route_follows_the_heading():
    f = plan_interactions(plan_context(raw_scene()), straight_plan(3.0)[None, None], AGENTS, STATICS, POINTS,
                          features=["route_progress"]).reshape(16)
    torch.testing.assert_close(f, 3.0 * 0.5 * torch.arange(1, 17), atol=1e-4, rtol=0)


def test_box_margins_measure_the_corners():
    ego = pacifica()
    lanes = [((-10.0, 0.0), (90.0, 0.0), 2.0), ((-10.0, 6.0), (90.0, 6.0), 2.0)]
    raw = raw_scene(lanes=lanes, route=[0], red=[1])
    names = ["route_margin", "route_box_margin", "red_light_margin", "red_light_box_margin"]
    # on the route's centerline, straight: the outer corners stand half the width off it, both sides alike
    plans = torch.stack([straight_plan(5.0), straight_plan(5.0, y=1.5)])
    f = plan_interactions(plan_context(raw), plans[None], AGENTS, STATICS, POINTS, features=names)[0]
    f = f.reshape(2, 16, 4)
    torch.testing.assert_close(f[0, :, 1], torch.full((16,), ego.half_width - 2.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(f[0, :, 0], torch.full((16,), -2.0), atol=1e-3, rtol=0)
    # 1.5 m to the left: the centre is still inside the route lane, its left corners are not; towards the red lane
    # (centerline at 6 m) the nearest corner is the half width closer than the centre
    assert float(f[1, 0, 0]) < 0.0 < float(f[1, 0, 1])
    torch.testing.assert_close(f[1, :, 1], torch.full((16,), 1.5 + ego.half_width - 2.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(f[1, :, 2], torch.full((16,), 6.0 - 1.5 - 2.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(f[1, :, 3], torch.full((16,), 6.0 - 1.5 - ego.half_width - 2.0), atol=1e-3, rtol=0)
    # a yawed box sticks out farther than a straight one at the same place
    yawed = plan_interactions(plan_context(raw), straight_plan(0.0, heading=0.3)[None, None], AGENTS, STATICS,
                              POINTS, features=["route_box_margin"])[0, 0]
    assert float(yawed[0]) > ego.half_width - 2.0 + 0.3
    with pytest.raises(ValueError, match="unknown features"):
        plan_interactions(plan_context(raw), plans[None], AGENTS, STATICS, POINTS, features=["speed"])


def test_features_carry_gradients_to_the_plan():
    raw = raw_scene(agents=[(15.0, 0.5, 0.0, 0.0, 0.0, 4.0, 2.0)], lanes=[((-10.0, 0.0), (90.0, 0.0), 2.0)],
                    route=[0])
    plans = straight_plan(5.0, y=1.0)[None, None].clone().requires_grad_(True)
    f = plan_interactions(plan_context(raw), plans, AGENTS, STATICS, POINTS)
    f.sum().backward()
    assert plans.grad is not None and bool(torch.isfinite(plans.grad).all()) and float(plans.grad.abs().sum()) > 0


def test_context_of_real_features_marks_the_route_lanes(synthetic_tiny):
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch

    ds = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", split="train")
    tiny_scene = ds.build_scene(ds.scenarios[0].token, 0)
    fc = FeatureConfig(agent_num=8, static_objects_num=3, lane_num=12, lane_len=20, route_num=6)
    raw = to_torch(build_features_batch([tiny_scene], fc))
    ctx = plan_context(raw)
    assert ctx.shape == (1, context_dim(8, 3, 12, 20))
    lanes = ctx[0, 8 * 7 + 3 * 5:].reshape(12, 20, 6)
    valid = raw["lanes"][0].abs().amax(-1).amax(-1) > 0
    np.testing.assert_array_equal(lanes[:, 0, 3].numpy() > 0, valid.numpy())
    n_route = int((raw["route_lanes"][0].abs().amax(-1).amax(-1) > 0).sum())
    assert int((lanes[:, 0, 5] > 0).sum()) == n_route > 0
    # the valid, red and route flags hold for a whole lane (the lane search masks whole lanes by them)
    torch.testing.assert_close(lanes[:, :, 3:], lanes[:, :1, 3:].expand(-1, 20, -1), rtol=0, atol=0)
