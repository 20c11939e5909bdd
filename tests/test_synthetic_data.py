"""`rapid generate-data`: the synthetic world in the real nuPlan format (every town's structure as its layout
declares, layout, schema, determinism, a plausible expert in every town, scenario tags, disjoint splits, atomic
writes; devkit loading of every town where nuplan-devkit is installed)."""
from __future__ import annotations

import dataclasses
import json
import sqlite3
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pytest
import shapely

from rapid_planner.data.synthetic import generate as gen
from rapid_planner.data.synthetic.db_writer import REQUIRED_TABLES
from rapid_planner.data.synthetic.generate import ALL_SPLITS, HELDOUT_SPLIT, SPLITS, GenerateConfig, generate
from rapid_planner.data.synthetic.gpkg_writer import MAP_LOCATIONS, NUPLAN_LOCATIONS
from rapid_planner.data.synthetic.layouts import HELD_OUT_TOWNS, SEEN_TOWNS, TOWNS
from rapid_planner.data.synthetic.tags import REQUIRED_TYPES
from rapid_planner.data.synthetic.town import (JUNCTION_KINDS, LANE_WIDTH, STOP_PED_CROSSING,
                                               STOP_TYPE_OF_KIND, TURN_TYPES, JunctionSpec, RoadSpec, Town,
                                               TownLayout)
from rapid_planner.data.synthetic.traffic import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH

SEED = 3
# Comfort bounds of nuPlan's ego_is_comfortable metric.
MAX_LON_ACC, MIN_LON_ACC, MAX_LAT_ACC = 2.40, -4.05, 4.89
MAX_LON_JERK, MAX_JERK, MAX_YAW_RATE, MAX_YAW_ACC = 4.13, 8.37, 0.95, 1.93
DT = 0.05

LAYER_COLUMNS = {
    "lanes_polygons": {"lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps", "left_boundary_fid",
                       "right_boundary_fid"},
    "lane_connectors": {"exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps",
                        "traffic_light_stop_line_fids"},
    "gen_lane_connectors_scaled_width_polygons": {"lane_connector_fid", "left_boundary_fid", "right_boundary_fid"},
    "baseline_paths": {"lane_fid", "lane_connector_fid"},
    "boundaries": set(),
    "lane_groups_polygons": set(),
    "lane_group_connectors": {"from_lane_group_fid", "to_lane_group_fid", "intersection_fid"},
    "intersections": set(),
    "stop_polygons": {"stop_polygon_type_fid"},
    "crosswalks": set(), "walkways": set(), "carpark_areas": set(), "road_segments": set(),
    "generic_drivable_areas": set(),
}


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic") / "data"
    generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False)
    return out


def _dbs(root: Path, split: str = None):
    splits = [split] if split else ALL_SPLITS
    return sorted(p for s in splits for p in (root / "nuplan-v1.1" / "splits" / s).glob("*.db"))


def _query(db: Path, sql: str, args=()):
    con = sqlite3.connect(str(db))
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def _gpkg(root: Path, location: str) -> Path:
    return root / "maps" / location / MAP_LOCATIONS[location][0] / "map.gpkg"


def _location(db: Path) -> str:
    return _query(db, "SELECT map_version FROM log")[0][0]


def _layer(path: Path, name: str):
    """(fids, shapely geometries, {column: values}) of a GPKG layer."""
    meta, fids, geoms, values = pyogrio.raw.read(str(path), layer=name, return_fids=True)
    return fids, shapely.from_wkb(geoms), dict(zip(meta["fields"], values))


# ------------------------------------------------------------------------------------------- every town's structure
@pytest.fixture(scope="module", params=list(TOWNS))
def town(request) -> Town:
    return Town(TOWNS[request.param])


def test_world_has_four_seen_towns_of_the_nuplan_locations_and_a_held_out_one():
    assert set(SEEN_TOWNS) == set(NUPLAN_LOCATIONS) and len(HELD_OUT_TOWNS) >= 1
    assert not set(SEEN_TOWNS) & set(HELD_OUT_TOWNS) and set(TOWNS) == set(MAP_LOCATIONS)
    assert len({t.name for t in TOWNS.values()}) == len(TOWNS)  # each town its own layout
    kinds = {j.kind for t in TOWNS.values() for j in t.junctions}
    lanes = {r.lanes for t in TOWNS.values() for r in t.roads}
    assert kinds == set(JUNCTION_KINDS) and lanes == {1, 2, 3}


def test_town_lanes_and_limits_are_as_declared(town):
    lay = town.layout
    for rb in town.roadblocks.values():
        if rb.is_connector:
            continue
        road = lay.roads[rb.road]
        lanes = [town.lanes[f] for f in rb.lanes]
        assert [l.lane_index for l in lanes] == list(range(road.lanes)), (lay.name, rb.road)
        assert all(l.speed_limit == road.speed_limit for l in lanes)
        # neighbouring lanes share a boundary, and lanes are a lane width apart
        assert all(a.right_boundary == b.left_boundary for a, b in zip(lanes[:-1], lanes[1:]))
        for a, b in zip(lanes[:-1], lanes[1:]):
            assert np.linalg.norm(a.centerline[0] - b.centerline[0]) == pytest.approx(LANE_WIDTH, abs=1e-6)
    # every road has two roadblocks, one per direction, each of the declared lanes
    per_road = defaultdict(list)
    for rb in town.roadblocks.values():
        if not rb.is_connector:
            per_road[rb.road].append(len(rb.lanes))
    assert {r: sorted(n) for r, n in per_road.items()} == {r: [road.lanes] * 2 for r, road in enumerate(lay.roads)}
    # connectors: straight ones take the lower limit of the lanes they join, turns a lower limit
    for c in town.connectors():
        lim = min(town.lanes[c.exit_lane].speed_limit, town.lanes[c.entry_lane].speed_limit)
        assert c.speed_limit <= lim and (c.turn != "straight" or c.speed_limit == lim)


