"""How an ego plan meets its scene: clearances to agents and objects, lane margins, per sampled time (issue 18).

The critic's state summary is pooled encoder tokens, and its action features describe the plan alone, so "does this
plan hit the car ahead" must be learnt as an interaction between two embeddings, separately for every state. With a
few thousand states it is not (held-out within-state Spearman 0.2). These parameter-free features state the
interaction directly, from the same raw DiffusionPlanner inputs the teacher reads (ego frame, metres), so a rule such
as "negative clearance scores 0" holds across states and can be learnt from every state at once.

    context = plan_context(raw)                      # [B, CONTEXT_DIM]: what the features need of the scene
    f = plan_interactions(context, plans)            # plans [B, K, T, 3] (x, y, ψ; rear axle) -> [B, K, F]

Context (`plan_context`), per scene: the current state of each neighbour slot (x, y, heading, vx, vy, length, width),
of each static-object slot (x, y, heading, length, width), and per lane point (x, y, half width, valid, red, on route).
The route flag marks the lanes that `route_lanes` repeats (they are the on-route lanes among `lanes`, in its order).

Features, at S = T / `SAMPLE_STRIDE` sampled times t of the plan (every 0.5 s of an 8 s plan), each [B, K, S]:
1. agent clearance: the ego footprint (three discs along its box, nuPlan's Pacifica) against the neighbours' boxes
   forecast at constant velocity to t (as the PDM scorer's observation forecasts them); metres, ≤ 0 in contact;
2. static clearance: the same against the static objects (at rest);
3. drivable margin: distance of the ego box centre to the centerline at the nearest lane point, minus the half lane
   width there; ≤ 0 inside that lane;
4. heading error: 1 − cos(ψ − lane heading) at the nearest lane point (0 without lanes);
5. route margin: feature 3 over on-route lanes only;
6. red-light margin: feature 3 over lanes with a red light (positive when the ego box centre is outside all of them);
7. route progress: the distance the box centre has travelled along the route up to t,
   Σ over the sampled times of the displacement since the previous one projected on the tangent of the nearest
   on-route lane point (the ego's heading without a route); the modified PDM scorer's EP measures the same along the
   route centerline, and among the plans that pass its multipliers it orders them;
8. route box margin: feature 5 of the box corner farthest from the route (> 0: a corner outside the on-route lanes,
   which the scorer's drivable-area check (on-route lanes only) fails);
9. red-light box margin: feature 6 of the box corner nearest the red lanes (≤ 0: a corner inside one, which the
   scorer counts as running the light).
The corners are measured against the lane point nearest the box centre. `DEFAULT_FEATURES` are 1–6 (what a critic
without `interaction_features` in its config reads); `plan_interactions(..., features=names)` gives any of them, in
the order named. Margins are clamped to [−`MARGIN_CLAMP`, `MARGIN_CLAMP`] m (an empty scene gives the clamp), the
route progress to ± `PROGRESS_CLAMP`. The features are differentiable almost everywhere in the plan (min and clamp
pass subgradients), so guidance may read them.
"""
from __future__ import annotations

from typing import Mapping, Sequence, Tuple

import torch
from torch import Tensor

from rapid_planner.dynamics.vehicle import pacifica
from rapid_planner.geometry.boxes import points_to_boxes_distance, sqrt_zero_safe

AGENT_FIELDS = 7  # x, y, heading, vx, vy, length, width of a neighbour's current state
STATIC_FIELDS = 5  # x, y, heading, length, width of a static object
LANE_POINT_FIELDS = 6  # x, y, half width, valid, red, on route of a lane point
INTERACTION_FEATURES = ("agent_clearance", "static_clearance", "drivable_margin", "heading_error", "route_margin",
                        "red_light_margin", "route_progress", "route_box_margin", "red_light_box_margin")  # 1–9 below
DEFAULT_FEATURES = INTERACTION_FEATURES[:6]  # what a critic reads unless its config names others
FEATURES_PER_TIME = len(DEFAULT_FEATURES)
SAMPLE_STRIDE = 5  # plan poses between sampled times (0.5 s at 10 Hz)
LANE_TIME_STRIDE = 2  # the lane features are measured at every 2nd sampled time (1 s) and held for the next
MARGIN_CLAMP = 10.0  # [m] features 1–6 are clamped to ± this
PROGRESS_CLAMP = 200.0  # [m] route progress is clamped to ± this
DISCS = 3  # discs covering the ego box
RED_INDEX = 10  # lane feature column of the red one-hot (green, yellow, red, unknown from column 8)


def context_dim(agents: int, statics: int, lanes: int, lane_len: int) -> int:
    """Width of `plan_context` for these slot counts."""
    return agents * AGENT_FIELDS + statics * STATIC_FIELDS + lanes * lane_len * LANE_POINT_FIELDS


