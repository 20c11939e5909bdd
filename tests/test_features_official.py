"""Parity with the official DiffusionPlanner features: our devkit-free reader + feature builder reproduce every tensor
of the 18 `official_features` cases (≤ 1e-4 for coordinates, exact for masks, one-hots and speed limits)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.features.diffusion_planner_features import FEATURE_KEYS, FeatureConfig, build_features

COORD_TOL = 1e-4
# Exactly compared slices (key → channel slice): one-hots, masks, speed limits, sizes' type one-hots.
EXACT = {
    "ego_current_state": slice(None),
    "neighbor_agents_past": slice(8, 11),
    "static_objects": slice(6, 10),
    "lanes": slice(8, 12),
    "lanes_speed_limit": slice(None),
    "lanes_has_speed_limit": slice(None),
    "route_lanes": slice(8, 12),
    "route_lanes_speed_limit": slice(None),
    "route_lanes_has_speed_limit": slice(None),
}


@pytest.fixture(scope="module")
def official():
    torch = pytest.importorskip("torch")
    return torch.load(require_path(OFFICIAL_FEATURES / "official_features.pt"), weights_only=True)


@pytest.fixture(scope="module")
def ours(official):
    from rapid_planner.data.scene_builder import NuPlanDataset

    data = require_path(OFFICIAL_FEATURES / "data")
    dataset = NuPlanDataset(data, data / "maps", "mini")
    cfg = FeatureConfig.from_model_config(official["config"])
    results = []
    by_scenario = {}
    for case in official["cases"]:
        by_scenario.setdefault(case["scenario_token"], []).append(case["iteration"])
    scenes = {}
    for token, iterations in by_scenario.items():
        for it, scene in zip(iterations, dataset.build_scenes(token, iterations)):
            scenes[token, it] = scene
    for case in official["cases"]:
        results.append(build_features(scenes[case["scenario_token"], case["iteration"]], cfg))
    return results


def test_config_matches_the_fixture(official):
    cfg = FeatureConfig.from_model_config(official["config"])
    dp = official["config"]["data_processor"]
    assert (cfg.agent_num, cfg.static_objects_num, cfg.lane_num, cfg.lane_len, cfg.route_num, cfg.time_len) == \
        (32, 5, 70, 20, 25, 21)
    assert cfg.max_ped_bike == dp["max_ped_bike"] and cfg.map_radius_m == dp["radius_m"]


def test_every_tensor_of_every_case_matches(official, ours):
    worst = {k: 0.0 for k in FEATURE_KEYS}
    failures = []
    for case, got in zip(official["cases"], ours):
        name = f"{case['scenario_type']}@{case['iteration']} ({case['scenario_token']})"
        for key in FEATURE_KEYS:
            ref = case["features"][key][0].numpy()
            mine = got[key]
            assert mine.shape == ref.shape and mine.dtype == ref.dtype, (name, key, mine.shape, mine.dtype)
            err = float(np.abs(mine.astype(np.float64) - ref.astype(np.float64)).max()) if ref.size else 0.0
            worst[key] = max(worst[key], err)
            if err > COORD_TOL:
                failures.append(f"{name} {key}: max abs error {err:.3g}")
            exact = EXACT[key]
            if not np.array_equal(mine[..., exact], ref[..., exact]):
                failures.append(f"{name} {key}: masks / one-hots / speed limits differ")
            # Empty slots are exactly zero in both.
            if key in ("neighbor_agents_past", "static_objects", "lanes", "route_lanes"):
                axes = tuple(range(1, ref.ndim))
                if not np.array_equal(np.abs(mine).sum(axes) == 0, np.abs(ref).sum(axes) == 0):
                    failures.append(f"{name} {key}: occupied slots differ")
    print("max abs error per tensor over the 18 cases:", {k: f"{v:.3g}" for k, v in worst.items()})
    assert not failures, "\n".join(failures[:20])


def test_cases_exercise_the_conventions(official, ours):
    """The fixture covers what the parity claims: yellow lights, red and green, lanes without speed limits, a full
    agent table with the pedestrian cap, route lanes."""
    lights = np.concatenate([f["lanes"][:, 0, 8:] for f in ours])
    assert lights[:, 0].any() and lights[:, 2].any() and lights[:, 3].any() and not lights[:, 1].any()
    assert any((~f["lanes_has_speed_limit"][:, 0] & (np.abs(f["lanes"]).sum((1, 2)) > 0)).any() for f in ours)
    assert any(f["route_lanes"].any() for f in ours)
    full = [f for f in ours if (np.abs(f["neighbor_agents_past"][:, -1, :8]).sum(-1) > 0).all()]
    assert full and any(f["neighbor_agents_past"][:, -1, 9:].sum() == 10 for f in full)
