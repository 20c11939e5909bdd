"""GPKG map reader: graph facts checked against the raw layers (read with plain sqlite), spatial queries against
brute force, route correction against the fixture, and bad input."""
from __future__ import annotations

import json
import shutil
import sqlite3

import numpy as np
import pytest
import shapely

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.data import nuplan_map as nm
from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.nuplan_map import MapsRoot, VectorMap, load_map
from rapid_planner.data.route import breadth_first_search, correct_route

LOCATION = "us-nv-las-vegas-strip"


@pytest.fixture(scope="module")
def maps_root():
    return require_path(OFFICIAL_FEATURES / "data" / "maps")


@pytest.fixture(scope="module")
def vmap(maps_root):
    return load_map(maps_root, LOCATION)


@pytest.fixture(scope="module")
def raw(maps_root):
    """The GPKG read as the SQLite file it is (an independent path to the same facts)."""
    return sqlite3.connect(str(MapsRoot(maps_root).map_file(LOCATION)))


def test_map_is_cached_per_process(maps_root, vmap):
    assert load_map(maps_root, LOCATION) is vmap
    assert vmap.crs == "EPSG:32611"


def test_lane_graph_matches_raw_layers(vmap, raw):
    connectors = raw.execute("SELECT fid, exit_lane_fid, entry_lane_fid, lane_group_connector_fid, speed_limit_mps "
                             "FROM lane_connectors ORDER BY fid").fetchall()
    lanes = raw.execute("SELECT fid, lane_group_fid, lane_index, speed_limit_mps FROM lanes_polygons").fetchall()
    for fid, exit_lane, entry_lane, group, speed in connectors:
        lane = vmap.lane(str(fid))
        assert lane.is_connector and lane.predecessors == [str(exit_lane)] and lane.successors == [str(entry_lane)]
        assert lane.roadblock_id == str(group)
        assert lane.speed_limit_mps == speed  # None for NULL
        assert str(fid) in vmap.lane(str(exit_lane)).successors
        assert str(fid) in vmap.lane(str(entry_lane)).predecessors
    index = {(g, i): str(f) for f, g, i, _ in lanes}
    for fid, group, lane_index, speed in lanes:
        lane = vmap.lane(str(fid))
        assert not lane.is_connector and lane.roadblock_id == str(group)
        assert lane.left_neighbor == index.get((group, lane_index - 1))
        assert lane.right_neighbor == index.get((group, lane_index + 1))
        assert lane.successors == [str(f) for f, e, *_ in connectors if e == fid]
        assert (lane.speed_limit_mps is None) == (speed is None)
    assert any(vmap.lane(str(f)).left_neighbor for f, *_ in lanes)  # the map has multi-lane roads
    assert any(len(vmap.lane(str(f)).successors) > 1 for f, *_ in lanes)  # and branching lanes


def test_roadblock_graph_matches_raw_layers(vmap, raw):
    rows = raw.execute("SELECT fid, from_lane_group_fid, to_lane_group_fid FROM lane_group_connectors").fetchall()
    for fid, source, target in rows:
        assert vmap.is_roadblock_connector(str(fid))
        assert vmap.block_incoming(str(fid)) == [str(source)] and vmap.block_outgoing(str(fid)) == [str(target)]
        assert str(fid) in vmap.block_outgoing(str(source)) and str(fid) in vmap.block_incoming(str(target))
    for (fid,) in raw.execute("SELECT fid FROM lane_groups_polygons"):
        interior = vmap.block_interior(str(fid))
        assert all(vmap.lane(i).roadblock_id == str(fid) for i in interior)


def test_geometry_and_boundaries(vmap, raw):
    for fid, left, right in raw.execute("SELECT fid, left_boundary_fid, right_boundary_fid FROM lanes_polygons"):
        lane = vmap.lane(str(fid))
        assert lane.centerline.shape[1] == 2 and len(lane.centerline) >= 2
        boundaries = vmap.layers[nm.BOUNDARIES]
        np.testing.assert_array_equal(lane.left_boundary,
                                      shapely.get_coordinates(boundaries.geometries[boundaries.index[str(left)]]))
        np.testing.assert_array_equal(lane.right_boundary,
                                      shapely.get_coordinates(boundaries.geometries[boundaries.index[str(right)]]))
        assert shapely.Polygon(lane.polygon).buffer(0.5).contains(shapely.LineString(lane.centerline))
        assert not lane.centerline.flags.writeable  # shared between scenes