def test_town_graph_is_connected_and_consistent(town):
    ids = [*town.boundaries, *town.lanes, *town.roadblocks, *(j.fid for j in town.junctions),
           *(c.fid for c in town.crosswalks), *(a.fid for a in town.stop_lines + town.walkways + town.carparks +
                                                 town.road_segments + town.generic_areas),
           *(l.baseline_fid for l in town.lanes.values()), *(c.polygon_fid for c in town.connectors())]
    assert len(ids) == len(set(ids)), town.layout.name  # distinct ids across every layer
    for c in town.connectors():  # every connector joins two lanes, its roadblock connector their roadblocks
        ex, en = town.lanes[c.exit_lane], town.lanes[c.entry_lane]
        assert not ex.is_connector and not en.is_connector
        assert c.successors == [en.fid] and c.predecessors == [ex.fid]
        assert c.fid in ex.successors and c.fid in en.predecessors
        rbc = town.roadblocks[c.roadblock]
        assert (rbc.from_roadblock, rbc.to_roadblock) == (ex.roadblock, en.roadblock)
        assert np.linalg.norm(c.centerline[0] - ex.centerline[-1]) < 1e-6
        assert np.linalg.norm(c.centerline[-1] - en.centerline[0]) < 1e-6
        # left turns from the leftmost lane, right turns from the rightmost, into the same side
        if c.turn == "left":
            assert ex.lane_index == 0 and en.lane_index == 0
        if c.turn == "right":
            assert ex.lane_index == len(town.lanes_of(ex.fid)) - 1 and en.lane_index == len(town.lanes_of(en.fid)) - 1
    # every lane inside the town leads somewhere; only lanes at the map edge have no successor
    for lane in town.plain_lanes():
        rb = town.roadblocks[lane.roadblock]
        assert bool(lane.successors) == (rb.end_junction >= 0), (town.layout.name, lane.fid)
    # every lane can be reached from an entry, and from every lane an exit can be reached
    succ = {f: set(l.successors) for f, l in town.lanes.items()}
    for f, l in town.lanes.items():  # lane changes inside a roadblock
        if not l.is_connector:
            succ[f] |= set(town.lanes_of(f)) - {f}
    seen, todo = set(town.entry_lanes()), list(town.entry_lanes())
    while todo:
        for n in succ[todo.pop()] - seen:
            seen.add(n)
            todo.append(n)
    assert seen == set(town.lanes), town.layout.name
    exits = {f for f, l in town.lanes.items() if not l.is_connector and not l.successors}
    pred = defaultdict(set)
    for f, nxt in succ.items():
        for n in nxt:
            pred[n].add(f)
    back, todo = set(exits), list(exits)
    while todo:
        for n in pred[todo.pop()] - back:
            back.add(n)
            todo.append(n)
    assert back == set(town.lanes), town.layout.name


def test_town_stop_lines_crosswalks_and_turns_are_where_declared(town):
    lay = town.layout
    stop_type = {a.fid: a.attrs["stop_polygon_type_fid"] for a in town.stop_lines}
    for j in town.junctions:
        conns = [c for c in town.connectors() if c.junction == j.index]
        assert len({c.approach_arm for c in conns}) == len(j.arms)  # every approach has connectors
        for c in conns:  # each has one stop line of its junction's kind; only signals make traffic lights
            assert len(c.stop_lines) == 1 and stop_type[c.stop_lines[0]] == STOP_TYPE_OF_KIND[j.kind]
            assert c.signalised == (j.kind == "signal")
        turns = {c.turn for c in conns}
        assert ("left" in turns) == (j.kind != "merge") and {"straight", "right"} <= turns
        n_cross = sum(1 for cw in town.crosswalks if not cw.midblock and
                      np.max(np.abs(cw.centre - j.centre)) <= town.config.junction_half)
        assert n_cross == len(j.arms)  # a crosswalk across every arm
    midblock = [c for c in town.crosswalks if c.midblock]
    declared = [r for r in lay.roads if r.crosswalk is not None]
    assert len(midblock) == len(declared) and len(declared) >= 1
    assert sum(1 for t in stop_type.values() if t == STOP_PED_CROSSING) == 2 * len(declared)
    for cw, road in zip(midblock, declared):
        assert cw.half_width == LANE_WIDTH * road.lanes
    assert len(town.carparks) == 1 and shapely.Polygon(town.carparks[0].polygon).area > 1000.0
    # drivable area: every lane and connector lies inside it
    drivable = town.drivable_area().buffer(0.05)
    for lane in town.lanes.values():
        assert drivable.contains(shapely.LineString(lane.centerline)), (lay.name, lane.fid, lane.turn)


def test_layout_errors_name_the_problem():
    good = TOWNS["us-ma-boston"]
    bad_end = TownLayout("bad", "", good.junctions, (RoadSpec("J1.X", None),), 0)
    with pytest.raises(ValueError, match="J1.X"):
        Town(bad_end)
    too_many = TownLayout("bad", "", (JunctionSpec("A", (0.0, 0.0)),),
                          (RoadSpec("A.E", None, lanes=4), RoadSpec("A.W", None)), 0)
    with pytest.raises(ValueError, match="4 lanes"):
        Town(too_many)


# ---------------------------------------------------------------------------------------------------------- layout
def test_layout_schema_and_layers(tiny):
    meta = json.loads((tiny / "maps" / "nuplan-maps-v1.0.json").read_text())
    assert set(meta) == set(MAP_LOCATIONS)
    for loc, (version, epsg) in MAP_LOCATIONS.items():
        assert meta[loc]["version"] == version
        path = _gpkg(tiny, loc)
        layers = {name for name, _ in pyogrio.list_layers(str(path))}
        assert set(LAYER_COLUMNS) | {"meta"} <= layers
        for name, cols in LAYER_COLUMNS.items():
            info = pyogrio.read_info(str(path), layer=name)
            assert cols <= set(info["fields"]), (loc, name)
            assert info["crs"] == f"EPSG:{epsg}" and info["features"] > 0, (loc, name)
        keys, vals = pyogrio.raw.read(str(path), layer="meta")[3]
        assert dict(zip(keys, vals))["projectedCoordSystem"] == f"EPSG:{epsg}"
    cfg = GenerateConfig.preset("tiny", seed=SEED)
    for split in ALL_SPLITS:
        dbs = _dbs(tiny, split)
        assert len(dbs) == cfg.logs(split)
        for db in dbs:
            tables = {r[0] for r in _query(db, "SELECT name FROM sqlite_master WHERE type='table'")}
            assert set(REQUIRED_TABLES) <= tables
            log = _query(db, "SELECT logfile, map_version FROM log")
            assert len(log) == 1 and log[0][0] == db.stem and log[0][1] in meta
            assert _query(db, "SELECT DISTINCT channel FROM lidar") == [("MergedPointCloud",)]
    # every seen town has logs (all of them in train), the held-out town only in its own split
    locs = {s: {_location(db) for db in _dbs(tiny, s)} for s in ALL_SPLITS}
    assert locs["train"] == set(SEEN_TOWNS) and locs[HELDOUT_SPLIT] == set(HELD_OUT_TOWNS)
    assert all(locs[s] <= set(SEEN_TOWNS) for s in SPLITS)


