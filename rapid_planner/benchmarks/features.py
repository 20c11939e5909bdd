"""`rapid bench features`: median time of one planning step's DiffusionPlanner feature building, on one core.

The scene is hand-built and busy: a grid of two-way roads (lanes and intersection connectors with 40-60 vertices
each, far more than the 70 kept), 120 agents with 22-frame histories that appear and disappear, 20 static objects and
a route. Target: ≤ 5 ms per step.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from rapid_planner.data.scene import Agents, EgoHistory, MapContext, MapLane, Scene, StaticObjects, TrafficLight
from rapid_planner.data.scene_builder import NuPlanDataset

HISTORY_FRAMES = 22  # nuPlan history buffer


def _polyline(start: np.ndarray, end: np.ndarray, n: int, bend: float) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = end - start
    normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    return start + t * d + normal * (bend * np.sin(np.pi * t))


def _lane(lane_id: str, roadblock: str, centre: np.ndarray, connector: bool, rng: np.random.Generator) -> MapLane:
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    left, right = centre + 1.75 * normal, centre - 1.75 * normal
    status = TrafficLight(int(rng.integers(0, 4))) if connector else TrafficLight.UNKNOWN
    speed = None if rng.random() < 0.1 else float(rng.choice([8.9, 11.0, 13.4]))
    return MapLane(lane_id, connector, roadblock, centre, left, right[::-1] if rng.random() < 0.5 else right, speed,
                   status, np.concatenate([left, right[::-1]]))


def busy_scene(seed: int = 0, origin=(664000.0, 3996000.0)) -> Scene:
    """A busy, reproducible scene in UTM-sized coordinates (so float64 → float32 casts matter as on real maps)."""
    rng = np.random.default_rng(seed)
    o = np.asarray(origin, float)
    lanes = []
    block = 80.0
    for gi in range(-2, 3):  # horizontal and vertical roads every 80 m, 2 lanes each way
        for gj in range(-2, 2):
            for k, off in enumerate((-5.25, -1.75, 1.75, 5.25)):
                a = o + [gj * block + 8.0, gi * block + off]
                b = o + [(gj + 1) * block - 8.0, gi * block + off]
                if off < 0:
                    a, b = b, a
                lanes.append(_lane(f"h{gi}{gj}{k}", f"rbh{gi}{gj}{int(off > 0)}",
                                   _polyline(a, b, int(rng.integers(40, 61)), 0.0), False, rng))
                a = o + [gi * block + off, gj * block + 8.0]
                b = o + [gi * block + off, (gj + 1) * block - 8.0]
                if off > 0:
                    a, b = b, a
                lanes.append(_lane(f"v{gi}{gj}{k}", f"rbv{gi}{gj}{int(off > 0)}",
                                   _polyline(a, b, int(rng.integers(40, 61)), 0.0), False, rng))
    for gi in range(-2, 3):  # intersection connectors: 12 per intersection
        for gj in range(-2, 3):
            c = o + [gj * block, gi * block]
            for k in range(12):
                ang = rng.uniform(0, 2 * np.pi)
                a = c + 8.0 * np.array([np.cos(ang), np.sin(ang)])
                b = c - 8.0 * np.array([np.cos(ang + rng.uniform(-1, 1)), np.sin(ang + rng.uniform(-1, 1))])
                lanes.append(_lane(f"c{gi}{gj}{k}", f"rbc{gi}{gj}", _polyline(a, b, int(rng.integers(15, 30)),
                                                                            rng.uniform(-3, 3)), True, rng))
    ego_pose = np.array([o[0] + 30.0, o[1] - 1.75, 0.02])
    t = np.arange(HISTORY_FRAMES)
    ego = EgoHistory(t.astype(np.int64) * 100_000, np.tile(ego_pose, (HISTORY_FRAMES, 1)),
                     np.tile([8.0, 0.0], (HISTORY_FRAMES, 1)), np.zeros((HISTORY_FRAMES, 2)),
                     np.zeros(HISTORY_FRAMES), np.zeros(HISTORY_FRAMES))
    n = 120
    start = ego_pose[:2] + rng.uniform(-90, 90, size=(n, 2))
    heading = rng.uniform(-np.pi, np.pi, size=n)
    speed = rng.uniform(0, 10, size=n)
    vel = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)
    pose = np.zeros((n, HISTORY_FRAMES, 3))
    pose[..., :2] = start[:, None] + vel[:, None] * (t[None, :, None] - HISTORY_FRAMES + 1) * 0.1
    pose[..., 2] = heading[:, None]
    valid = rng.random((n, HISTORY_FRAMES)) > 0.1
    valid[rng.random(n) < 0.2, -1] = False
    types = rng.choice([0, 0, 0, 1, 1, 2], size=n)
    agents = Agents([f"a{i}" for i in range(n)], types, pose, np.repeat(vel[:, None], HISTORY_FRAMES, 1),
                    np.tile([2.0, 4.5], (n, HISTORY_FRAMES, 1)), valid)
    m = 20
    static = StaticObjects([f"s{i}" for i in range(m)], rng.integers(0, 4, size=m),
                           np.column_stack([ego_pose[:2] + rng.uniform(-60, 60, (m, 2)), rng.uniform(-3, 3, m)]),
                           np.tile([0.5, 0.5], (m, 1)))
    route = [f"rbh0{j}0" for j in (-2, -1, 0, 1)]
    return Scene(ego, agents, static, MapContext(lanes), route, token="busy")


def fixture_scene(data_root: str) -> Scene:
    """The busiest scene (most agents, then most lanes) of the official_features cases, built by our reader."""
    root = Path(data_root)
    dataset = NuPlanDataset(root, root / "maps", "mini")
    best, best_key = None, (-1, -1)
    for ref in dataset.scenarios[:8]:
        for scene in dataset.build_scenes(ref, [0, 20, 60]):
            key = (int(scene.agents.valid[:, -1].sum()), len(scene.map.lanes))
            if key > best_key:
                best, best_key = scene, key
    if best is None:
        raise SystemExit(f"{root}: no scenarios found")
    return best


def run(args: argparse.Namespace) -> int:
    try:  # one core, as the target says
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features

    cfg = FeatureConfig()
    scene = busy_scene(args.seed) if args.fixture is None else fixture_scene(args.fixture)
    for _ in range(args.warmup):
        build_features(scene, cfg)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        build_features(scene, cfg)
        times.append(time.perf_counter() - t0)
    times = np.asarray(times) * 1e3
    feats = build_features(scene, cfg)
    n_agents = int((np.abs(feats["neighbor_agents_past"][:, -1, :8]).sum(-1) > 0).sum())
    n_lanes = int((np.abs(feats["lanes"]).sum((-1, -2)) > 0).sum())
    print(f"scene: {len(scene.agents)} agents, {len(scene.static_objects)} static objects, "
          f"{len(scene.map.lanes)} map lanes → {n_agents} agent slots, {n_lanes} lanes used")
    print(f"feature building per step: median {np.median(times):.2f} ms  (p10 {np.percentile(times, 10):.2f}, "
          f"p90 {np.percentile(times, 90):.2f}; {args.repeats} runs, one core)  target ≤ 5 ms")
    return 0
