"""The (modified) PDM scorer, batched over K candidate trajectories of one scene, in torch.

Each candidate is tracked by the LQR + kinematic-bicycle simulator for `horizon_steps` (4 s at 0.1 s), then scored:

    S = NC · DA · DD · [SPD] · [LANE] × Σ_i w_i·m_i / Σ_i w_i,   m ∈ {EP, TTC, C, LF, PROX}

(Diffusion-ES: weights 2 / 5 / 5 / 1 / 5, SPD on; plain PDM: 5 / 5 / 2 / 0 / 0, no SPD — see `config.py`).
No per-candidate Python loop: ego boxes are corner tensors, object overlaps are a broad phase on centre distances
followed by separating-axis tests on the surviving (candidate, step, polygon) triples, and the "first contact per
object decides" rule of PDM is a scatter-min over (candidate, object).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Dict, Optional, Tuple

import torch

from rapid_planner.data.scene import Scene
from rapid_planner.dynamics.tracking import ego_state_from_scene, track_trajectories
from rapid_planner.dynamics.vehicle import EGO_STATE_DIM, VehicleParameters
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.geometry.boxes import (
    FRONT_LEFT, FRONT_RIGHT, box_corners, box_distance, boxes_overlap, segment_overlaps_box)
from rapid_planner.geometry.polylines import distance_to_polyline, project_on_polyline
from rapid_planner.scoring.comfort import comfort_within_bounds
from rapid_planner.scoring.config import ScorerConfig
from rapid_planner.scoring.observation import Observation, build_observation

AHEAD_ANGLE = math.radians(30.0)  # devkit `is_agent_ahead` tolerance
BEHIND_ANGLE = math.radians(150.0)  # devkit `is_agent_behind` tolerance


@dataclass
class ScoreResult:
    """Per-candidate scores [K] (and the simulated states); every sub-score is in [0, 1] except raw progress."""

    total: torch.Tensor  # final score
    multiplicative: torch.Tensor  # product of the multiplicative terms
    no_collision: torch.Tensor  # NC: 0 (agent) / 0.5 (static object) for an at-fault collision, else 1
    drivable_area: torch.Tensor  # DA
    driving_direction: torch.Tensor  # DD: 1 / 0.5 / 0
    speed_limit: torch.Tensor  # SPD (1 when the term is off)
    centerline: torch.Tensor  # [LANE] (1 when the term is off)
    progress: torch.Tensor  # EP, normalised over candidates
    progress_raw: torch.Tensor  # [m] progress along the centerline
    ttc: torch.Tensor  # time-to-collision within bound
    comfort: torch.Tensor  # all comfort bounds met
    lane_following: torch.Tensor  # LF
    proximity: torch.Tensor  # PROX
    collision_step: torch.Tensor  # first at-fault collision step (horizon + 1 when none)
    ttc_step: torch.Tensor  # first TTC violation step (horizon + 1 when none)
    states: torch.Tensor  # [K, T, 11] simulated states (global frame)

    def as_dict(self) -> Dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def select(self, index) -> "ScoreResult":
        """The result restricted to candidates `index`."""
        return ScoreResult(**{k: v[index] for k, v in self.as_dict().items()})


def simulate_candidates(scene: Scene, candidates: torch.Tensor, config: ScorerConfig = ScorerConfig(),
                        ego_state: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Track rear-axle candidates [K, H, 3] (first pose at t = dt) for `horizon_steps`: states [K, horizon + 1, 11]."""
    cand = torch.as_tensor(candidates)
    if cand.ndim != 3 or cand.shape[-1] != 3:
        raise ValueError(f"candidates must be [K, H, 3] poses, got {tuple(cand.shape)}")
    if cand.shape[1] < config.horizon_steps:
        raise ValueError(f"candidates have {cand.shape[1]} poses, the scorer needs {config.horizon_steps}")
    state = ego_state if ego_state is not None else ego_state_from_scene(scene, device=cand.device)
    reference = cand if config.track_full_reference else cand[:, :config.horizon_steps]
    return track_trajectories(state, reference, config.dt, horizon=config.horizon_steps)