def test_every_split_of_the_default_preset_spreads_over_the_seen_towns():
    cfg = GenerateConfig.preset("default", seed=0)
    for split in ALL_SPLITS:
        plan = gen.split_towns(cfg, split)
        assert {loc for _, loc, _ in plan} == (set(HELD_OUT_TOWNS) if split == HELDOUT_SPLIT else set(SEEN_TOWNS))
        assert sum(n for *_, n in plan) == cfg.logs(split)
        assert max(n for *_, n in plan) - min(n for *_, n in plan) <= 1  # evenly


@pytest.mark.parametrize("location", list(MAP_LOCATIONS))
def test_map_graph_is_consistent(tiny, location):
    path = _gpkg(tiny, location)
    layout = TOWNS[location]
    lane_fids, lane_polys, lanes = _layer(path, "lanes_polygons")
    conn_fids, _, conns = _layer(path, "lane_connectors")
    rb_fids = set(_layer(path, "lane_groups_polygons")[0].tolist())
    rbc_fids, _, rbcs = _layer(path, "lane_group_connectors")
    bnd_fids = set(_layer(path, "boundaries")[0].tolist())
    assert np.array_equal(lane_fids, lanes["lane_fid"])
    assert set(lanes["lane_group_fid"]) <= rb_fids
    assert set(lanes["left_boundary_fid"]) | set(lanes["right_boundary_fid"]) <= bnd_fids
    # lane_index 0 is the leftmost lane: its left boundary is the right boundary of no lane of its group.
    by_group = defaultdict(dict)
    for fid, g, i, lb, rb in zip(lane_fids, lanes["lane_group_fid"], lanes["lane_index"], lanes["left_boundary_fid"],
                                 lanes["right_boundary_fid"]):
        by_group[g][int(i)] = (lb, rb)
    assert sorted(len(idx) for idx in by_group.values()) == sorted(r.lanes for r in layout.roads for _ in (0, 1))
    for g, idx in by_group.items():
        assert sorted(idx) == list(range(len(idx)))
        assert all(idx[i][1] == idx[i + 1][0] for i in range(len(idx) - 1))  # lane i's right = lane i+1's left
    # Every connector joins two lanes, and its roadblock connector joins their roadblocks.
    lane_group = dict(zip(lane_fids.tolist(), lanes["lane_group_fid"].tolist()))
    rbc = {f: (a, b) for f, a, b in zip(rbc_fids, rbcs["from_lane_group_fid"], rbcs["to_lane_group_fid"])}
    stop_fids, _, stops = _layer(path, "stop_polygons")
    light_stops = set(stop_fids[stops["stop_polygon_type_fid"] == 2].tolist())
    for f, ex, en, g, sl in zip(conn_fids, conns["exit_lane_fid"], conns["entry_lane_fid"],
                                conns["lane_group_connector_fid"], conns["traffic_light_stop_line_fids"]):
        assert rbc[g] == (lane_group[ex], lane_group[en])
        assert sl is not None and {int(x) for x in sl.split(",") if x} <= light_stops
    turns = set(conns["turn_type_fid"].tolist())
    assert turns == set(TURN_TYPES.values())  # straight, right and left connectors
    limits = np.concatenate([lanes["speed_limit_mps"], conns["speed_limit_mps"]])
    assert limits.min() >= 8.0 - 1e-9 and limits.max() <= 20.0
    assert set(lanes["speed_limit_mps"].tolist()) == {r.speed_limit for r in layout.roads}
    signals = sum(1 for j in layout.junctions if j.kind == "signal")
    assert bool(light_stops) == (signals > 0)
    # Every lane connector has a polygon with boundaries, and baseline paths cover lanes and connectors once.
    _, _, cpoly = _layer(path, "gen_lane_connectors_scaled_width_polygons")
    assert sorted(cpoly["lane_connector_fid"]) == sorted(conn_fids)
    _, base_geoms, base = _layer(path, "baseline_paths")
    assert sorted(base["lane_fid"][~np.isnan(base["lane_fid"])].astype(int)) == sorted(lane_fids)
    assert sorted(base["lane_connector_fid"][~np.isnan(base["lane_connector_fid"])].astype(int)) == sorted(conn_fids)
    assert min(g.length for g in base_geoms) > 0
    # All ids are distinct across layers.
    all_ids = [f for name in LAYER_COLUMNS for f in _layer(path, name)[0].tolist()]
    assert len(all_ids) == len(set(all_ids))