def num_features(future_len: int, features: Sequence[str] = DEFAULT_FEATURES) -> int:
    """F of `plan_interactions` for plans of `future_len` poses."""
    return len(features) * (future_len // SAMPLE_STRIDE)


def _heading(cos: Tensor, sin: Tensor) -> Tensor:
    return torch.atan2(sin, cos)


def plan_context(raw: Mapping[str, Tensor]) -> Tensor:
    """The scene context [B, context_dim] of raw (unnormalised) DiffusionPlanner inputs (module docstring)."""
    agents = raw["neighbor_agents_past"][:, :, -1]  # [B, N, 11] current frame
    a = torch.stack([agents[..., 0], agents[..., 1], _heading(agents[..., 2], agents[..., 3]), agents[..., 4],
                     agents[..., 5], agents[..., 7], agents[..., 6]], -1)
    st = raw["static_objects"]  # [B, S, 10]
    s = torch.stack([st[..., 0], st[..., 1], _heading(st[..., 2], st[..., 3]), st[..., 5], st[..., 4]], -1)
    lanes = raw["lanes"]  # [B, L, P, 12]
    route = raw["route_lanes"]  # [B, R, P, 12]
    valid = lanes.abs().amax(-1).amax(-1) > 0  # [B, L] a padded slot is all zeros
    route_valid = route.abs().amax(-1).amax(-1) > 0
    same = ((route[:, :, None, 0, :2] == lanes[:, None, :, 0, :2]).all(-1)
            & (route[:, :, None, -1, :2] == lanes[:, None, :, -1, :2]).all(-1) & route_valid[:, :, None])
    on_route = same.any(1) & valid  # [B, L]
    half_width = 0.5 * (lanes[..., 4:6].norm(dim=-1) + lanes[..., 6:8].norm(dim=-1))
    points = lanes.shape[2]
    flag = lambda m: m[:, :, None].to(lanes.dtype).expand(-1, -1, points)  # noqa: E731
    red = lanes[:, :, 0, RED_INDEX] > 0.5  # [B, L] one light per lane (the feature builders write it at every point)
    lp = torch.stack([lanes[..., 0], lanes[..., 1], half_width, flag(valid), flag(red & valid), flag(on_route)], -1)
    return torch.cat([a.flatten(1), s.flatten(1), lp.flatten(1)], -1)


def split_context(context: Tensor, agents: int, statics: int, lane_len: int):
    """(agents [B, N, 7], statics [B, S, 5], lane points [B, L, P, 6]) of a context [B, context_dim]."""
    na, ns = agents * AGENT_FIELDS, statics * STATIC_FIELDS
    b = context.shape[0]
    lanes = context[:, na + ns:]
    return (context[:, :na].reshape(b, agents, AGENT_FIELDS), context[:, na:na + ns].reshape(b, statics, STATIC_FIELDS),
            lanes.reshape(b, -1, lane_len, LANE_POINT_FIELDS))


def _clearances(centres: Tensor, boxes: Tensor, radius: float, groups: Tuple[int, ...]) -> Tensor:
    """min over the boxes of each group and over the discs of (disc centre to box distance − radius): centres
    [B, K, S, D, 2], boxes [B, S, N, 5] (x, y, heading, length, width; length 0 = empty), N = sum(groups) ->
    [B, K, S, len(groups)] (at least `MARGIN_CLAMP` for a group without boxes, which the features clamp to it)."""
    b, k, s, n_discs = centres.shape[:4]
    points = centres.permute(0, 2, 1, 3, 4).reshape(b * s, k * n_discs, 2)  # every disc of a time against its boxes
    d = points_to_boxes_distance(points, boxes.reshape(b * s, -1, 5), squared=True).view(b, s, k, n_discs, -1)
    d = sqrt_zero_safe(d.amin(3))  # the nearest disc (the square root is monotone)
    d = torch.where(boxes[:, :, None, :, 3] > 0, d - radius, d.new_full((), 2.0 * MARGIN_CLAMP))  # [B, S, K, N]
    mins = [x.amin(-1) if x.shape[-1] else d.new_full(d.shape[:3], MARGIN_CLAMP)
            for x in torch.split(d, list(groups), dim=-1)]
    return torch.stack(mins, -1).transpose(1, 2)


def plan_interactions(context: Tensor, plans: Tensor, agents: int = 32, statics: int = 5, lane_len: int = 20,
                      features: Sequence[str] = DEFAULT_FEATURES) -> Tensor:
    """Features [B, K, S·len(features)] (time-major) of plans [B, K, T, 3] (ego frame, rear axle, m / rad) in their
    scenes' contexts [B, Dc]: the named `INTERACTION_FEATURES` at each sampled time."""
    unknown = [f for f in features if f not in INTERACTION_FEATURES]
    if unknown or not features:
        raise ValueError(f"plan_interactions: unknown features {unknown} (known: {list(INTERACTION_FEATURES)})")
    b, k, t = plans.shape[:3]
    idx = torch.arange(SAMPLE_STRIDE - 1, t, SAMPLE_STRIDE, device=plans.device)
    times = (idx.to(plans.dtype) + 1.0) * 0.1  # [S] seconds after now
    p = plans[:, :, idx]  # [B, K, S, 3]
    cos, sin = torch.cos(p[..., 2]), torch.sin(p[..., 2])
    heading_vec = torch.stack([cos, sin], -1)  # [B, K, S, 2]
    ego = pacifica()
    offsets = torch.linspace(-ego.length / 3.0, ego.length / 3.0, DISCS, dtype=plans.dtype, device=plans.device)
    radius = float((torch.tensor(ego.length / (2.0 * DISCS)) ** 2 + ego.half_width ** 2).sqrt())
    centre = p[..., :2] + ego.rear_axle_to_center * heading_vec  # [B, K, S, 2] box centre
    discs = centre[..., None, :] + offsets[:, None] * heading_vec[..., None, :]  # [B, K, S, D, 2]
    ag, st, lanes = split_context(context.to(plans.dtype), agents, statics, lane_len)
    n_t = len(idx)
    moved = ag[:, None, :, :2] + times[None, :, None, None] * ag[:, None, :, 3:5]  # [B, S, N, 2]
    agent_boxes = torch.cat([moved, ag[:, None, :, 2:3].expand(-1, n_t, -1, -1),
                             ag[:, None, :, 5:7].expand(-1, n_t, -1, -1)], -1)
    boxes = torch.cat([agent_boxes, st[:, None].expand(-1, n_t, -1, -1)], 2)  # agents forecast, objects at rest
    clear = _clearances(discs, boxes, radius, (ag.shape[1], st.shape[1]))
    lane_t = slice(LANE_TIME_STRIDE - 1, None, LANE_TIME_STRIDE)  # the lane features at every LANE_TIME_STRIDE-th time
    named = {name: x.repeat_interleave(LANE_TIME_STRIDE, 2)[:, :, :n_t]
             for name, x in _lane_features(centre[:, :, lane_t], heading_vec[:, :, lane_t], lanes,
                                           boxes=any("box" in f for f in features)).items()}
    named.update(agent_clearance=clear[..., 0], static_clearance=clear[..., 1])
    if "route_progress" in features:
        start = torch.tensor([ego.rear_axle_to_center, 0.0], dtype=plans.dtype, device=plans.device)  # centre now
        prev = torch.cat([start.expand(b, k, 1, 2), centre[:, :, :-1]], 2)
        along = ((centre - prev) * named["route_tangent"]).sum(-1).cumsum(-1)  # [B, K, S]
        named["route_progress"] = along.clamp(-PROGRESS_CLAMP, PROGRESS_CLAMP)
    out = torch.stack([named[f] if f == "route_progress" else named[f].clamp(-MARGIN_CLAMP, MARGIN_CLAMP)
                       for f in features], -1)
    return out.flatten(2)  # [B, K, S·F] time-major


def _lane_features(centre: Tensor, heading_vec: Tensor, lanes: Tensor, boxes: bool = True):
    """The lane features (each [B, K, S]) of box centres [B, K, S, 2] with headings [B, K, S, 2] against lane points
    [B, L, P, 6], by name (module docstring), and "route_tangent" [B, K, S, 2]: the unit tangent of the nearest
    on-route lane point (the box heading where the scene has no route).

    The nearest lane point of each subset (every lane, on-route, red light; a subset holds whole lanes, by the flags
    of a lane's first point, which `plan_context` writes at every point) is found with one batched matrix product
    for all three (|p|² − 2 q·p: |q|² is the same for every point), its minimum over each lane's points, the nearest
    lane of each subset, then the nearest point within that lane; its distance to the centerline is then measured
    along the point's tangent: sqrt(lateral² + max(|longitudinal| − half the point spacing, 0)²), the distance to the
    piece of centerline the point stands for. The box margins
    measure the four corners of the ego box the same way against the centre's nearest point (their lateral offsets,
    with the centre's distance past the piece); `boxes=False` leaves them out (and their cost)."""
    b, k, s = centre.shape[:3]
    n_lanes, n_points = lanes.shape[1], lanes.shape[2]
    pts = lanes[..., :2]
    nxt = torch.cat([pts[:, :, 1:] - pts[:, :, :-1], pts[:, :, -1:] - pts[:, :, -2:-1]], 2)  # forward differences
    spacing = nxt.norm(dim=-1).clamp_min(1e-6)
    half = 0.5 * torch.cat([spacing[:, :, :1], 0.5 * (spacing[:, :, 1:] + spacing[:, :, :-1])], 2)
    valid = lanes[..., 0, 3] > 0  # [B, L] the subsets are per lane: a lane's flags are those of its first point
    # per point, point-major (index = point · L + lane, so that the search over a lane's points reduces a
    # non-innermost axis): x, y, tangent x, y, half spacing, half width
    per_point = torch.cat([pts, nxt / spacing[..., None], half[..., None], lanes[..., 2:3]], -1)
    per_point = per_point.transpose(1, 2).reshape(b, n_points * n_lanes, 6)
    subsets = torch.stack([valid, (lanes[..., 0, 5] > 0.5) & valid, (lanes[..., 0, 4] > 0.5) & valid], 1)  # [B, 3, L]
    # the nearest point of each subset: argmin |q − p|² = argmin |p|² − 2 q·p (|q|² is the same for every point), one
    # batched product for all three subsets; the lane holding the nearest point first (the subsets mask whole lanes),
    # then the point within it
    p = per_point[..., :2]
    d2 = torch.baddbmm((p * p).sum(-1)[:, None], centre.reshape(b, k * s, 2), p.transpose(1, 2), alpha=-2.0)
    d2 = d2.view(b, k * s, n_points, n_lanes)
    per_lane = torch.where(subsets[:, :, None], d2.amin(2)[:, None], d2.new_full((), float("inf")))  # [B, 3, KS, L]
    lane = per_lane.argmin(-1)  # [B, 3, KS]
    point = d2[:, None].expand(-1, 3, -1, -1, -1).gather(4, lane[..., None, None].expand(-1, -1, -1, n_points, 1))
    index = (point[..., 0].argmin(-1) * n_lanes + lane).view(b, 3 * k * s)
    near = per_point.gather(1, index[..., None].expand(-1, -1, 6)).view(b * 3, k * s, 6)  # [3B, KS, 6]
    q = centre.reshape(b, 1, k * s, 2).expand(-1, 3, -1, -1).reshape(b * 3, k * s, 2)  # the scenes, once per subset
    rel = q - near[..., :2]
    t = near[..., 2:4]

    lon = (rel * t).sum(-1)
    beyond = (lon.abs() - near[..., 4]).clamp_min(0.0)  # past the piece of centerline the point stands for

    def centerline_distance(r: Tensor) -> Tensor:  # [3B, KS, ...] offsets r [..., 2] from the nearest points
        tt = t.reshape(*t.shape[:2], *([1] * (r.dim() - 3)), 2)
        lat = r[..., 0] * tt[..., 1] - r[..., 1] * tt[..., 0]
        shape = lat.shape[:2] + (1,) * (lat.dim() - 2)
        return torch.sqrt(lat * lat + beyond.reshape(shape) ** 2 + 1e-12) - near[..., 5].reshape(shape)

    has = subsets.any(-1).view(b * 3, 1)
    clamp = lambda x: torch.where(has, x, torch.full_like(x, MARGIN_CLAMP)).view(b, 3, k, s)  # noqa: E731
    d = clamp(centerline_distance(rel))
    out = {"drivable_margin": d[:, 0], "route_margin": d[:, 1], "red_light_margin": d[:, 2]}
    if boxes:  # the box corners, against the same nearest point as the centre: half length / width along the heading
        ego = pacifica()
        h = heading_vec.reshape(b, 1, k * s, 2).expand(-1, 3, -1, -1).reshape(b * 3, k * s, 2)
        n = torch.stack([-h[..., 1], h[..., 0]], -1)
        signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], dtype=q.dtype, device=q.device)
        corners = (signs[:, 0, None] * 0.5 * ego.length * h[:, :, None] + signs[:, 1, None] * ego.half_width
                   * n[:, :, None])  # [3B, KS, 4, 2] corner offsets from the centre
        box = centerline_distance(rel[:, :, None] + corners)  # [3B, KS, 4]
        out.update(route_box_margin=clamp(box.amax(-1))[:, 1], red_light_box_margin=clamp(box.amin(-1))[:, 2])
    cos_err = (heading_vec * t.view(b, 3, k, s, 2)[:, 0]).sum(-1)
    heading_err = torch.where(valid.any(-1)[:, None, None], 1.0 - cos_err, torch.zeros_like(cos_err))
    has_route = subsets[:, 1].any(-1)[:, None, None, None]
    route_tangent = torch.where(has_route, t.view(b, 3, k, s, 2)[:, 1], heading_vec)
    out.update(heading_error=heading_err, route_tangent=route_tangent)
    return out


__all__ = ["plan_context", "plan_interactions", "split_context", "context_dim", "num_features", "SAMPLE_STRIDE",
           "FEATURES_PER_TIME", "PROGRESS_CLAMP", "INTERACTION_FEATURES", "DEFAULT_FEATURES"]