def score(scene: Scene, candidates, config: Optional[ScorerConfig] = None,
          observation: Optional[Observation] = None, ego_state: Optional[torch.Tensor] = None,
          vehicle: VehicleParameters = VehicleParameters(), progress_reference: Optional[int] = None) -> ScoreResult:
    """Score K candidates of `scene`.

    :param candidates: [K, H, 3] ego rear-axle poses (x, y, heading; global frame; 0.1 s apart, the first at 0.1 s),
        H ≥ horizon_steps; or already-simulated states [K, T, 11] (`EgoStateIndex` layout, index 0 = now).
    :param observation: a prebuilt `build_observation(scene, config)` (reuse it when scoring a scene repeatedly).
    :param progress_reference: None: progress is normalised over all K (PDM's rule); an index r: each candidate's
        progress is normalised against itself and candidate r alone (max(own, r's) weighted progress), so every
        candidate scores as if it were scored in a pair with r (the replay buffer's progress reference).
    """
    config = config or ScorerConfig()
    cand = torch.as_tensor(candidates)
    if not torch.isfinite(cand).all():
        raise ValueError(f"scene {scene.token!r}: candidates contain non-finite values")
    if cand.ndim == 3 and cand.shape[-1] == EGO_STATE_DIM:
        states = cand.to(torch.float64)
    else:
        states = simulate_candidates(scene, cand, config, ego_state)
    obs = observation if observation is not None else build_observation(scene, config, states.device, vehicle)
    return score_states(states, obs, config, vehicle, progress_reference)


def _drivable_area(non_drivable: torch.Tensor, all_offroad: str) -> torch.Tensor:
    """DA [K] from the per-step non-drivable flags [K, T]: 0 for a candidate with a corner off the drivable area at
    some step, else 1. When every candidate leaves (`ScorerConfig.all_offroad`): "compliant" DA = 1 for all
    (Diffusion-ES); "zero" DA = 0 for all (PDM); "latest" DA = the steps a candidate stays on / the most any stays
    on (1 for all when every one starts off)."""
    off_road = non_drivable.any(-1)
    drivable_area = (~off_road).to(torch.float64)
    if not bool(off_road.all()) or all_offroad == "zero":
        return drivable_area
    if all_offroad == "compliant":
        return torch.ones_like(drivable_area)
    t_num = non_drivable.shape[-1]
    steps = torch.arange(t_num, device=non_drivable.device)
    first_off = torch.where(non_drivable, steps, t_num).amin(-1).to(torch.float64)  # [K] steps on before leaving
    latest = first_off.max()
    return torch.ones_like(drivable_area) if latest <= 0 else first_off / latest