@pytest.mark.parametrize("layer", [nm.LANES, nm.LANE_CONNECTORS, nm.ROADBLOCKS, nm.CROSSWALKS])
def test_box_and_radius_queries_equal_brute_force(vmap, layer):
    table = vmap.layers[layer]
    rng = np.random.default_rng(0)
    centre = np.array(shapely.get_coordinates(vmap.layers[nm.LANES].geometries[0])[0])
    for _ in range(20):
        x, y = centre + rng.uniform(-150, 150, 2)
        half = rng.uniform(1, 80)
        box = shapely.box(x - half, y - half, x + half, y + half)
        expected = [i for i, g in zip(table.ids, table.geometries) if g.intersects(box)]
        assert vmap.box_query(layer, x, y, half) == expected
        point = shapely.Point(x, y)
        expected = [i for i, g in zip(table.ids, table.geometries) if g.distance(point) <= half]
        assert vmap.radius_query(layer, x, y, half) == expected


def test_map_context_holds_every_lane_of_the_box(vmap):
    lane = vmap.lane(vmap.layers[nm.LANES].ids[0])
    x, y = lane.centerline[0]
    context = vmap.map_context(x, y, 30.0)
    box = shapely.box(x - 30, y - 30, x + 30, y + 30)
    lanes = vmap.layers[nm.LANES]
    connectors = vmap.layers[nm.LANE_CONNECTORS]
    expected = ([i for i, g in zip(lanes.ids, lanes.geometries) if g.intersects(box)]
                + [i for i, g in zip(connectors.ids, connectors.geometries) if g.intersects(box)])
    assert [lane.id for lane in context.lanes] == expected
    assert set(context.roadblock_polygons) == {lane.roadblock_id for lane in context.lanes}


def test_route_correction_reproduces_the_official_cases(vmap):
    manifest = json.loads(require_path(OFFICIAL_FEATURES / "official_features_manifest.json").read_text())
    for case in manifest["cases"]:
        e = case["ego_state"]
        pose = (e["rear_axle_x"], e["rear_axle_y"], e["rear_axle_heading"])
        assert correct_route(vmap, pose, case["route_roadblock_ids"]) == case["route_roadblock_ids_corrected"]
    assert any(c["route_roadblock_ids"] != c["route_roadblock_ids_corrected"] for c in manifest["cases"])


def test_breadth_first_search_follows_the_graph(vmap):
    start = vmap.layers[nm.ROADBLOCKS].ids[0]
    for target in vmap.layers[nm.ROADBLOCKS].ids[1:]:
        path, found = breadth_first_search(vmap, start, target, 30)
        if found:
            assert path[0] == start and path[-1] == target
            assert all(b in vmap.block_outgoing(a) for a, b in zip(path, path[1:]))


def test_route_with_unknown_roadblock_is_an_error(vmap):
    with pytest.raises(NuPlanDataError, match="99999"):
        correct_route(vmap, (0.0, 0.0, 0.0), ["99999"])


# ----------------------------------------------------------------------------------------------------- bad input
def _copy_maps(maps_root, tmp_path):
    root = tmp_path / "maps"
    root.mkdir()
    shutil.copy(maps_root / nm.MAPS_JSON, root / nm.MAPS_JSON)
    version = json.loads((maps_root / nm.MAPS_JSON).read_text())[LOCATION]["version"]
    (root / LOCATION / version).mkdir(parents=True)
    return root, root / LOCATION / version / "map.gpkg"


def test_location_missing_from_json(maps_root):
    with pytest.raises(NuPlanDataError, match="'atlantis' is not listed") as info:
        load_map(maps_root, "atlantis")
    assert nm.MAPS_JSON in str(info.value)


def test_missing_json_and_missing_gpkg(tmp_path, maps_root):
    with pytest.raises(NuPlanDataError, match="maps index JSON does not exist"):
        load_map(tmp_path, LOCATION)
    root, _ = _copy_maps(maps_root, tmp_path)
    with pytest.raises(NuPlanDataError, match="map.gpkg: map file of location"):
        load_map(root, LOCATION)
    (root / nm.MAPS_JSON).write_text("{not json")
    with pytest.raises(NuPlanDataError, match="malformed"):
        load_map(root, LOCATION)


def test_corrupt_gpkg(tmp_path, maps_root):
    root, gpkg = _copy_maps(maps_root, tmp_path)
    gpkg.write_bytes(b"\x00garbage" * 1000)
    with pytest.raises(NuPlanDataError, match="not a readable GPKG") as info:
        load_map(root, LOCATION)
    assert "map.gpkg" in str(info.value)


def test_gpkg_without_required_layers(tmp_path, maps_root):
    import pyogrio
    from pyogrio.raw import write

    root, gpkg = _copy_maps(maps_root, tmp_path)
    geometry = np.array([shapely.to_wkb(shapely.box(0, 0, 1, 1))], dtype=object)
    write(str(gpkg), geometry, [], [], layer="intersections", geometry_type="Polygon", crs="EPSG:32611",
          driver="GPKG")
    assert [row[0] for row in pyogrio.list_layers(str(gpkg))] == ["intersections"]
    with pytest.raises(NuPlanDataError, match="lacks required layer.*lanes_polygons"):
        VectorMap(gpkg, LOCATION)
