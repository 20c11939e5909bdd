"""Write one expert ego of a simulation as a nuPlan log DB (sqlite, the schema of nuPlan v1.1 logs).

Facts of the format this honours (see the project's nuPlan-format note): 8-byte BLOB tokens; lidar_pc rows at uniform
20 Hz (50,000 µs); next/prev tokens of lidar_pc never NULL (self at the log ends); ego pose = rear axle with body-frame
velocity / acceleration; boxes, yaw and velocities global; scenes ordered by name; every scene has a valid
goal_ego_pose_token and a route (`roadblock_ids`, space separated, in driving order); `log.map_version` is the map
location.
"""
from __future__ import annotations

import pickle
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence

import numpy as np

from rapid_planner.data.synthetic.tags import ego_tags
from rapid_planner.data.synthetic.paths import Path as RoutePath
from rapid_planner.data.synthetic.town import Town
from rapid_planner.data.synthetic.traffic import CATEGORIES, SimRecord

SCHEMA = """
CREATE TABLE log (token BLOB NOT NULL PRIMARY KEY, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER,
  logfile VARCHAR(64), location VARCHAR(64), map_version VARCHAR(64));
CREATE TABLE lidar (token BLOB NOT NULL PRIMARY KEY, log_token BLOB NOT NULL, channel VARCHAR(64), model VARCHAR(64),
  translation BLOB, rotation BLOB);
CREATE TABLE ego_pose (token BLOB NOT NULL PRIMARY KEY, timestamp INTEGER, x FLOAT, y FLOAT, z FLOAT, qw FLOAT,
  qx FLOAT, qy FLOAT, qz FLOAT, vx FLOAT, vy FLOAT, vz FLOAT, acceleration_x FLOAT, acceleration_y FLOAT,
  acceleration_z FLOAT, angular_rate_x FLOAT, angular_rate_y FLOAT, angular_rate_z FLOAT, epsg INTEGER,
  log_token BLOB NOT NULL);
CREATE TABLE scene (token BLOB NOT NULL PRIMARY KEY, log_token BLOB NOT NULL, name TEXT, goal_ego_pose_token BLOB,
  roadblock_ids TEXT);
CREATE TABLE lidar_pc (token BLOB NOT NULL PRIMARY KEY, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
  lidar_token BLOB NOT NULL, scene_token BLOB, filename VARCHAR(128), timestamp INTEGER);
CREATE TABLE category (token BLOB NOT NULL PRIMARY KEY, name VARCHAR(64), description TEXT);
CREATE TABLE track (token BLOB NOT NULL PRIMARY KEY, category_token BLOB NOT NULL, width FLOAT, length FLOAT,
  height FLOAT);
CREATE TABLE lidar_box (token BLOB NOT NULL PRIMARY KEY, lidar_pc_token BLOB NOT NULL, track_token BLOB NOT NULL,
  next_token BLOB, prev_token BLOB, x FLOAT, y FLOAT, z FLOAT, width FLOAT, length FLOAT, height FLOAT, vx FLOAT,
  vy FLOAT, vz FLOAT, yaw FLOAT, confidence FLOAT);
CREATE TABLE traffic_light_status (token BLOB NOT NULL PRIMARY KEY, lidar_pc_token BLOB NOT NULL,
  lane_connector_id INTEGER, status VARCHAR(8));
CREATE TABLE scenario_tag (token BLOB NOT NULL PRIMARY KEY, lidar_pc_token BLOB NOT NULL, type TEXT,
  agent_track_token BLOB);
CREATE INDEX idx_lp_ts ON lidar_pc(timestamp);
CREATE INDEX idx_lb_lp ON lidar_box(lidar_pc_token);
CREATE INDEX idx_tl_lp ON traffic_light_status(lidar_pc_token);
"""
REQUIRED_TABLES = ["log", "lidar", "ego_pose", "scene", "lidar_pc", "category", "track", "lidar_box",
                   "traffic_light_status", "scenario_tag"]
STATUS_NAMES = ["green", "yellow", "red", "unknown"]
ROW_INTERVAL_US = 50_000


@dataclass
class LogMeta:
    """Identity of one log."""

    name: str  # log name = DB file stem
    location: str  # map location (= log.map_version)
    location_short: str  # log.location, e.g. las_vegas
    epsg: int  # map CRS
    start_us: int  # timestamp of the first lidar_pc
    vehicle: str  # log.vehicle_name
    date: str  # log.date