def score_states(states: torch.Tensor, obs: Observation, config: ScorerConfig,
                 vehicle: VehicleParameters = VehicleParameters(),
                 progress_reference: Optional[int] = None) -> ScoreResult:
    """Score simulated states [K, T, 11] against a prebuilt observation (`progress_reference`: see `score`)."""
    dev = obs.device
    states = states.to(dev, torch.float64)
    k_num, t_num = states.shape[:2]
    origin = torch.as_tensor(obs.origin, dtype=torch.float64, device=dev)
    xy = states[..., :2] - origin
    heading = states[..., S.HEADING]
    speed = torch.hypot(states[..., S.VELOCITY_X], states[..., S.VELOCITY_Y])
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    center = xy + vehicle.rear_axle_to_center * direction
    ego_box = box_corners(center, heading, vehicle.length, vehicle.width)  # [K, T, 4, 2]
    shrink = config.area_shrink
    area_box = box_corners(center, heading, vehicle.length - shrink, vehicle.width - shrink)
    none_step = torch.full((k_num,), t_num, dtype=torch.long, device=dev)

    # --- ego areas: multiple lanes, non-drivable, oncoming ------------------------------------------------------
    inside = obs.drivable.contains(torch.cat([area_box, center[..., None, :]], -2))  # [K, T, 5, D]
    corners_in = inside[..., :4, :]
    per_polygon = corners_in.sum(-2)  # [K, T, D]
    multiple_lanes = ((per_polygon > 0).sum(-1) > 1) & ~(per_polygon == 4).any(-1)
    non_drivable = corners_in.any(-1).sum(-1) < 4
    oncoming = ~(inside[..., 4, :] & obs.drivable_on_route).any(-1)
    risky_area = multiple_lanes | non_drivable

    # --- NC: at-fault collisions ----------------------------------------------------------------------------------
    no_collision = torch.ones(k_num, dtype=torch.float64, device=dev)
    collision_step = none_step.clone()
    steps = torch.arange(t_num, device=dev)
    ego_radius = 0.5 * math.hypot(vehicle.length, vehicle.width)
    k_i, t_i, m_i = _broad_phase(center, obs, obs.sample_index(steps)[None].expand(k_num, -1), ego_radius)
    if len(k_i):
        s_i = obs.sample_index(t_i)
        hit = boxes_overlap(ego_box[k_i, t_i], obs.poly_corners[s_i, m_i])
        k_i, t_i, m_i, s_i = k_i[hit], t_i[hit], m_i[hit], s_i[hit]
        obj = obs.poly_object[m_i]
        first = _first_contact(k_i, obj, t_i, k_num, len(obs.object_ids), t_num)
        decisive = t_i == first
        k_i, t_i, m_i, s_i, obj = k_i[decisive], t_i[decisive], m_i[decisive], s_i[decisive], obj[decisive]
        ego_stopped = speed[k_i, t_i] <= config.stopped_speed_threshold
        track_stopped = obs.object_is_stopped[obj]
        angle = _relative_angle(xy[k_i, t_i], heading[k_i, t_i], obs.poly_centers[s_i, m_i])
        behind = angle > BEHIND_ANGLE
        front = segment_overlaps_box(ego_box[k_i, t_i, FRONT_LEFT], ego_box[k_i, t_i, FRONT_RIGHT],
                                     obs.poly_corners[s_i, m_i])
        at_fault = ~ego_stopped & (track_stopped | (~behind & (front | risky_area[k_i, t_i])))
        value = torch.where(obs.object_is_agent[obj], 0.0, 0.5).to(torch.float64)
        no_collision.scatter_reduce_(0, k_i[at_fault], value[at_fault], reduce="amin")
        collision_step.scatter_reduce_(0, k_i[at_fault], t_i[at_fault], reduce="amin")
    if config.red_light_blocks and len(obs.red_light_ids):
        red = obs.red_lights.contains(torch.cat([ego_box, center[..., None, :]], -2)).any(-2)  # [K, T, R]
        red = (red & ~obs.red_light_collided).any(-1)  # [K, T]
        ran = red.any(-1)
        no_collision = torch.where(ran, torch.clamp(no_collision, max=config.red_light_score), no_collision)
        first_red = torch.where(red, steps, t_num).amin(-1)
        collision_step = torch.minimum(collision_step, first_red)

    # --- TTC ----------------------------------------------------------------------------------------------------
    ttc = torch.ones(k_num, dtype=torch.float64, device=dev)
    ttc_step = none_step.clone()
    offsets = torch.as_tensor(config.ttc_offsets, dtype=torch.long, device=dev)
    if len(offsets) and len(obs.object_ids):
        proj_speed = torch.full_like(speed, config.ttc_fixed_speed) if config.ttc_fixed_speed is not None else \
            torch.clamp(speed, min=config.ttc_min_speed)
        shift = (direction * proj_speed[..., None])[:, :, None] * (offsets.to(torch.float64) * config.dt)[:, None]
        proj_center = center[:, :, None] + shift  # [K, T, O, 2]
        n_off = len(offsets)
        target_step = steps[:, None] + offsets[None]  # [T, O]
        k_i, f_i, m_i = _broad_phase(proj_center.reshape(k_num, t_num * n_off, 2), obs,
                                     obs.sample_index(target_step.reshape(-1))[None].expand(k_num, -1), ego_radius)
        if len(k_i):
            t_i, o_i = f_i // n_off, f_i % n_off
            s_i = obs.sample_index(target_step[t_i, o_i])
            boxes = ego_box[k_i, t_i] + shift[k_i, t_i, o_i][:, None, :]
            hit = boxes_overlap(boxes, obs.poly_corners[s_i, m_i])
            if config.ttc_skip_stopped_speed is not None:
                hit &= speed[k_i, t_i] >= config.ttc_skip_stopped_speed
            k_i, t_i, f_i, m_i, s_i = k_i[hit], t_i[hit], f_i[hit], m_i[hit], s_i[hit]
            obj = obs.poly_object[m_i]
            first = _first_contact(k_i, obj, f_i, k_num, len(obs.object_ids), t_num * n_off)
            decisive = f_i == first
            k_i, t_i, m_i, s_i = k_i[decisive], t_i[decisive], m_i[decisive], s_i[decisive]
            angle = _relative_angle(xy[k_i, t_i], heading[k_i, t_i], obs.poly_centers[s_i, m_i])
            in_intersection = obs.intersections.contains(xy[k_i, t_i]).any(-1)
            violation = (angle < AHEAD_ANGLE) | ((risky_area[k_i, t_i] | in_intersection) & (angle <= BEHIND_ANGLE))
            ttc[k_i[violation]] = 0.0
            ttc_step.scatter_reduce_(0, k_i[violation], t_i[violation], reduce="amin")

    # --- DA, DD, SPD --------------------------------------------------------------------------------------------
    drivable_area = _drivable_area(non_drivable, config.all_offroad)
    displacement = torch.zeros(k_num, t_num, dtype=torch.float64, device=dev)
    displacement[:, 1:] = (center[:, 1:] - center[:, :-1]).norm(dim=-1)
    displacement = torch.where(oncoming, displacement, torch.zeros_like(displacement))
    segment = torch.cumsum((~oncoming).long(), -1)
    oncoming_progress = torch.zeros(k_num, t_num + 1, dtype=torch.float64, device=dev).scatter_add_(
        1, segment, displacement).amax(-1)
    driving_direction = torch.where(
        oncoming_progress < config.driving_direction_compliance_threshold, 1.0,
        torch.where(oncoming_progress < config.driving_direction_violation_threshold, 0.5, 0.0)).to(torch.float64)
    speed_limit = torch.ones(k_num, dtype=torch.float64, device=dev)
    if config.speed_limit_multiplier and obs.speed_limit is not None:
        over = torch.clamp(speed - obs.speed_limit, min=0.0).sum(-1) * config.dt
        duration = (t_num - 1) * config.dt
        speed_limit = torch.clamp(1.0 - over / (config.max_overspeed_value_threshold * duration), min=0.0)

    # --- progress, centerline ------------------------------------------------------------------------------------
    path = obs.nearby_centerline if config.progress_on_nearby_centerline else obs.centerline
    if path is not None and len(path) >= 2:
        ends = project_on_polyline(torch.stack([center[:, 0], center[:, -1]], 1), path)
        progress_raw = ends[:, 1] - ends[:, 0]
    else:
        progress_raw = torch.zeros(k_num, dtype=torch.float64, device=dev)
    if config.progress_clip_negative:
        progress_raw = torch.clamp(progress_raw, min=0.0)
    centerline = torch.ones(k_num, dtype=torch.float64, device=dev)
    if config.centerline_multiplier and obs.nearby_centerline is not None:
        mean_dist = distance_to_polyline(center, obs.nearby_centerline).mean(-1)
        cap = config.max_lane_deviation
        centerline = (cap - torch.clamp(mean_dist, 0.0, cap)) / cap

    # --- comfort, lane following, proximity ----------------------------------------------------------------------
    comfort = comfort_within_bounds(states, config.comfort, config.dt, vehicle).all(-1).to(torch.float64)
    lane_following = _lane_following(xy, heading, obs, config)
    proximity = torch.ones(k_num, dtype=torch.float64, device=dev)
    if obs.lead_object is not None:
        prox_steps = torch.as_tensor([s for s in config.proximity_steps if s < t_num], dtype=torch.long, device=dev)
        lead_poly = int(torch.nonzero((obs.poly_object == obs.lead_object) & obs.poly_is_nominal)[0, 0])
        lead_boxes = obs.poly_corners[obs.sample_index(prox_steps), lead_poly]  # [P, 4, 2]
        gap = box_distance(ego_box[:, prox_steps], lead_boxes[None].expand(k_num, -1, -1, -1)).amin(-1)
        proximity = torch.clamp(gap / config.min_distance_to_lead, 0.0, 1.0)

    # --- aggregate ------------------------------------------------------------------------------------------------
    multiplicative = no_collision * drivable_area * driving_direction * speed_limit * centerline
    progress, total = aggregate(multiplicative, progress_raw, ttc, comfort, lane_following, proximity, config,
                                progress_reference)
    return ScoreResult(
        total=total, multiplicative=multiplicative, no_collision=no_collision,
        drivable_area=drivable_area, driving_direction=driving_direction, speed_limit=speed_limit,
        centerline=centerline, progress=progress, progress_raw=progress_raw, ttc=ttc, comfort=comfort,
        lane_following=lane_following, proximity=proximity, collision_step=collision_step, ttc_step=ttc_step,
        states=states)


