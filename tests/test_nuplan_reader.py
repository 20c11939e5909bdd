"""Log DB reader and scenario listing against the official_features dataset (real nuPlan format), and bad input."""
from __future__ import annotations

import json
import sqlite3
from collections import Counter

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.nuplan_db import NuPlanLogDB, find_log_files, quaternion_yaw
from rapid_planner.data.scenarios import ScenarioFilter, list_scenarios, scenario_rows


@pytest.fixture(scope="module")
def log_files():
    return find_log_files(require_path(OFFICIAL_FEATURES / "data"), "mini")


@pytest.fixture(scope="module")
def manifest():
    return json.loads(require_path(OFFICIAL_FEATURES / "official_features_manifest.json").read_text())


def _kept_frames(path) -> dict:
    """Independent count (plain sqlite) of lidar_pcs in scenes 3..n-2 by name whose goal pose exists."""
    conn = sqlite3.connect(str(path))
    scenes = conn.execute("SELECT token, name, goal_ego_pose_token FROM scene ORDER BY name").fetchall()
    kept = {bytes(t) for t, _, g in scenes[2:-2]
            if conn.execute("SELECT 1 FROM ego_pose WHERE token = ?", (g,)).fetchone()}
    frames = conn.execute("SELECT token, scene_token FROM lidar_pc").fetchall()
    return {bytes(t).hex() for t, s in frames if bytes(s) in kept}


def test_listing_keeps_every_frame_of_the_middle_scenes(log_files):
    scenarios = list_scenarios(log_files)
    expected = set().union(*(_kept_frames(path) for path in log_files))
    assert {s.token for s in scenarios} == expected
    assert [s.token for s in scenarios] == sorted(s.token for s in scenarios)
    conn = sqlite3.connect(str(log_files[0]))
    tagged = {bytes(t).hex(): typ for t, typ in conn.execute("SELECT lidar_pc_token, type FROM scenario_tag")}
    by_token = {s.token: s for s in scenarios}
    for token, tag in tagged.items():
        if token in by_token:
            assert by_token[token].scenario_type == tag
    assert all(s.scenario_type == "unknown" for s in scenarios if s.token not in tagged and s.log_path == str(log_files[0]))


def test_listing_matches_the_fixture_scenarios(log_files, manifest):
    scenarios = {s.token: s for s in list_scenarios(log_files)}
    assert len(scenarios) == manifest["config"]["n_candidate_scenarios"]
    for case in manifest["cases"]:
        ref = scenarios[case["scenario_token"]]
        assert ref.scenario_type == case["scenario_type"]
        assert ref.log_name == case["log_name"] and ref.map_name == case["map_name"]
        db = NuPlanLogDB(ref.log_path)
        rows, interval = scenario_rows(db, ref)
        assert len(rows) == case["scenario_num_iterations"]
        assert interval == pytest.approx(case["database_interval_s"])
        assert db.frame_tokens[rows[case["iteration"]]] == case["lidar_pc_token"]
        assert db.frame_tokens[rows[0]] == case["scenario_iteration0_lidar_pc_token"]


def test_filters(log_files):
    everything = list_scenarios(log_files)
    types = Counter(s.scenario_type for s in everything)
    tagged = [t for t in types if t != "unknown"]
    only = list_scenarios(log_files, ScenarioFilter(scenario_types=tagged[:2]))
    assert sorted(s.scenario_type for s in only) == sorted(tagged[:2])
    per_type = list_scenarios(log_files, ScenarioFilter(num_scenarios_per_type=3))
    assert Counter(s.scenario_type for s in per_type) == {t: min(3, n) for t, n in types.items()}
    log = log_files[1].stem
    assert {s.log_name for s in list_scenarios(log_files, ScenarioFilter(log_names=[log]))} == {log}
    tokens = [everything[5].token, everything[100].token]
    assert [s.token for s in list_scenarios(log_files, ScenarioFilter(scenario_tokens=tokens))] == sorted(tokens)
    assert list_scenarios(log_files, ScenarioFilter(map_names=["sg-one-north"])) == []
    limited = list_scenarios(log_files, ScenarioFilter(limit_total_scenarios=10))
    assert len(limited) == 10 and set(tagged) <= {s.scenario_type for s in limited}  # 'unknown' goes first
    a = list_scenarios(log_files, ScenarioFilter(num_scenarios_per_type=5, shuffle=True, seed=3))
    b = list_scenarios(log_files, ScenarioFilter(num_scenarios_per_type=5, shuffle=True, seed=3))
    c = list_scenarios(log_files, ScenarioFilter(num_scenarios_per_type=5, shuffle=True, seed=4))
    assert a == b and a != c
    thinned = list_scenarios(log_files, ScenarioFilter(timestamp_threshold_s=5.0))
    unknown_times = sorted(s.timestamp_us for s in thinned if s.scenario_type == "unknown" and s.log_name == log)
    assert np.all(np.diff(unknown_times) >= 5_000_000)