class _Tokens:
    """Unique random 8-byte tokens from a seeded generator."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.seen: set = set()

    def take(self, n: int) -> List[bytes]:
        out: List[bytes] = []
        while len(out) < n:
            raw = self.rng.bytes(8 * (n - len(out)))
            for k in range(0, len(raw), 8):
                t = raw[k:k + 8]
                if t not in self.seen:
                    self.seen.add(t)
                    out.append(t)
        return out


def scene_edges(num_frames: int, head_s: float = 2.5, tail_s: float = 15.0, middle_s: float = 10.0) -> List[int]:
    """Frame indices where scenes start, plus the end: two short head scenes (history for the first kept scene),
    middle scenes of `middle_s`, two tail scenes of `tail_s` (future for the last kept one). The devkit keeps all but
    the first two and last two scenes."""
    f = int(round(head_s * 20))
    tail = int(round(tail_s * 20))
    mid = int(round(middle_s * 20))
    edges = [0, f, 2 * f]
    end_mid = num_frames - 2 * tail
    if end_mid - edges[-1] < mid:
        raise ValueError(f"log of {num_frames} frames is too short for ≥ 5 scenes")
    while edges[-1] + 2 * mid <= end_mid:
        edges.append(edges[-1] + mid)
    edges += [end_mid, end_mid + tail, num_frames]
    return edges


def _route_roadblocks(town: Town, segments: Sequence[int]) -> List[int]:
    out: List[int] = []
    for s in segments:
        rb = town.lanes[int(s)].roadblock
        if not out or out[-1] != rb:
            out.append(rb)
    return out


def scene_route(town: Town, path: RoutePath, s0: float) -> List[int]:
    """A scene's route: the roadblocks and roadblock connectors of the expert's route in driving order, from the one
    under the ego at arc length `s0` to the route's end (which lies past the log's last pose, as a nuPlan mission
    goes on past its log).

    nuPlan routes span several roadblocks, and the devkit's IDM planner needs ≥ 2 (it looks for the ego in the first
    two). A scene that starts on the route's last roadblock (a map exit) therefore keeps the roadblock before it.
    """
    first = max(int(np.searchsorted(path.s, s0 + 1e-6, side="right")) - 1, 0)
    route = _route_roadblocks(town, path.segment[first:])
    if len(route) < 2:
        whole = _route_roadblocks(town, path.segment)
        route = whole[-2:]
    if len(route) < 2:
        raise ValueError(f"the expert route {path.sequence} spans one roadblock ({route}); a scene route needs ≥ 2")
    return route


def write_log_db(path: Path, town: Town, record: SimRecord, ego_index: int, meta: LogMeta,
                 rng: np.random.Generator, record_radius: float = 70.0, light_radius: float = 80.0) -> dict:
    """Write ego `ego_index` of `record` as the log DB `path`. Returns counts for reporting."""
    tok = _Tokens(rng)
    ego = {k: v[ego_index] for k, v in record.ego.items()}
    F = len(record.times_s)
    ts = meta.start_us + ROW_INTERVAL_US * np.arange(F, dtype=np.int64)
    log_tok, lidar_tok = tok.take(2)
    lpc = tok.take(F)
    ep = tok.take(F)
    edges = scene_edges(F)
    n_scenes = len(edges) - 1
    scene_tok = tok.take(n_scenes)
    cat_tok = tok.take(len(CATEGORIES))

    # Ego poses (rear axle) in the map frame.
    xy = town.to_global(np.stack([ego["x"], ego["y"]], 1))
    yaw = town.heading_to_global(ego["h"])
    v, a, k = ego["v"], ego["a"], ego["kappa"]
    ego_rows = [(ep[f], int(ts[f]), float(xy[f, 0]), float(xy[f, 1]), 0.0, float(np.cos(yaw[f] / 2)), 0.0, 0.0,
                 float(np.sin(yaw[f] / 2)), float(v[f]), 0.0, 0.0, float(a[f]), float(v[f] ** 2 * k[f]), 0.0, 0.0, 0.0,
                 float(v[f] * k[f]), meta.epsg, log_tok) for f in range(F)]
    scene_of = np.zeros(F, dtype=int)
    for s in range(n_scenes):
        scene_of[edges[s]:edges[s + 1]] = s
    lpc_rows = [(lpc[f], lpc[min(f + 1, F - 1)], lpc[max(f - 1, 0)], ep[f], lidar_tok, scene_tok[scene_of[f]],
                 f"{meta.name}/MergedPointCloud/{f:06d}.pcd", int(ts[f])) for f in range(F)]
    # Scenes: route from the ego's roadblock at the scene start to the goal (the ego's pose at the end of the log).
    route_path = record.ego_paths[ego_index]
    scene_rows = []
    for s in range(n_scenes):
        route = scene_route(town, route_path, float(ego["s"][edges[s]]))
        scene_rows.append((scene_tok[s], log_tok, f"scene-{s:04d}", ep[F - 1], " ".join(map(str, route))))

    # Tracked objects within the radius of the ego.
    own = int(record.ego_vehicle[ego_index])
    fr, ids, cat, ox, oy, oh, ovx, ovy, ol, ow, ohg = ([] for _ in range(11))
    for f, o in enumerate(record.objects):
        m = (o["id"] != own) & (np.hypot(o["x"] - ego["x"][f], o["y"] - ego["y"][f]) < record_radius)
        n = int(m.sum())
        fr.append(np.full(n, f)); ids.append(o["id"][m]); cat.append(o["category"][m])
        ox.append(o["x"][m]); oy.append(o["y"][m]); oh.append(o["h"][m]); ovx.append(o["vx"][m]); ovy.append(o["vy"][m])
        ol.append(o["length"][m]); ow.append(o["width"][m]); ohg.append(o["height"][m])
    fr, ids, cat = np.concatenate(fr), np.concatenate(ids), np.concatenate(cat)
    oxy = town.to_global(np.stack([np.concatenate(ox), np.concatenate(oy)], 1))
    oyaw = town.heading_to_global(np.concatenate(oh))
    ovel = town.rotate(np.stack([np.concatenate(ovx), np.concatenate(ovy)], 1))
    ol, ow, ohg = np.concatenate(ol), np.concatenate(ow), np.concatenate(ohg)
    order = np.lexsort((fr, ids))  # by track, then time
    track_ids, first_row = np.unique(ids, return_index=True)
    track_tok = dict(zip(track_ids.tolist(), tok.take(len(track_ids))))
    box_tok = tok.take(len(fr))
    nxt: List[object] = [None] * len(fr)
    prv: List[object] = [None] * len(fr)
    for a_i, b_i in zip(order[:-1], order[1:]):
        if ids[a_i] == ids[b_i] and fr[b_i] == fr[a_i] + 1:
            nxt[a_i] = box_tok[b_i]
            prv[b_i] = box_tok[a_i]
    box_rows = [(box_tok[r], lpc[fr[r]], track_tok[int(ids[r])], nxt[r], prv[r], float(oxy[r, 0]), float(oxy[r, 1]),
                 0.0, float(ow[r]), float(ol[r]), float(ohg[r]), float(ovel[r, 0]), float(ovel[r, 1]), 0.0,
                 float(oyaw[r]), 1.0) for r in range(len(fr))]
    track_rows = [(track_tok[int(t)], cat_tok[int(cat[r])], float(ow[r]), float(ol[r]), float(ohg[r]))
                  for t, r in zip(track_ids, first_row)]

    # Traffic lights of the connectors whose start lies near the ego.
    starts = np.array([town.lanes[int(c)].centerline[0] for c in record.light_connectors])
    signalised = np.array([town.lanes[int(c)].signalised for c in record.light_connectors])  # not stop / yield
    tl_rows = []
    near = np.hypot(starts[None, :, 0] - ego["x"][:, None], starts[None, :, 1] - ego["y"][:, None]) < light_radius
    near &= signalised[None, :]
    ff, cc = np.nonzero(near)
    tl_tok = tok.take(len(ff))
    for r, (f, c) in enumerate(zip(ff, cc)):
        tl_rows.append((tl_tok[r], lpc[f], int(record.light_connectors[c]), STATUS_NAMES[int(record.lights[f, c])]))

    # Scenario tags inside the window where the devkit finds enough history and future.
    first = int(5.0 * 20)
    last = F - 1 - int(21.0 * 20)
    tags = ego_tags(town, ego, first, last)
    tag_tok = tok.take(len(tags))
    tag_rows = [(tag_tok[r], lpc[f], name, track_tok.get(lead) if lead >= 0 else None)
                for r, (f, name, lead) in enumerate(tags)]

    if path.exists():
        path.unlink()
    con = sqlite3.connect(str(path))
    try:
        con.execute("PRAGMA journal_mode=OFF")
        con.execute("PRAGMA synchronous=OFF")
        con.executescript(SCHEMA)
        with con:
            con.execute("INSERT INTO log VALUES (?,?,?,?,?,?,?)", (log_tok, meta.vehicle, meta.date, meta.start_us,
                                                                   meta.name, meta.location_short, meta.location))
            con.execute("INSERT INTO lidar VALUES (?,?,?,?,?,?)",
                        (lidar_tok, log_tok, "MergedPointCloud", "synthetic",
                         pickle.dumps([0.0, 0.0, 1.8], protocol=4), pickle.dumps([1.0, 0.0, 0.0, 0.0], protocol=4)))
            con.executemany("INSERT INTO category VALUES (?,?,?)",
                            [(cat_tok[i], n, n) for i, n in enumerate(CATEGORIES)])
            con.executemany("INSERT INTO ego_pose VALUES (" + ",".join("?" * 20) + ")", ego_rows)
            con.executemany("INSERT INTO scene VALUES (?,?,?,?,?)", scene_rows)
            con.executemany("INSERT INTO lidar_pc VALUES (?,?,?,?,?,?,?,?)", lpc_rows)
            con.executemany("INSERT INTO track VALUES (?,?,?,?,?)", track_rows)
            con.executemany("INSERT INTO lidar_box VALUES (" + ",".join("?" * 16) + ")", box_rows)
            con.executemany("INSERT INTO traffic_light_status VALUES (?,?,?,?)", tl_rows)
            con.executemany("INSERT INTO scenario_tag VALUES (?,?,?,?)", tag_rows)
    finally:
        con.close()
    return {"frames": F, "scenes": n_scenes, "boxes": len(box_rows), "tracks": len(track_rows),
            "lights": len(tl_rows), "tags": [name for _, name, _ in tags],
            "tag_frames": [f for f, _, _ in tags], "kept_frames": edges[-3] - edges[2]}
