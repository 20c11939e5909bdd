"""The reactive IDM agents' lead search: the fast path (bounding boxes, vectorised shapely, footprints built when
needed) against the devkit's two trees over every geometry (`IDMAgents._nearest_lead`), on synthetic situations with
ties and on closed-loop runs of the official_features scenarios."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from rapid_planner.geometry.boxes import box_polygons
from rapid_planner.sim import agents as agents_module
from rapid_planner.sim.agents import IDMAgents, IDMAgentsConfig, _AgentPath, _interp, _LeadSearch
from rapid_planner.sim.log_replay_planner import LogReplayPlanner
from rapid_planner.sim.runner import SimulationConfig, run_scenario


def test_scalar_interpolation_is_numpy_bit_for_bit():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(2, 30))
        xp = np.cumsum(rng.uniform(1e-3, 3.0, n)) - rng.uniform(0.0, 5.0)
        fp = rng.normal(0.0, 100.0, n)
        xs = np.concatenate([rng.uniform(xp[0] - 1.0, xp[-1] + 1.0, 20), xp])
        got = np.array([_interp(float(x), xp.tolist(), fp.tolist()) for x in xs])
        np.testing.assert_array_equal(got, np.interp(xs, xp, fp))


def test_pieces_contain_the_corridors_and_footprints():
    """The boxes a corridor is prefiltered by contain it, on wiggly paths (GEOS simplifies a buffer's input line
    before offsetting it)."""
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = int(rng.integers(3, 60))
        step = rng.uniform(0.2, 2.0)
        theta = np.cumsum(rng.normal(0.0, 0.4, n))
        points = np.cumsum(np.stack([np.cos(theta), np.sin(theta)], -1) * step, 0) + rng.normal(0.0, 0.02, (n, 2))
        half_width = rng.uniform(0.8, 1.2)
        corridor = shapely.buffer(shapely.linestrings(points), half_width, cap_style="flat")
        grow = half_width * (1.0 + agents_module._BUFFER_SLACK) + agents_module._BOUNDS_MARGIN_M
        pieces = agents_module._segment_boxes(points, grow)
        cover = shapely.union_all(shapely.box(pieces[:, 0], pieces[:, 1], pieces[:, 2], pieces[:, 3]))
        assert cover.covers(corridor)
        assert not agents_module._box_overlaps(pieces, np.array([[1e6, 1e6, 1e6 + 1, 1e6 + 1]])).any()


def _lane(rng, start, heading, length=60.0, step=1.0, bend=0.0):
    """A lane-like polyline: `length` metres from `start`, turning by `bend` rad per metre."""
    s = np.arange(0.0, length + step, step)
    theta = heading + bend * s
    points = start + np.cumsum(np.stack([np.cos(theta), np.sin(theta)], -1) * step, 0) - [np.cos(heading),
                                                                                           np.sin(heading)]
    points += rng.normal(0.0, 0.01, points.shape)
    d = np.diff(points, axis=0)
    heading = np.append(np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[-1, 1], d[-1, 0]))
    return _AgentPath.build(points, heading)


def _synthetic_agents(rng, n):
    """`IDMAgents` holding `n` vehicles on a few crossing lanes (just the state the lead search reads)."""
    agents = IDMAgents.__new__(IDMAgents)
    agents.config = IDMAgentsConfig()
    lanes = [_lane(rng, np.array([0.0, 0.0]), 0.0), _lane(rng, np.array([0.0, 3.5]), 0.0, bend=0.01),
             _lane(rng, np.array([30.0, -25.0]), np.pi / 2), _lane(rng, np.array([60.0, 10.0]), np.pi, bend=-0.02)]
    agents.paths = [lanes[int(rng.integers(len(lanes)))] for _ in range(n)]
    agents.progress = rng.uniform(0.0, 50.0, n)
    agents.velocity = rng.uniform(0.0, 8.0, n)
    agents.width, agents.length = rng.uniform(1.8, 2.2, n), rng.uniform(4.0, 5.5, n)
    agents.alive = rng.random(n) < 0.9
    agents._poses, agents._pose_valid = np.zeros((n, 3)), np.zeros(n, bool)
    agents.footprint = np.empty(n, dtype=object)
    agents._footprint_inputs = [None] * n
    agents._footprint_bounds = np.zeros((n, 4))
    for i in range(n):
        _set_moved(agents, i)
    return agents


def _set_moved(agents, i):
    box = box_polygons(agents._pose(i), agents.length[i], agents.width[i])[0]
    agents._set_pending_footprint(i, box, np.asarray(shapely.bounds(box)))


def _reference_lead(search, k, stop_lines):
    every = ([search.agents._footprint(i) for i in search.alive] + list(search.others)
             + [polygon for polygon, _ in stop_lines])
    return IDMAgents._nearest_lead(k, every, search.corridor(k))


@pytest.mark.parametrize("seed", range(12))
def test_lead_search_matches_the_devkit_trees(seed):
    """Dense crossing traffic, with exact ties (duplicated objects), zero distances (objects overlapping an agent's
    footprint), stop lines, and agents that moved this step (pending footprints): the same lead and gap as the
    devkit's trees."""
    rng = np.random.default_rng(seed)
    agents = _synthetic_agents(rng, 14)
    alive = np.nonzero(agents.alive)[0]
    poses = np.stack([agents._pose(i) for i in alive])
    # open-loop objects ahead of agents, some twice (an exact tie), some on an agent's box (distance 0)
    pick = rng.choice(len(alive), 6)
    ahead = poses[pick].copy()
    shift = rng.uniform(-1.0, 12.0, len(pick))
    ahead[:, 0] += shift * np.cos(ahead[:, 2])
    ahead[:, 1] += shift * np.sin(ahead[:, 2])
    ahead = np.concatenate([ahead, ahead[:2]])
    boxes = box_polygons(np.concatenate([[[-100.0, -100.0, 0.0]], ahead]), 4.5, 2.0)  # the ego far away, first
    others = np.empty(len(boxes), dtype=object)
    others[:] = list(boxes)
    search = _LeadSearch(agents, alive, others, shapely.bounds(others).reshape(-1, 4),
                         [agents.paths[i].to_go(agents.progress[i])[0] for i in alive])
    stop_line = shapely.box(40.0, -2.0, 41.0, 6.0)
    stop_lines = [(stop_line, np.asarray(shapely.bounds(stop_line)))]
    leads, answers = 0, []
    for k, i in enumerate(alive):
        if k % 3 == 1:  # the agents before this one moved this step: their footprints are pending again
            for j in alive[:k][rng.random(k) < 0.5]:
                agents.progress[j] += 0.5
                agents._pose_valid[j] = False
                _set_moved(agents, j)
        lines = stop_lines if k % 2 else []
        fast = search.lead(k, lines)
        expected = _reference_lead(search, k, lines)
        answers.append((fast, expected))
        leads += expected is not None
    for fast, expected in answers:
        assert (fast is None) == (expected is None)
        if expected is not None:
            assert fast[0] == expected[0]
            assert fast[1] == expected[1]
    assert leads >= 3  # the situations do have leads to choose between


