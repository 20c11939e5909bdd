"""The geometry leaf package: angle wrap, ego / global frames, oriented boxes, the devkit's breadth-first search."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from rapid_planner.data.route import graph_search
from rapid_planner.geometry.angles import wrap_angle, wrap_angle_atan2
from rapid_planner.geometry.boxes import (FRONT_LEFT, FRONT_RIGHT, REAR_LEFT, box_corners, box_polygons,
                                         points_to_boxes_distance)
from rapid_planner.geometry.frames import (
    ego_to_global, global_to_ego, global_to_ego_cos_sin, points_to_ego_frame, vectors_to_ego_frame)


def test_wrap_angle_is_one_function_for_floats_numpy_and_torch():
    angles = np.array([-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 3 * math.pi + 0.5, 12.0])
    wrapped = wrap_angle(angles)
    assert np.all(wrapped >= -math.pi) and np.all(wrapped < math.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    assert wrap_angle(math.pi) == -math.pi  # [-π, π)
    assert [wrap_angle(float(a)) for a in angles] == wrapped.tolist()
    assert torch.equal(wrap_angle(torch.as_tensor(angles)), torch.as_tensor(wrapped))
    atan2 = wrap_angle_atan2(angles)
    assert np.all(np.abs(atan2) <= math.pi)
    np.testing.assert_allclose(np.cos(atan2 - wrapped), 1.0, atol=1e-12)
    assert wrap_angle_atan2(np.array([1e-9]))[0] == 1e-9  # exact near 0, unlike the modulo form


@pytest.mark.parametrize("wrap", [wrap_angle, wrap_angle_atan2])
def test_frames_round_trip(wrap):
    pose = np.array([3.0, -2.0, 0.7])
    local = np.array([[1.0, 2.0, 0.1], [-4.0, 0.5, -3.0]])
    world = ego_to_global(local, pose, wrap)
    back = global_to_ego(world, pose, wrap)
    np.testing.assert_allclose(back[:, :2], local[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 2] - local[:, 2]), 1.0, atol=1e-12)
    # the first local point is 1 m ahead, 2 m to the left of a pose heading 0.7 rad
    ahead, left = np.array([math.cos(0.7), math.sin(0.7)]), np.array([-math.sin(0.7), math.cos(0.7)])
    np.testing.assert_allclose(world[0, :2], pose[:2] + 1.0 * ahead + 2.0 * left, atol=1e-12)
    np.testing.assert_allclose(points_to_ego_frame(world[:, :2], pose), local[:, :2], atol=1e-12)
    np.testing.assert_allclose(vectors_to_ego_frame(ahead, 0.7), [1.0, 0.0], atol=1e-12)
    xycs = global_to_ego_cos_sin(world, pose)
    np.testing.assert_allclose(xycs, np.column_stack([back[:, :2], np.cos(back[:, 2]), np.sin(back[:, 2])]),
                               atol=1e-12)


def test_box_corners_agree_in_numpy_and_torch_and_follow_the_corner_order():
    rng = np.random.default_rng(0)
    center, heading = rng.uniform(-20, 20, (50, 2)), rng.uniform(-4, 4, 50)
    length, width = rng.uniform(1, 6, 50), rng.uniform(0.5, 3, 50)
    corners = box_corners(center, heading, length, width)
    assert isinstance(corners, np.ndarray) and corners.shape == (50, 4, 2)
    tensor = box_corners(torch.as_tensor(center), torch.as_tensor(heading), torch.as_tensor(length),
                         torch.as_tensor(width))
    assert isinstance(tensor, torch.Tensor)
    np.testing.assert_allclose(tensor.numpy(), corners, atol=1e-12)
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    front_mid = (corners[:, FRONT_LEFT] + corners[:, FRONT_RIGHT]) / 2
    np.testing.assert_allclose(front_mid, center + length[:, None] / 2 * direction, atol=1e-12)
    left = corners[:, FRONT_LEFT] - corners[:, FRONT_RIGHT]
    np.testing.assert_allclose(left, width[:, None] * np.stack([-direction[:, 1], direction[:, 0]], -1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(corners[:, FRONT_LEFT] - corners[:, REAR_LEFT], axis=-1), length)
    polygons = box_polygons(np.column_stack([center, heading]), length, width)
    np.testing.assert_allclose(shapely.area(polygons), length * width, rtol=1e-12)
    assert box_polygons(np.array([0.0, 0.0, 0.0]), 4.0, 2.0)[0].equals(shapely.box(-2.0, -1.0, 2.0, 1.0))


def test_points_to_boxes_distance_is_the_distance_to_each_box_polygon():
    g = torch.Generator().manual_seed(0)
    points = torch.randn(2, 40, 2, generator=g, dtype=torch.float64) * 6
    boxes = torch.cat([torch.randn(2, 5, 2, generator=g, dtype=torch.float64) * 4,
                       torch.rand(2, 5, 1, generator=g, dtype=torch.float64) * 6 - 3,
                       1 + 4 * torch.rand(2, 5, 2, generator=g, dtype=torch.float64)], -1)
    d = points_to_boxes_distance(points, boxes)
    d2 = points_to_boxes_distance(points, boxes, squared=True)
    assert d.shape == (2, 40, 5)
    polygons = [box_polygons(b[:, :3].numpy(), b[:, 3].numpy(), b[:, 4].numpy()) for b in boxes]
    expected = np.array([[[shapely.Point(*p).distance(polygons[gi][j]) for j in range(5)] for p in points[gi].numpy()]
                         for gi in range(2)])
    np.testing.assert_allclose(d.numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(d2.numpy(), expected ** 2, atol=1e-9)
    assert (d == 0).any() and (d > 0).any()  # points inside and outside some box
    # differentiable everywhere: 0 inside a box gives a zero gradient there, not NaN
    points.requires_grad_(True)
    points_to_boxes_distance(points, boxes).sum().backward()
    assert bool(torch.isfinite(points.grad).all()) and float(points.grad.abs().sum()) > 0


def test_graph_search_keeps_the_devkit_semantics():
    graph = {"a": ["b", "c"], "b": ["d"], "c": ["d"], "d": []}
    path, found = graph_search("a", graph.__getitem__, lambda node, depth: node == "d", 5)
    assert found and path == ["a", "c", "d"]  # the last parent pushed at a depth wins (no visited set)
    path, found = graph_search("a", graph.__getitem__, lambda node, depth: node == "d" and depth == 2, 5)
    assert not found and path == ["a", "c", "d"]  # nothing found: the path to the last pushed node
    path, found = graph_search("a", graph.__getitem__, lambda node, depth: node == "b", 1)
    assert not found and path == ["a", "c"]