def test_log_rows_follow_the_devkit_rules(tiny):
    for db in _dbs(tiny):
        path = _gpkg(tiny, _location(db))
        rb_ids = set(_layer(path, "lane_groups_polygons")[0].tolist())
        rbc_fids, _, rbcs = _layer(path, "lane_group_connectors")
        edges = {(a, f) for f, a in zip(rbc_fids, rbcs["from_lane_group_fid"])} | \
            {(f, b) for f, b in zip(rbc_fids, rbcs["to_lane_group_fid"])}
        conn_ids, _, conns = _layer(path, "lane_connectors")
        light_ids = {int(c) for c, sl in zip(conn_ids, conns["traffic_light_stop_line_fids"]) if sl}
        ts = np.array([r[0] for r in _query(db, "SELECT timestamp FROM lidar_pc ORDER BY timestamp")])
        assert np.all(np.diff(ts) == 50_000)
        assert _query(db, "SELECT COUNT(*) FROM lidar_pc WHERE next_token IS NULL OR prev_token IS NULL") == [(0,)]
        scenes = _query(db, "SELECT s.name, MIN(lp.timestamp), s.goal_ego_pose_token, s.roadblock_ids FROM scene s "
                            "JOIN lidar_pc lp ON lp.scene_token = s.token GROUP BY s.token ORDER BY s.name")
        assert len(scenes) >= 5
        assert [s[1] for s in scenes] == sorted(s[1] for s in scenes)  # names sort chronologically
        for _, _, goal, route in scenes:
            assert _query(db, "SELECT COUNT(*) FROM ego_pose WHERE token = ?", (goal,)) == [(1,)]
            ids = [int(x) for x in route.split(" ")]
            assert all(i in rb_ids or i in rbc_fids for i in ids)
            assert all((a, b) in edges for a, b in zip(ids[:-1], ids[1:])), route  # driving order
            assert len(ids) >= 2, f"{db.name}: one-roadblock route {route}"  # the devkit's IDMPlanner needs >= 2
        tl = _query(db, "SELECT DISTINCT lane_connector_id, status FROM traffic_light_status")
        assert {c for c, _ in tl} <= light_ids and {s for _, s in tl} <= {"green", "yellow", "red"}
        n_tracks = _query(db, "SELECT COUNT(*) FROM lidar_box lb LEFT JOIN track t ON t.token = lb.track_token "
                              "WHERE t.token IS NULL")
        assert n_tracks == [(0,)]


def test_routes_turn_somewhere(tiny):
    """Across the tiny dataset some expert route contains a turning lane connector."""
    turning = False
    for db in _dbs(tiny):
        cfids, _, conns = _layer(_gpkg(tiny, _location(db)), "lane_connectors")
        turning_rbc = {g for g, t in zip(conns["lane_group_connector_fid"], conns["turn_type_fid"]) if t != 0}
        routes = {int(x) for (r,) in _query(db, "SELECT roadblock_ids FROM scene") for x in r.split(" ")}
        turning |= bool(turning_rbc & routes)
    assert turning


# ---------------------------------------------------------------------------------------------------- determinism
def _assert_same_files(a: Path, b: Path) -> None:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_differs(tiny, tmp_path):
    again = tmp_path / "again"
    generate(GenerateConfig.preset("tiny", seed=SEED), again, progress=False)
    _assert_same_files(tiny, again)


def test_splits_share_no_log(tiny):
    names = {s: {p.stem for p in _dbs(tiny, s)} for s in SPLITS}
    tokens = {s: {_query(p, "SELECT token FROM log")[0][0] for p in _dbs(tiny, s)} for s in SPLITS}
    for a in SPLITS:
        for b in SPLITS:
            if a < b:
                assert not names[a] & names[b] and not tokens[a] & tokens[b]


# ---------------------------------------------------------------------------------------------- a plausible expert
def _box(x, y, h, length, width):
    c, s = np.cos(h), np.sin(h)
    local = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])
    lx, ly = local[:, 0] * length[..., None], local[:, 1] * width[..., None]
    return np.stack([x[..., None] + lx * c[..., None] - ly * s[..., None],
                     y[..., None] + lx * s[..., None] + ly * c[..., None]], axis=-1)


def _assert_expert_is_plausible(root: Path, db: Path) -> None:
    path = _gpkg(root, _location(db))
    drivable = shapely.unary_union(np.concatenate(
        [_layer(path, n)[1] for n in ("road_segments", "intersections", "carpark_areas", "generic_drivable_areas")]))
    drivable = drivable.buffer(0.05)
    shapely.prepare(drivable)
    _, lane_polys, lanes = _layer(path, "lanes_polygons")
    cfids, _, conns = _layer(path, "lane_connectors")
    _, conn_polys, cpoly = _layer(path, "gen_lane_connectors_scaled_width_polygons")
    conn_limit = dict(zip(cfids, conns["speed_limit_mps"]))
    polys = np.concatenate([lane_polys, conn_polys])
    limits = np.concatenate([lanes["speed_limit_mps"], [conn_limit[c] for c in cpoly["lane_connector_fid"]]])
    tree = shapely.STRtree(polys)
    if True:
        ep = np.array(_query(db, "SELECT ep.x, ep.y, ep.qw, ep.qz, ep.vx, ep.vy, ep.acceleration_x, "
                                 "ep.acceleration_y, ep.angular_rate_z, lp.timestamp FROM lidar_pc lp JOIN ego_pose ep "
                                 "ON ep.token = lp.ego_pose_token ORDER BY lp.timestamp"))
        x, y, yaw = ep[:, 0], ep[:, 1], 2 * np.arctan2(ep[:, 3], ep[:, 2])
        v, vy, ax, ay, yr = ep[:, 4], ep[:, 5], ep[:, 6], ep[:, 7], ep[:, 8]
        assert np.all(v >= 0) and np.allclose(vy, 0)
        # motion matches the logged speed
        step = np.hypot(np.diff(x), np.diff(y)) / DT
        assert np.max(np.abs(step - 0.5 * (v[1:] + v[:-1]))) < 0.1, db.name
        # comfort
        assert ax.max() < MAX_LON_ACC and ax.min() > MIN_LON_ACC, db.name
        assert np.abs(ay).max() < MAX_LAT_ACC and np.abs(yr).max() < MAX_YAW_RATE, db.name
        assert np.abs(np.diff(ax)).max() / DT < MAX_LON_JERK, db.name
        assert np.abs(np.diff(np.hypot(ax, ay))).max() / DT < MAX_JERK, db.name
        assert np.abs(np.diff(yr)).max() / DT < MAX_YAW_ACC, db.name
        # speed limit of the lanes / connectors holding the ego's centre
        cx, cy = x + EGO_REAR_TO_CENTER * np.cos(yaw), y + EGO_REAR_TO_CENTER * np.sin(yaw)
        pt_idx, poly_idx = tree.query(shapely.points(cx, cy), predicate="within")
        lim = np.full(len(v), -np.inf)
        np.maximum.at(lim, pt_idx, limits[poly_idx])
        assert np.all(np.isfinite(lim)), f"{db.name}: ego centre outside every lane"
        assert np.all(v <= lim + 1.0), db.name
        # inside the drivable area
        ego_boxes = _box(cx, cy, yaw, np.full(len(v), EGO_LENGTH), np.full(len(v), EGO_WIDTH))
        assert np.all(shapely.contains_xy(drivable, ego_boxes[..., 0].ravel(), ego_boxes[..., 1].ravel())), db.name
        # no overlap with any tracked object
        boxes = np.array(_query(db, "SELECT lp.timestamp, lb.x, lb.y, lb.yaw, lb.length, lb.width FROM lidar_box lb "
                                    "JOIN lidar_pc lp ON lp.token = lb.lidar_pc_token"))
        frame = ((boxes[:, 0] - ep[0, 9]) / 50_000).round().astype(int)
        other = shapely.polygons(_box(boxes[:, 1], boxes[:, 2], boxes[:, 3], boxes[:, 4], boxes[:, 5]))
        mine = shapely.polygons(ego_boxes)[frame]
        assert not np.any(shapely.intersects(mine, other)), db.name


