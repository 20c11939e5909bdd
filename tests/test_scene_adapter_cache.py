"""With nuplan-devkit installed: the adapter's caches (the per-map `MapIndex`, the per-map conversions, the per-frame
memo) change nothing: the cached build equals `SceneAdapterConfig(cache=False)` (every devkit query and conversion
every step) exactly, over a moving ego, jumps between scenarios, and squares small enough that the ego leaves them.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (run in the devkit venv for the parity tests)")
pytestmark = pytest.mark.nuplan

from rapid_planner.benchmarks.adapter import _planner_inputs  # noqa: E402
from rapid_planner.benchmarks.simulate import devkit_scenarios, writable_maps  # noqa: E402
from rapid_planner.data.scene_builder import NuPlanDataset  # noqa: E402
from rapid_planner.nuplan.map_index import MapIndex  # noqa: E402
from rapid_planner.nuplan.scene_adapter import SceneAdapter, SceneAdapterConfig  # noqa: E402

SMALL_SQUARE_M = 15.0  # [m] half side small enough that the ego drives out of its first square


@pytest.fixture(scope="module")
def scenarios():
    data = require_path(OFFICIAL_FEATURES / "data")
    maps = writable_maps(data / "maps")
    dataset = NuPlanDataset(data, maps, "mini")
    tokens = [s.token for s in dataset.scenarios if s.scenario_type != "unknown"][:3]
    found = devkit_scenarios(data, maps, dataset.log_files, tokens)
    assert len({s.map_api.map_name for s in found.values()}) == 1, "the test jumps between scenarios of one map"
    return [found[t] for t in tokens]


def assert_identical(a, b, path="scene"):
    """Exact equality of two scene trees (dataclasses, arrays, lists, dicts, scalars), naming the first difference."""
    assert type(a) is type(b), f"{path}: {type(a).__name__} vs {type(b).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_identical(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{path}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{path}: keys differ"
        for key in a:
            assert_identical(a[key], b[key], f"{path}[{key!r}]")
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def test_map_index_answers_the_devkit_square_query_everywhere(scenarios):
    """The index's ids equal `get_proximal_map_objects`' (same ids, same order) on a grid of squares from inside the
    map to beyond its edge, for every layer the adapter and the route correction query."""
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L

    map_api = scenarios[0].map_api
    index = MapIndex.of(map_api)
    assert index.indexed and MapIndex.of(map_api) is index
    layers = [L.LANE, L.LANE_CONNECTOR, L.CARPARK_AREA, L.CROSSWALK, L.INTERSECTION, L.STOP_LINE, L.ROADBLOCK,
              L.ROADBLOCK_CONNECTOR]
    centre = scenarios[0].initial_ego_state.rear_axle
    sizes = {0: 0, 1: 0}
    for dx in np.linspace(-400.0, 400.0, 9):
        for dy in np.linspace(-400.0, 400.0, 9):
            for half in (1.0, 20.0, 120.0):
                x, y = centre.x + dx, centre.y + dy
                theirs = map_api.get_proximal_map_objects(Point2D(x, y), half, layers)
                for layer in layers:
                    ours = index.ids(layer, x, y, half)
                    assert ours == [o.id for o in theirs[layer]], (layer, dx, dy, half)
                    sizes[bool(ours)] += 1
    assert sizes[0] > 0 and sizes[1] > 0  # some squares are empty, some are not


@pytest.mark.parametrize("half_size", [SMALL_SQUARE_M, 120.0])
def test_cached_build_equals_uncached_over_a_moving_ego(scenarios, half_size):
    """One cached and one uncached adapter (initialised with the first scenario) see the same planner inputs: the
    first scenario's along its log, then the other scenarios' (the ego jumps). Every Scene is identical; with the
    small square the ego drives beyond the square it started in and the lanes in view change."""
    config = SceneAdapterConfig(map_half_size_m=half_size)
    cached = uncached = None
    lane_sets, positions = [], []
    for k, scenario in enumerate(scenarios):
        for step, (initialization, planner_input) in enumerate(_planner_inputs(scenario, 150 if k == 0 else 20)):
            if cached is None:
                cached = SceneAdapter(initialization, config)
                uncached = SceneAdapter(initialization, dataclasses.replace(config, cache=False))
                assert cached.index is not None and uncached.index is None
            if step % 5:
                cached.build(planner_input)  # steps between the compared ones still go through the memo
                continue
            ours, reference = cached.build(planner_input), uncached.build(planner_input)
            assert_identical(ours, reference, f"scenario {k} step {step}")
            lane_sets.append(frozenset(lane.id for lane in ours.map.lanes))
            positions.append(ours.ego.rear_axle[-1, :2])
    if half_size == SMALL_SQUARE_M:  # the ego drives beyond its first square, and the lanes in view change
        assert np.abs(np.array(positions) - positions[0]).max() > 2 * half_size
        assert len(set(lane_sets)) > 1


def test_frame_memo_forgets_frames_that_left_the_buffer(scenarios):
    """The per-frame memo holds the current history buffer's ego states and observations only."""
    adapter = None
    for step, (initialization, planner_input) in enumerate(_planner_inputs(scenarios[0], 40)):
        adapter = adapter or SceneAdapter(initialization)
        adapter.build(planner_input)
        history = planner_input.history  # updated in place by the next step: compare now
        live = {id(o) for o in list(history.ego_states) + list(history.observations)}
        assert {key[1] for key in adapter._frames._items} == live, step
    assert len(history.ego_states) == 22
