"""Can the plan-interaction features rank like the modified PDM scorer? (issue 18, stop 34)

On the diagnose's own sets (`rapid diagnose critic`: 48 held-out val scenes, the deployed K = 32 plus the expert, a
teacher plan and their structured perturbations), this ranks each set by parameter-free rules over the features the
critic reads (`features/plan_interactions.py`) and prints the median within-scene Spearman with the PDM score, as
the diagnose computes it (scenes with PDM std >= 0.02). No critic is trained; the rules bound what a critic that
reads these features could reach without learning more of the scene.

    python results/critic/five-town-v6/feature_rule_probe.py --checkpoint checkpoints/synthetic-large \
        --data-root data/large-val --maps-root data/large-val/maps --out results/critic/five-town-v6/probe.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.diagnostics import sampler_diversity as sd
from rapid_planner.diagnostics.diagnose_config import DiagnoseConfig
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features, to_torch
from rapid_planner.features.ego_dynamics import ego_dynamics
from rapid_planner.features.plan_interactions import (INTERACTION_FEATURES, plan_context, plan_interactions,
                                                      split_context)
from rapid_planner.geometry.frames import ego_to_global, global_to_ego
from rapid_planner.geometry.plan_perturbations import structured_perturbations
from rapid_planner.models.critic import action_features
from rapid_planner.training.replay_buffer import normalize_plan
from rapid_planner.rank_correlation import spearman
from rapid_planner.dynamics.vehicle import EGO_STATE_DIM
from rapid_planner.scoring.config import ScorerConfig
from rapid_planner.scoring.observation import build_observation
from rapid_planner.scoring.pdm_scorer import score, score_states


def rules(f: np.ndarray, horizon: int) -> dict:
    """Scores [K] per rule from features [K, S, F] (F in INTERACTION_FEATURES order), over the first `horizon`
    sampled times (the scorer's 4 s)."""
    name = {n: i for i, n in enumerate(INTERACTION_FEATURES)}
    h = f[:, :horizon]
    progress = h[:, -1, name["route_progress"]]
    contact = (h[:, :, name["agent_clearance"]].min(1) <= 0) | (h[:, :, name["static_clearance"]].min(1) <= 0)
    off_route = h[:, :, name["route_box_margin"]].max(1) > 0
    red = h[:, :, name["red_light_box_margin"]].min(1) <= 0
    safe = ~(contact | off_route | red)
    clearance = np.clip(h[:, :, name["agent_clearance"]].min(1), 0, 5)
    big = 1e3  # lexicographic: the multiplier-like flags first, then progress
    return {"route progress": progress,
            "no contact, then progress": (~contact) * big + progress,
            "no contact and on route, then progress": (~(contact | off_route)) * big + progress,
            "safe (no contact, on route, no red), then progress": safe * big + progress,
            "safe, then progress, then clearance": safe * big + progress + 0.2 * clearance,

}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data-root", required=True)
    p.add_argument("--maps-root", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--da-head", nargs="*", default=None,
                   help="multiplier heads saved by da_probe.py (drivable_area, no_collision, ...): adds their rules")
    args = p.parse_args()
    heads = {}
    for path in args.da_head or []:  # multiplier heads saved by da_probe.py
        saved = torch.load(path, weights_only=False)
        net = torch.nn.Sequential(torch.nn.Linear(len(saved["mean"]), 128), torch.nn.LayerNorm(128),
                                  torch.nn.SiLU(), torch.nn.Linear(128, 128), torch.nn.LayerNorm(128),
                                  torch.nn.SiLU(), torch.nn.Linear(128, 1))
        net.load_state_dict(saved["net"])
        heads[saved["report"].get("target", "drivable_area")] = (net, saved)
    torch.set_num_threads(1)
    config = DiagnoseConfig(split="val", per_type=4, max_scenarios=48)
    b = Path(args.checkpoint)
    policy = RAPiDPolicy.from_checkpoints(teacher=b / "teacher.pt", student=b / "student.pt", critic=b / "critic.pt",
                                          device="cpu", num_candidates=32, nfe=2, selection="critic",
                                          seed=config.seed, measure_time=False)
    scenes = sd.load_scenes(args.data_root, args.maps_root, config)
    generator = torch.Generator().manual_seed(config.seed)
    out = {}
    for scene in scenes:
        teacher = policy.teacher
        raw = to_torch({k: v[None] for k, v in build_features(scene, FeatureConfig.from_model_config(
            teacher.config)).items()}, policy.device)
        ego = torch.from_numpy(ego_dynamics(scene)[None])
        with torch.inference_mode():
            o = policy.plan(raw, generator=generator, ego_dynamics=ego)
            deployed = policy.to_ego_plan(o.candidates[0]).to("cpu", torch.float64).numpy()
            teacher_plan = teacher.plan(raw, noise=teacher.noise(1, generator), encoded=o.encoded)
            teacher_plan = teacher_plan.to("cpu", torch.float64).numpy()[0]
        expert = global_to_ego(scene.ego_future.rear_axle[:deployed.shape[1]], scene.ego.current)
        full = np.concatenate([deployed, expert[None], teacher_plan[None], structured_perturbations(expert)[0],
                               structured_perturbations(teacher_plan)[0]])
        glob = torch.as_tensor(ego_to_global(full, scene.ego.current))
        t0 = time.perf_counter()
        obs = build_observation(scene, ScorerConfig())
        t1 = time.perf_counter()
        result = score(scene, glob, observation=obs)
        # the scorer's drivable-area check on the plan's own poses (no tracking): now, then the first 4 s
        states = torch.zeros(len(full), 41, EGO_STATE_DIM, dtype=torch.float64)
        states[:, 0, :3] = torch.as_tensor(scene.ego.current, dtype=torch.float64)
        states[:, 1:, :3] = glob[:, :40]
        t2 = time.perf_counter()
        untracked = score_states(states, obs, ScorerConfig()).drivable_area.double().numpy()
        t3 = time.perf_counter()
        out.setdefault("build_observation ms, per scene", []).append(1e3 * (t1 - t0))
        out.setdefault("untracked scoring ms (all terms), per scene of 52 plans", []).append(1e3 * (t3 - t2))
        pdm = result.total.double().numpy()
        mult = result.multiplicative.double().numpy()
        raw_progress = result.progress_raw.double().numpy()
        slots = policy.critic.config.context_slots
        feats = plan_interactions(plan_context(raw), torch.as_tensor(full, dtype=torch.float32)[None], *slots[:2],
                                  slots[3], features=INTERACTION_FEATURES)[0].numpy()
        feats = feats.reshape(len(full), -1, len(INTERACTION_FEATURES))
        lanes = split_context(plan_context(raw), *slots[:2], slots[3])[2][0].numpy()  # [L, P, 6]
        route = lanes[(lanes[:, :, 5] > 0.5).all(1) & (lanes[:, :, 3] > 0).all(1)]
        if len(route):  # how far apart the route's lane points lie (the features' lane geometry)
            out.setdefault("route lane point spacing [m], per scene", []).append(
                float(np.linalg.norm(np.diff(route[:, :, :2], axis=1), axis=-1).mean()))
        if pdm.std() < 0.02:
            continue
        found = rules(feats, horizon=8)
        big = 1e3
        progress = found["route progress"]
        found.update({  # the scorer's own terms in place of the features' (which part of the gap is which)
            "the scorer's multipliers, then feature progress": mult * big + progress,
            "feature flags, then the scorer's raw progress": found["safe (no contact, on route, no red), then "
                                                              "progress"] // big * big + raw_progress,
            "the scorer's multipliers, then its raw progress": mult * big + raw_progress,
            "the scorer's NC, then feature progress": result.no_collision.double().numpy() * big + progress,
            "the scorer's DA, then feature progress": result.drivable_area.double().numpy() * big + progress,
            "the scorer's DD, then feature progress": result.driving_direction.double().numpy() * big + progress,
            "the scorer's NC x DA, then feature progress": (result.no_collision * result.drivable_area).double()
            .numpy() * big + progress,
            "DA of the untracked plan, then feature progress": untracked * big + progress,
            "DA of the untracked plan and no contact, then feature progress":
                untracked * (found["no contact, then progress"] >= big) * big + progress})
        name = {n: i for i, n in enumerate(INTERACTION_FEATURES)}
        h = feats[:, :8]
        contact = (h[:, :, name["agent_clearance"]].min(1) <= 0) | (h[:, :, name["static_clearance"]].min(1) <= 0)
        off_route = h[:, :, name["route_box_margin"]].max(1) > 0
        nc = result.no_collision.numpy() < 1
        da = result.drivable_area.numpy() < 1
        for key, a, b in (("contact vs NC<1", contact, nc), ("off route vs DA=0", off_route, da),
                          ("untracked DA=0 vs DA=0", untracked < 1, da)):
            agree = out.setdefault("flag agreement: " + key, {"both": 0, "flag only": 0, "scorer only": 0,
                                                              "neither": 0})
            agree["both"] += int((a & b).sum())
            agree["flag only"] += int((a & ~b).sum())
            agree["scorer only"] += int((~a & b).sum())
            agree["neither"] += int((~a & ~b).sum())
        p_ok = {}
        for target, (net, saved) in heads.items():  # learned multiplier heads on the buffer plans' inputs
            a = torch.as_tensor(normalize_plan(full, teacher.state_normalizer)).float()
            x = torch.cat([torch.as_tensor(feats.reshape(len(full), -1)).float(), ego.float().expand(len(full), -1),
                           action_features(a, saved["action_origin"], 10., 100.)], -1)
            with torch.no_grad():
                p_ok[target] = 1 - torch.sigmoid(net(((x - saved["mean"]) / saved["std"]).clamp(-8, 8))) \
                    .squeeze(-1).numpy()
        if "drivable_area" in p_ok:
            found["learned DA head (p < 0.5), then feature progress"] = (p_ok["drivable_area"] > 0.5) * big + progress
            found["learned DA head: (1 - p) x feature progress"] = p_ok["drivable_area"] * np.maximum(progress, 0.0)
        if len(p_ok) > 1:
            found["learned heads: product of (1 - p) x feature progress"] = \
                np.prod(list(p_ok.values()), 0) * np.maximum(progress, 0.0)
        for rule, s in found.items():
            out.setdefault(rule, []).append(spearman(s, pdm))
    summary = {rule: ({"median": float(np.median(v)), "scenes": len(v)} if isinstance(v, list) else v)
               for rule, v in out.items()}
    Path(args.out).write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