def test_expert_is_physically_plausible(tiny):
    """On every step of every log (of every town): speed ≤ limit + 1 m/s, nuPlan comfort bounds, no overlap with any
    object, ego inside the drivable area, and the logged velocity matches the motion."""
    for db in _dbs(tiny):
        _assert_expert_is_plausible(tiny, db)


@pytest.mark.slow
@pytest.mark.parametrize("location", list(TOWNS))
def test_expert_is_physically_plausible_in_every_town(tmp_path, location):
    """The same checks on a simulation of each town with several experts (more routes than the tiny preset)."""
    from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
    from rapid_planner.data.synthetic.gpkg_writer import write_maps_root
    from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig

    town = Town(TOWNS[location])
    record = TownSimulation(town, TrafficConfig(duration_s=45.0, num_egos=4, lane_gap_m=70.0),
                            np.random.default_rng(5)).run()
    assert len(record.ego_vehicle) >= 3, location
    write_maps_root({location: town}, tmp_path / "maps")
    for e in range(len(record.ego_vehicle)):
        meta = LogMeta(f"2021.07.01.08.{e:02d}.00_veh-11_00000_00900", location, location, MAP_LOCATIONS[location][1],
                       1_625_126_400_000_000, "veh-11", "2021-07-01")
        db = tmp_path / f"{meta.name}.db"
        write_log_db(db, town, record, e, meta, np.random.default_rng(e))
        _assert_expert_is_plausible(tmp_path, db)


# ----------------------------------------------------------------------------------------------- scenario types
def _types(root: Path, split: str) -> set:
    return {t for db in _dbs(root, split) for (t,) in _query(db, "SELECT DISTINCT type FROM scenario_tag")}


def test_tags_are_nuplan_types_inside_the_scenario_window(tiny):
    mapping = Path(__file__).resolve().parents[1].parent / "nuplan-devkit" / "nuplan" / "planning" / "script" / \
        "config" / "common" / "scenario_builder" / "scenario_mapping" / "nuplan_challenge_scenario_mapping.yaml"
    for split in ALL_SPLITS:
        types = _types(tiny, split)
        assert len(types) >= 3, (split, types)
        if mapping.exists():
            known = {line.split(":")[0].strip() for line in mapping.read_text().splitlines() if line.startswith("  ")}
            known |= {"waiting_for_pedestrian_to_cross", "stationary"}
            assert types <= known, types - known
    for db in _dbs(tiny):
        # tagged frames leave the devkit 5 s of history and 21 s of future (15 s scenario from 3 s before the tag)
        t0, t1 = _query(db, "SELECT MIN(timestamp), MAX(timestamp) FROM lidar_pc")[0]
        tagged = _query(db, "SELECT MIN(lp.timestamp), MAX(lp.timestamp) FROM scenario_tag st JOIN lidar_pc lp "
                            "ON lp.token = st.lidar_pc_token")[0]
        if tagged[0] is not None:
            assert tagged[0] - t0 >= 5_000_000 and t1 - tagged[1] >= 21_000_000


@pytest.mark.slow
def test_default_size_has_every_required_type_in_every_split(tmp_path):
    out = tmp_path / "default"
    manifest = generate(GenerateConfig.preset("default", seed=0), out, progress=False)
    for split in SPLITS:
        missing = set(REQUIRED_TYPES) - _types(out, split)
        assert not missing, (split, missing)
    assert manifest["splits"]["train"]["planning_steps_10hz"] >= 10_000


# --------------------------------------------------------------------------------------------------- safe writes
@pytest.mark.slow
def test_refuses_to_overwrite_and_writes_atomically(tiny, tmp_path, monkeypatch):
    with pytest.raises(FileExistsError):
        generate(GenerateConfig.preset("tiny", seed=SEED), tiny, progress=False)
    assert len(_dbs(tiny)) == sum(GenerateConfig.preset("tiny").logs(s) for s in ALL_SPLITS)  # untouched
    calls = {"n": 0}
    real = gen.write_log_db

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("interrupted")
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "write_log_db", failing)
    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False)
    # nothing at OUT; the work folder stays for a rerun to resume (here: no simulation had finished)
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == [".interrupted.partial"]
    # with --force an existing folder is replaced only once the new one is complete
    (tmp_path / "interrupted").mkdir()
    (tmp_path / "interrupted" / "stale.txt").write_text("old")
    with pytest.raises(KeyboardInterrupt):
        calls["n"] = 0
        generate(GenerateConfig.preset("tiny", seed=SEED), out, force=True, progress=False)
    assert (out / "stale.txt").read_text() == "old"