def aggregate(multiplicative: torch.Tensor, progress_raw: torch.Tensor, ttc: torch.Tensor, comfort: torch.Tensor,
              lane_following: torch.Tensor, proximity: torch.Tensor, config: ScorerConfig,
              progress_reference: Optional[int] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """(EP, total) of candidate sets from their sub-scores, each [..., K] (the last axis is one set):
    EP = weighted progress / the best one, total = multiplicative × Σ w_i·m_i / Σ w_i (module docstring).

    `progress_reference` as in `score`: None normalises progress over each set (PDM's rule), an index r each
    candidate against itself and candidate r."""
    weighted_progress = progress_raw * multiplicative
    if progress_reference is None:
        best = weighted_progress.amax(-1, keepdim=True).expand_as(weighted_progress)
    else:
        best = torch.maximum(weighted_progress, weighted_progress[..., int(progress_reference), None])
    progress = torch.where(best > config.progress_distance_threshold, weighted_progress / best.clamp(min=1e-12),
                           (multiplicative != 0).to(weighted_progress.dtype))
    weights = torch.tensor([config.weight_progress, config.weight_ttc, config.weight_comfort,
                            config.weight_lane_following, config.weight_proximity], dtype=weighted_progress.dtype,
                           device=weighted_progress.device)
    terms = torch.stack([progress, ttc, comfort, lane_following, proximity], -1)
    return progress, multiplicative * (terms * weights).sum(-1) / weights.sum()


def _broad_phase(centers: torch.Tensor, obs: Observation, samples: torch.Tensor, ego_radius: float):
    """(candidate, slot, polygon) triples whose centres are closer than the sum of their radii.

    Two stages: whole-trajectory bounding boxes first ([K, M] pairs), then per slot only for the surviving pairs.
    :param centers: [K, F, 2] ego box centres per slot; :param samples: [K, F] forecast sample of each slot (the same
        for every candidate).
    """
    k_num, f_num = centers.shape[:2]
    m_num = obs.poly_corners.shape[1]
    empty = torch.zeros(0, dtype=torch.long, device=centers.device)
    if m_num == 0 or f_num == 0:
        return empty, empty, empty
    alive = ~obs.object_collided[obs.poly_object]  # [M]
    poly_c = obs.poly_centers[samples[0]]  # [F, M, 2]
    reach = ego_radius + obs.poly_radius  # [M]
    ego_lo, ego_hi = centers.amin(1), centers.amax(1)  # [K, 2]
    obj_lo, obj_hi = poly_c.amin(0) - reach[:, None], poly_c.amax(0) + reach[:, None]  # [M, 2]
    near = ((ego_lo[:, None] <= obj_hi[None]) & (ego_hi[:, None] >= obj_lo[None])).all(-1) & alive  # [K, M]
    k_p, m_p = torch.nonzero(near, as_tuple=True)
    if len(k_p) == 0:
        return empty, empty, empty
    diff = centers[k_p] - poly_c[:, m_p].transpose(0, 1)  # [Q, F, 2]
    close = (diff * diff).sum(-1) <= (reach[m_p] ** 2 + 1e-6)[:, None]
    q_i, f_i = torch.nonzero(close, as_tuple=True)
    return k_p[q_i], f_i, m_p[q_i]


def _first_contact(k_i, obj, key, k_num: int, o_num: int, none_key: int) -> torch.Tensor:
    """For each hit, the smallest `key` (time order) among hits of the same (candidate, object)."""
    flat = k_i * o_num + obj
    first = torch.full((k_num * o_num,), none_key, dtype=torch.long, device=k_i.device)
    first.scatter_reduce_(0, flat, key, reduce="amin")
    return first[flat]


def _relative_angle(rear_axle: torch.Tensor, heading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Angle between the ego heading and the direction to `target` (devkit `get_agent_relative_angle`)."""
    vec = target - rear_axle
    norm = vec.norm(dim=-1).clamp_min(1e-12)
    cos = (vec[..., 0] * torch.cos(heading) + vec[..., 1] * torch.sin(heading)) / norm
    return torch.arccos(cos.clamp(-1.0, 1.0))


def _lane_following(xy: torch.Tensor, heading: torch.Tensor, obs: Observation, config: ScorerConfig) -> torch.Tensor:
    """LF = max over on-route lanes of mean_t (clip(10 − d, 0, 10)/10 + (1 + cos Δψ)/2) / 2 (subsampled steps)."""
    k_num = xy.shape[0]
    if obs.route_lane_points.shape[0] == 0:
        return torch.zeros(k_num, dtype=torch.float64, device=xy.device)
    sub = max(int(config.lane_following_subsample), 1)
    pts, head = xy[:, ::sub], heading[:, ::sub]  # [K, T', 2]
    lanes = obs.route_lane_points  # [L, P, 2]
    diff = pts[:, :, None, None, :] - lanes[None, None]
    d2 = (diff * diff).sum(-1)  # [K, T', L, P]
    d2 = torch.where(obs.route_lane_valid[None, None], d2, torch.full_like(d2, float("inf")))
    d2min, closest = d2.min(-1)  # [K, T', L]
    dmin = d2min.sqrt()
    lane_heading = obs.route_lane_heading[None, None].expand(k_num, pts.shape[1], -1, -1).gather(
        -1, closest[..., None])[..., 0]
    cap = config.max_lane_deviation
    position = torch.clamp(cap - dmin, 0.0, cap) / cap
    agreement = (1.0 + torch.cos(lane_heading - head[..., None])) / 2.0
    return ((position + agreement) / 2.0).mean(1).amax(-1)