def test_db_tables_match_plain_sqlite(log_files):
    db = NuPlanLogDB(log_files[0])
    conn = sqlite3.connect(str(log_files[0]))
    rows = conn.execute("SELECT lp.token, lp.timestamp, ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, ep.vx "
                        "FROM lidar_pc lp JOIN ego_pose ep ON ep.token = lp.ego_pose_token").fetchall()
    for token, ts, x, y, qw, qx, qy, qz, vx in rows[::97]:
        frame = db.frame_of(bytes(token).hex())
        assert db.timestamps_us[frame] == ts
        assert db.ego.rear_axle[frame, :2].tolist() == [x, y]
        assert db.ego.rear_axle[frame, 2] == pytest.approx(float(quaternion_yaw(qw, qx, qy, qz)), abs=1e-12)
        assert db.ego.velocity[frame, 0] == vx
    assert np.all(np.diff(db.timestamps_us) == 50_000)
    frame = db.num_frames // 2
    boxes = db.boxes([frame])
    expected = conn.execute("SELECT lb.x, lb.y, lb.yaw FROM lidar_box lb WHERE lb.lidar_pc_token = ?",
                            (bytes.fromhex(db.frame_tokens[frame]),)).fetchall()
    assert sorted(map(tuple, boxes.pose.tolist())) == sorted(expected)
    lights = db.traffic_lights([frame])
    expected = conn.execute("SELECT lane_connector_id, status FROM traffic_light_status WHERE lidar_pc_token = ?",
                            (bytes.fromhex(db.frame_tokens[frame]),)).fetchall()
    names = {0: "green", 1: "yellow", 2: "red"}
    assert sorted(zip(lights.lane_connector_id, [names[s] for s in lights.status.tolist()])) == \
        sorted((str(i), s) for i, s in expected)


def test_quaternion_yaw_roundtrip():
    yaw = np.linspace(-3.1, 3.1, 13)
    got = quaternion_yaw(np.cos(yaw / 2) * 2.0, np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2) * 2.0)
    np.testing.assert_allclose(got, yaw, atol=1e-12)


# ----------------------------------------------------------------------------------------------------- bad input
def test_missing_db(tmp_path):
    with pytest.raises(NuPlanDataError, match="does not exist") as info:
        NuPlanLogDB(tmp_path / "nope.db")
    assert "nope.db" in str(info.value)


def test_corrupt_db(tmp_path):
    path = tmp_path / "corrupt.db"
    path.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(NuPlanDataError, match="not a readable SQLite") as info:
        NuPlanLogDB(path)
    assert "corrupt.db" in str(info.value)


def test_db_without_required_tables(tmp_path):
    path = tmp_path / "empty.db"
    sqlite3.connect(str(path)).execute("CREATE TABLE log (token BLOB, map_version TEXT)").connection.commit()
    with pytest.raises(NuPlanDataError, match="missing table.*lidar_pc") as info:
        NuPlanLogDB(path)
    assert "empty.db" in str(info.value)


def test_db_table_lacking_a_column(tmp_path, log_files):
    path = tmp_path / "nocol.db"
    path.write_bytes(log_files[0].read_bytes())
    conn = sqlite3.connect(str(path))
    conn.execute("ALTER TABLE scene DROP COLUMN roadblock_ids")
    conn.commit()
    conn.close()
    with pytest.raises(NuPlanDataError, match="'scene' lacks column.*roadblock_ids"):
        NuPlanLogDB(path)


def test_unknown_token(log_files):
    db = NuPlanLogDB(log_files[0])
    with pytest.raises(NuPlanDataError, match="'00000000deadbeef' does not exist") as info:
        db.frame_of("00000000deadbeef")
    assert log_files[0].name in str(info.value)


def test_empty_log_folder(tmp_path):
    with pytest.raises(NuPlanDataError, match="no .db log files"):
        find_log_files(tmp_path)
    with pytest.raises(NuPlanDataError, match="does not exist"):
        find_log_files(tmp_path, "mini")