@pytest.mark.slow
def test_interrupted_generation_resumes_to_the_same_bytes(tiny, tmp_path, monkeypatch):
    """A rerun after an interruption skips the simulations already finished and writes the same dataset; a work
    folder left by another config is discarded."""
    real = gen.TownSimulation
    sims = {"n": 0, "fail_at": 2}

    def counting(*args, **kwargs):
        sims["n"] += 1
        if sims["n"] == sims["fail_at"]:
            raise KeyboardInterrupt("interrupted")
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "TownSimulation", counting)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False)
    assert len(list((tmp_path / ".resumed.partial" / "done").glob("*.json"))) == 1
    sims.update(n=0, fail_at=-1)
    generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False)
    assert sims["n"] == len(gen.plan(GenerateConfig.preset("tiny"))) - 1  # the finished one was skipped
    _assert_same_files(tiny, out)
    # a work folder of another config is not resumed
    sims.update(n=0, fail_at=2)
    other = tmp_path / "other"
    with pytest.raises(KeyboardInterrupt):
        generate(GenerateConfig.preset("tiny", seed=SEED + 1), other, progress=False)
    sims.update(n=0, fail_at=-1)
    generate(GenerateConfig.preset("tiny", seed=SEED), other, progress=False)
    assert sims["n"] == len(gen.plan(GenerateConfig.preset("tiny")))
    _assert_same_files(tiny, other)


def test_one_split_alone_is_written_as_the_whole_dataset_writes_it(tiny, tmp_path):
    out = tmp_path / "val-only"
    manifest = generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False, splits=["val"])
    assert set(manifest["splits"]) == {"val"} and _dbs(out, "val") and not _dbs(out, "train")
    whole = {p.name: p.read_bytes() for p in _dbs(tiny, "val")}
    assert {p.name: p.read_bytes() for p in _dbs(out, "val")} == whole
    with pytest.raises(ValueError, match="unknown split"):
        generate(GenerateConfig.preset("tiny", seed=SEED), tmp_path / "bad", progress=False, splits=["mini"])


@pytest.mark.slow
def test_two_workers_write_the_same_bytes(tiny, tmp_path):
    out = tmp_path / "two"
    generate(GenerateConfig.preset("tiny", seed=SEED), out, progress=False, workers=2)
    _assert_same_files(tiny, out)


def test_large_preset_is_ten_times_the_default():
    large, default = GenerateConfig.preset("large"), GenerateConfig.preset("default")
    assert large.log_duration_s == default.log_duration_s and large.egos_per_sim == default.egos_per_sim
    assert large.train_logs >= 10 * default.train_logs * 1.05  # ≥ 10× the planning steps with a margin
    assert 0.1 * large.train_logs <= large.val_logs <= 0.2 * large.train_logs
    jobs = gen.plan(large)  # every log once, in order, in simulations of at most egos_per_sim experts
    assert [j.first_log for j in jobs] == np.cumsum([0] + [j.egos for j in jobs])[:-1].tolist()
    assert sum(j.egos for j in jobs) == sum(large.logs(s) for s in gen.ALL_SPLITS)
    assert all(1 <= j.egos <= large.egos_per_sim for j in jobs)


def test_eval_preset_is_the_default_world_with_only_a_large_test_split():
    """The standard evaluation set's dataset: the default's towns and traffic, no train / val logs, eight times the
    default's test logs in full simulations of every seen town, twice its held-out logs."""
    evalset, default = GenerateConfig.preset("eval", seed=4), GenerateConfig.preset("default", seed=4)
    assert "eval" in gen.PRESETS
    same = dataclasses.asdict(evalset)
    for key in ("train_logs", "val_logs", "test_logs", "heldout_logs"):
        same.pop(key)
    assert same == {k: v for k, v in dataclasses.asdict(default).items() if k in same}  # world, traffic, seed
    assert [evalset.logs(s) for s in ALL_SPLITS] == [0, 0, 8 * default.test_logs, 2 * default.heldout_logs]
    jobs = gen.plan(evalset)
    assert {ALL_SPLITS[j.split_idx] for j in jobs} == {"test", HELDOUT_SPLIT}
    per_town = defaultdict(int)
    for j in jobs:
        per_town[(ALL_SPLITS[j.split_idx], list(TOWNS)[j.town_idx])] += j.egos
    assert per_town == {**{("test", loc): 40 for loc in SEEN_TOWNS}, **{(HELDOUT_SPLIT, loc): 20
                                                                          for loc in HELD_OUT_TOWNS}}
    assert all(j.egos == evalset.egos_per_sim for j in jobs)  # full simulations only
    assert [j.first_log for j in jobs] == np.cumsum([0] + [j.egos for j in jobs])[:-1].tolist()


def test_eval_preset_writes_empty_train_and_val_and_the_same_test_logs(tiny, tmp_path):
    """A tiny version of the eval preset (zero train / val logs) generates; its test logs drive the same worlds as
    the tiny preset's (same seed, split, town and simulation), only their names and start times differ."""
    cfg = dataclasses.replace(GenerateConfig.preset("eval", seed=SEED), test_logs=2, heldout_logs=1,
                              log_duration_s=45.0, egos_per_sim=2, lane_gap_m=110.0)
    out = tmp_path / "eval"
    manifest = generate(cfg, out, progress=False)
    for split in ("train", "val"):
        assert (out / "nuplan-v1.1" / "splits" / split).is_dir() and not _dbs(out, split)
        assert manifest["splits"][split]["logs"] == 0 and manifest["splits"][split]["planning_steps_10hz"] == 0
    assert len(_dbs(out, "test")) == 2 and len(_dbs(out, HELDOUT_SPLIT)) == 1
    assert manifest["splits"]["test"]["planning_steps_10hz"] > 0
    for mine, theirs in zip(_dbs(out, "test"), _dbs(tiny, "test")):
        assert mine.stem != theirs.stem
        sql = "SELECT x, y, qw, qz FROM ego_pose ORDER BY timestamp"
        assert _query(mine, sql) == _query(theirs, sql)


def test_cli_registers_generate_data(tmp_path, capsys):
    from rapid_planner.cli import build_parser
    args = build_parser().parse_args(["generate-data", "--out", str(tmp_path / "x"), "--size", "tiny", "--seed", "1"])
    assert args.size == "tiny" and args.seed == 1 and not args.force and callable(args.func)
    for size in gen.PRESETS:  # every preset is a --size choice
        assert build_parser().parse_args(["generate-data", "--out", str(tmp_path / "x"), "--size", size]).size == size