def test_exact_ties_go_to_the_devkit_trees(monkeypatch):
    """Two copies of one object ahead: the fast path hands the choice to the devkit's trees."""
    rng = np.random.default_rng(3)
    agents = _synthetic_agents(rng, 1)
    agents.alive[:] = True
    agents.progress[0], agents._pose_valid[0] = 10.0, False
    _set_moved(agents, 0)
    pose = agents._pose(0).copy()
    pose[:2] += 8.0 * np.array([np.cos(pose[2]), np.sin(pose[2])])
    box = box_polygons(pose, 4.5, 2.0)[0]
    ego = box_polygons(np.array([-100.0, -100.0, 0.0]), 4.5, 2.0)[0]
    others = np.empty(3, dtype=object)
    others[:] = [ego, box, shapely.Polygon(box.exterior.coords)]
    calls = []
    reference = IDMAgents._nearest_lead

    def spy(k, geoms, corridor):
        calls.append(len(geoms))
        return reference(k, geoms, corridor)

    monkeypatch.setattr(IDMAgents, "_nearest_lead", staticmethod(spy))
    search = _LeadSearch(agents, np.array([0]), others, shapely.bounds(others).reshape(-1, 4),
                         [agents.paths[0].to_go(agents.progress[0])[0]])
    index, gap = search.lead(0, [])
    assert calls == [4]  # the footprint, the ego and both copies
    assert index in (2, 3) and gap == pytest.approx(shapely.distance(agents._footprint(0), box))


def test_closed_loop_agents_are_those_of_the_devkit_trees(official_mini, monkeypatch):
    """Reactive runs of the official_features scenarios: every agent box of every iteration is the same, bit for
    bit, as with the devkit's trees over every geometry for every agent."""
    scenarios = [s for s in official_mini.scenarios if s.scenario_type != "unknown"][:3]
    config = SimulationConfig(agents="idm", duration_s=6.0)
    fast = [run_scenario(official_mini, s, LogReplayPlanner(), config) for s in scenarios]
    monkeypatch.setattr(agents_module._LeadSearch, "lead", _reference_lead)
    slow = [run_scenario(official_mini, s, LogReplayPlanner(), config) for s in scenarios]
    compared = 0
    for a, b in zip(fast, slow):
        for fa, fb in zip(a.observations, b.observations):
            assert fa.track_ids == fb.track_ids
            np.testing.assert_array_equal(fa.pose, fb.pose)
            np.testing.assert_array_equal(fa.velocity, fb.velocity)
            compared += int(fa.is_agent.sum())
        np.testing.assert_array_equal(a.ego_states, b.ego_states)
    assert compared > 0