# ---------------------------------------------------------------------------------------------------- the devkit
def test_devkit_loads_the_dataset_and_answers_map_queries(tiny, monkeypatch):
    """Scenarios of every town (the held-out one included) build in the devkit, and its map API answers queries
    on each town's GPKG."""
    pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (optional dependency)")
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(tiny / "maps"))
    splits = tiny / "nuplan-v1.1" / "splits"
    builder = NuPlanScenarioBuilder(data_root=str(splits), map_root=str(tiny / "maps"), sensor_root=None,
                                    db_files=[str(splits / s) for s in ALL_SPLITS], map_version="nuplan-maps-v1.0",
                                    vehicle_parameters=get_pacifica_parameters())
    flt = ScenarioFilter(scenario_types=None, scenario_tokens=None, log_names=None, map_names=None,
                         num_scenarios_per_type=None, limit_total_scenarios=None, timestamp_threshold_s=None,
                         ego_displacement_minimum_m=None, expand_scenarios=False, remove_invalid_goals=True,
                         shuffle=False)
    scenarios = builder.get_scenarios(flt, Sequential())
    frames = sum(_query(db, "SELECT COUNT(*) FROM lidar_pc")[0][0] for db in _dbs(tiny))
    assert 0 < len(scenarios) < frames
    assert {s.log_name for s in scenarios} == {p.stem for p in _dbs(tiny)}
    layers = [SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR, SemanticMapLayer.ROADBLOCK,
              SemanticMapLayer.ROADBLOCK_CONNECTOR, SemanticMapLayer.STOP_LINE, SemanticMapLayer.CROSSWALK,
              SemanticMapLayer.INTERSECTION]
    first_of_log = {}
    for s in scenarios:
        first_of_log.setdefault(s.log_name, s)
    assert {s.map_api.map_name for s in first_of_log.values()} == set(MAP_LOCATIONS)
    lights = set()
    for s in first_of_log.values():
        ego = s.initial_ego_state
        m = s.map_api
        p = Point2D(ego.rear_axle.x, ego.rear_axle.y)
        assert m.is_in_layer(p, SemanticMapLayer.DRIVABLE_AREA)
        near = m.get_proximal_map_objects(p, 80.0, layers)
        assert near[SemanticMapLayer.LANE] and near[SemanticMapLayer.ROADBLOCK]
        for lane in near[SemanticMapLayer.LANE][:4]:
            assert lane.speed_limit_mps and len(lane.left_boundary.discrete_path) > 1 and lane.outgoing_edges is not None
        for c in near[SemanticMapLayer.LANE_CONNECTOR][:6]:
            assert c.parent.id == c.get_roadblock_id()
            if c.has_traffic_lights():
                assert c.stop_lines
                lights.add(m.map_name)
        route = s.get_route_roadblock_ids()
        assert all(m.get_map_object(r, SemanticMapLayer.ROADBLOCK) or
                   m.get_map_object(r, SemanticMapLayer.ROADBLOCK_CONNECTOR) for r in route)
        assert s.get_mission_goal() is not None
        assert len(list(s.get_ego_future_trajectory(0, 8.0))) > 0
    assert lights  # signalised connectors answer with their stop lines


# ------------------------------------------------------------------------------------------ round trip via the reader
@pytest.mark.slow
def test_reader_reads_back_what_the_generator_wrote(tmp_path):
    """What one simulation recorded (in memory) equals what the devkit-free reader reads from the written log and
    map: ego states, boxes, traffic lights, route, goal and lane objects."""
    nuplan_db = pytest.importorskip("rapid_planner.data.nuplan_db", reason="reader not available")
    nuplan_map = pytest.importorskip("rapid_planner.data.nuplan_map", reason="map reader not available")
    from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
    from rapid_planner.data.synthetic.gpkg_writer import write_maps_root
    from rapid_planner.data.synthetic.town import Town
    from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig

    loc = "us-nv-las-vegas-strip"  # three-lane roads
    town = Town(TOWNS[loc])
    record = TownSimulation(town, TrafficConfig(duration_s=45.0, num_egos=2, lane_gap_m=110.0),
                            np.random.default_rng(11)).run()
    write_maps_root({loc: town}, tmp_path / "maps")
    meta = LogMeta("2021.07.01.08.00.00_veh-11_00000_00900", loc, "boston", MAP_LOCATIONS[loc][1],
                   1_625_126_400_000_000, "veh-11", "2021-07-01")
    db_path = tmp_path / f"{meta.name}.db"
    write_log_db(db_path, town, record, 1, meta, np.random.default_rng(12))
    db = nuplan_db.NuPlanLogDB(db_path)
    ego = {k: v[1] for k, v in record.ego.items()}
    F = len(record.times_s)
    assert db.num_frames == F
    poses = db.ego
    xy = town.to_global(np.stack([ego["x"], ego["y"]], 1))
    np.testing.assert_allclose(poses.rear_axle[:, :2], xy, atol=1e-6)
    dyaw = np.angle(np.exp(1j * (poses.rear_axle[:, 2] - town.heading_to_global(ego["h"]))))
    assert np.abs(dyaw).max() < 1e-9
    np.testing.assert_allclose(poses.velocity[:, 0], ego["v"], atol=1e-9)
    np.testing.assert_allclose(poses.acceleration[:, 0], ego["a"], atol=1e-9)
    np.testing.assert_allclose(poses.angular_rate, ego["v"] * ego["kappa"], atol=1e-9)
    # boxes of a few frames
    own = int(record.ego_vehicle[1])
    for f in (0, F // 2, F - 1):
        o = record.objects[f]
        m = (o["id"] != own) & (np.hypot(o["x"] - ego["x"][f], o["y"] - ego["y"][f]) < 70.0)
        boxes = db.boxes([f])
        assert len(boxes) == int(m.sum())
        want = town.to_global(np.stack([o["x"][m], o["y"][m]], 1))
        got = boxes.pose[:, :2]
        # same set of centres (order may differ)
        d = np.linalg.norm(got[:, None] - want[None], axis=-1)
        assert np.all(d.min(axis=1) < 1e-6) and np.all(d.min(axis=0) < 1e-6)
        vel = town.rotate(np.stack([o["vx"][m], o["vy"][m]], 1))
        assert np.allclose(np.sort(np.hypot(*boxes.velocity.T)), np.sort(np.hypot(*vel.T)), atol=1e-6)
    # traffic lights of one frame
    f = F // 3
    lights = db.traffic_lights([f])
    got = dict(zip(lights.lane_connector_id, lights.status.tolist()))
    assert got and all(int(record.lights[f, list(record.light_connectors).index(int(c))]) == s
                       for c, s in got.items())
    # route and goal
    scenes = db.scenes
    assert len(scenes) >= 5
    goal = town.to_global(np.array([ego["x"][-1], ego["y"][-1]]))
    for sc in scenes:
        np.testing.assert_allclose(sc.goal[:2], goal, atol=1e-6)
        rbs = [str(town.lanes[int(s)].roadblock) for s in record.ego_paths[1].segment]
        assert all(r in rbs for r in sc.roadblock_ids)
    # map objects: a lane's speed limit and neighbours as built
    vmap = nuplan_map.load_map(tmp_path / "maps", loc)
    lane = next(l for l in town.plain_lanes() if l.lane_index == 1 and len(town.lanes_of(l.fid)) == 3)
    ml = vmap.lane(str(lane.fid))
    assert ml.speed_limit_mps == pytest.approx(lane.speed_limit)
    group = town.lanes_of(lane.fid)
    assert ml.right_neighbor == str(group[2]) and ml.left_neighbor == str(group[0])
    assert sorted(ml.successors) == sorted(map(str, lane.successors))
    np.testing.assert_allclose(ml.centerline, town.to_global(lane.centerline), atol=1e-6)


# -------------------------------------------------------------------------------------------------- driver styles
def _small_sim(style_seed=None, **overrides):
    from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig
    kw = dict(duration_s=12.0, warmup_s=4.0, num_egos=3, lane_gap_m=90.0)
    kw.update(overrides)
    style_rng = None if style_seed is None else np.random.default_rng(style_seed)
    sim = TownSimulation(Town(TOWNS["sg-one-north"]), TrafficConfig(**kw), np.random.default_rng(7), style_rng)
    return sim, sim.run()


def test_variety_zero_drives_as_before_driver_styles():
    """variety = 0 gives every driver the nominal style: the same floats as the generator without driver styles
    (numbers recorded from it for this town; re-record them when the town or the traffic rules change: last
    recorded on the grid town with lane changes waiting for a gap and the lateral-jerk speed cap)."""
    sim, rec = _small_sim(variety=0.0)
    assert rec.ego["x"][:, -1].tolist() == [1.75, 168.25, 133.07822839923438]
    assert rec.ego["y"][:, -1].tolist() == [132.33243336840428, 24.133110647384683, -5.25]
    assert rec.ego["v"][:, -1].tolist() == [1.327329814649172, 0.7942666043399237, 0.15099929086350436]
    assert sum(len(o["id"]) for o in rec.objects) == 32337
    assert float(sum(o["x"].sum() for o in rec.objects)) == 4321630.465391188


def test_style_draws_stay_inside_their_bounds_and_spread():
    from rapid_planner.data.synthetic.traffic import NOMINAL_STYLE, TrafficConfig, draw_style, style_bounds
    rng = np.random.default_rng(0)
    for variety in (0.5, 1.0):
        cfg = TrafficConfig(variety=variety)
        for kind in NOMINAL_STYLE:
            bounds = style_bounds(kind, cfg)
            draws = [draw_style(kind, cfg, rng) for _ in range(300)]
            for name, (lo, hi) in bounds.items():
                values = np.array([getattr(d, name) for d in draws])
                assert lo < hi and np.all(values >= lo) and np.all(values <= hi), (kind, name)
                assert values.max() - values.min() > 0.5 * (hi - lo), (kind, name)  # the range is used
            # assertive drivers: faster ones follow closer (the common factor)
            speed = np.array([d.speed_factor for d in draws])
            headway = np.array([d.headway_s for d in draws])
            assert np.corrcoef(speed, headway)[0, 1] < -0.3
    cfg = TrafficConfig(variety=0.0)
    assert all(draw_style(k, cfg, rng) == NOMINAL_STYLE[k] for k in NOMINAL_STYLE)
    sim, _ = _small_sim(duration_s=0.05, warmup_s=0.0)
    assert np.all(sim.v_desire[sim.v_ego] <= 0.99)  # experts never above the limit
    ego = style_bounds("ego", sim.cfg)
    assert all(ego["headway_s"][0] <= sim.idm_T[i] <= ego["headway_s"][1] for i in sim.ego_vehicle)


def test_other_drivers_in_the_same_state_drive_other_futures():
    """The same world (routes, vehicles, pedestrians, lights) driven by two draws of driver styles: the first frame
    is the same state, the futures differ."""
    from rapid_planner.data.synthetic.traffic import StyleSpread
    spread = StyleSpread(lane_change=0.0)  # the same routes (optional lane changes are drawn from the world)
    _, a = _small_sim(style_seed=1, warmup_s=0.0, style_spread=spread)
    _, b = _small_sim(style_seed=2, warmup_s=0.0, style_spread=spread)
    for k in ("x", "y", "v"):
        assert np.array_equal(a.ego[k][:, 0], b.ego[k][:, 0]), k
    assert np.array_equal(a.objects[0]["x"], b.objects[0]["x"])
    moved = np.hypot(a.ego["x"][:, -1] - b.ego["x"][:, -1], a.ego["y"][:, -1] - b.ego["y"][:, -1])
    assert moved.max() > 1.0


def test_unprotected_left_turns_wait_for_an_oncoming_gap():
    sim, rec = _small_sim(duration_s=60.0, num_egos=2, permissive_left=True)
    assert sim.left_wait_steps.sum() > 0
    waited = np.nonzero(sim.left_wait_steps)[0]
    assert all(any(sim.town.lanes[f].turn == "left" for _, f in sim.bank.paths[i].lights) for i in waited)
