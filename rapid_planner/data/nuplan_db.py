"""Devkit-free reader of one nuPlan log database (sqlite3 + numpy, no ORM).

A log DB (`<log_name>.db`, schema in `../shared/notes/nuplan-format.md`) holds 20 Hz `lidar_pc` frames, the ego pose
of each frame (rear axle, body-frame velocity / acceleration), 3-D boxes per frame with their track and category,
traffic-light status per lane connector and frame, scenes (route roadblock ids and mission goal) and scenario tags.

`NuPlanLogDB` validates the schema on open, keeps the small per-log tables (frames, ego poses, scenes, tags) as numpy
arrays, and reads the large ones (boxes, traffic lights) for a set of frames with one query per table (chunked `IN`
lists), so that a whole scenario window costs a handful of queries. Tokens are exposed as lowercase hex strings, like
the devkit's `bytes.hex()`.

Semantics follow nuplan-devkit v1.2.2 (`database/nuplan_db/nuplan_scenario_queries.py`): the frame timestamp is the
lidar_pc timestamp (not the ego_pose one), headings come from the pose quaternion as pyquaternion's yaw, frames are the
lidar_pcs of the `MergedPointCloud` lidar ordered by timestamp.
"""
from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union
from urllib.parse import quote

import numpy as np

from rapid_planner.data.errors import NuPlanDataError

# Columns each table must have for the reader (a subset of the nuPlan schema).
REQUIRED_COLUMNS: Dict[str, Tuple[str, ...]] = {
    "log": ("token", "map_version"),
    "lidar": ("token", "log_token", "channel"),
    "lidar_pc": ("token", "ego_pose_token", "lidar_token", "scene_token", "timestamp"),
    "ego_pose": ("token", "x", "y", "qw", "qx", "qy", "qz", "vx", "vy", "acceleration_x", "acceleration_y",
                 "angular_rate_z"),
    "lidar_box": ("lidar_pc_token", "track_token", "x", "y", "yaw", "width", "length", "vx", "vy"),
    "track": ("token", "category_token"),
    "category": ("token", "name"),
    "scene": ("token", "name", "goal_ego_pose_token", "roadblock_ids"),
    "scenario_tag": ("lidar_pc_token", "type"),
    "traffic_light_status": ("lidar_pc_token", "lane_connector_id", "status"),
}

# The lidar channel whose lidar_pcs are the scenario frames (devkit `get_lidarpc_sensor_data()`).
MERGED_LIDAR_CHANNEL = "MergedPointCloud"

# nuPlan category name → devkit `TrackedObjectType` value (database/utils/label/utils.py mappings).
CATEGORY_TO_TRACKED_TYPE: Dict[str, int] = {
    "vehicle": 0,
    "pedestrian": 1,
    "bicycle": 2,
    "traffic_cone": 3,
    "barrier": 4,
    "czone_sign": 5,
    "generic_object": 6,
}

# traffic_light_status.status → devkit `TrafficLightStatusType` value (anything else is UNKNOWN = 3).
TRAFFIC_LIGHT_STATUS: Dict[str, int] = {"green": 0, "yellow": 1, "red": 2}

_IN_CHUNK = 900  # tokens per `IN (...)` list (below SQLite's historic 999-variable limit)


def quaternion_yaw(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Yaw of (normalised) quaternions, z-y'-x'' convention, as pyquaternion's `yaw_pitch_roll[0]`."""
    norm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    norm = np.where(norm > 0, norm, 1.0)
    w, x, y, z = qw / norm, qx / norm, qy / norm, qz / norm
    return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass
class EgoPoses:
    """Ego poses of every frame of the log (aligned with `NuPlanLogDB.frame_tokens`)."""

    rear_axle: np.ndarray  # [F, 3] float64 rear-axle x, y, heading (global)
    velocity: np.ndarray  # [F, 2] float64 body-frame vx, vy (m/s)
    acceleration: np.ndarray  # [F, 2] float64 body-frame ax, ay (m/s²)
    angular_rate: np.ndarray  # [F] float64 yaw rate from the log (rad/s)


@dataclass
class SceneRecord:
    """One row of the `scene` table with its goal pose resolved."""

    token: str  # scene token (hex)
    name: str  # scene name (scenes sort chronologically by name)
    roadblock_ids: List[str]  # route roadblock / roadblock-connector ids in driving order
    goal: Optional[np.ndarray]  # [3] goal pose x, y, heading, None if the goal ego pose does not exist


@dataclass
class BoxTable:
    """Boxes of a set of frames, one entry per lidar_box row (sorted by frame, then tracked type, then DB row)."""

    frame: np.ndarray  # [B] int64 frame index into the log (`NuPlanLogDB.frame_tokens`)
    track: np.ndarray  # [B] int64 index into `track_tokens`
    tracked_type: np.ndarray  # [B] int64 devkit TrackedObjectType value (0-2 agents, 3-6 static objects)
    pose: np.ndarray  # [B, 3] float64 box-centre x, y, yaw (global)
    size: np.ndarray  # [B, 2] float64 width, length (m)
    velocity: np.ndarray  # [B, 2] float64 global vx, vy (m/s)
    track_tokens: List[str]  # unique track tokens (hex)

    def __len__(self) -> int:
        return int(self.frame.shape[0])


@dataclass
class TrafficLightTable:
    """Traffic-light rows of a set of frames."""

    frame: np.ndarray  # [L] int64 frame index into the log
    lane_connector_id: List[str]  # [L] lane connector fid as a string
    status: np.ndarray  # [L] int64 TrafficLightStatusType value (green 0, yellow 1, red 2, unknown 3)


def _chunks(seq: Sequence, size: int = _IN_CHUNK) -> Iterable[Sequence]:
    for start in range(0, len(seq), size):
        yield seq[start:start + size]


class NuPlanLogDB:
    """Read-only access to one nuPlan log DB file.

    :param path: path of the `.db` file.
    :raises NuPlanDataError: the file is missing, not a SQLite database, lacks a required table / column, has no
        MergedPointCloud lidar or no frames.
    """

    def __init__(self, path: Union[str, Path]) -> None:
        self.path = Path(path)
        self.log_name = self.path.name[:-3] if self.path.name.endswith(".db") else self.path.name
        if not self.path.is_file():
            raise NuPlanDataError(self.path, "log database does not exist")
        self._conn: Optional[sqlite3.Connection] = None
        self._pid = -1
        self._validate_schema()
        self._load_index()
        self._ego: Optional[EgoPoses] = None
        self._scenes: Optional[List[SceneRecord]] = None
        self._tags: Optional[Dict[int, List[str]]] = None

    # ----------------------------------------------------------------------------------------------------- sqlite
    @property
    def conn(self) -> sqlite3.Connection:
        """A read-only connection, reopened after a fork."""
        if self._conn is None or self._pid != os.getpid():
            uri = f"file:{quote(str(self.path.resolve()))}?mode=ro"
            self._conn = sqlite3.connect(uri, uri=True, check_same_thread=False)
            self._pid = os.getpid()
        return self._conn

    def _query(self, sql: str, args: Sequence = ()) -> List[tuple]:
        try:
            return self.conn.execute(sql, args).fetchall()
        except sqlite3.DatabaseError as error:
            raise NuPlanDataError(self.path, f"query failed ({error})") from error

    def close(self) -> None:
        """Close the connection (it reopens on the next query)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_conn"] = None
        return state

    def _validate_schema(self) -> None:
        try:
            tables = {row[0] for row in self.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as error:
            raise NuPlanDataError(self.path, f"not a readable SQLite database ({error})") from error
        missing = [table for table in REQUIRED_COLUMNS if table not in tables]
        if missing:
            raise NuPlanDataError(self.path, f"not a nuPlan log DB: missing table(s) {', '.join(missing)}")
        for table, columns in REQUIRED_COLUMNS.items():
            have = {row[1] for row in self._query(f"PRAGMA table_info({table})")}
            lacking = [column for column in columns if column not in have]
            if lacking:
                raise NuPlanDataError(self.path, f"table '{table}' lacks column(s) {', '.join(lacking)}")

    def _load_index(self) -> None:
        logs = self._query("SELECT token, map_version FROM log")
        if not logs:
            raise NuPlanDataError(self.path, "table 'log' is empty")
        self.log_token: str = bytes(logs[0][0]).hex()
        self.map_name: str = str(logs[0][1])  # map location, e.g. 'us-nv-las-vegas-strip'
        lidars = self._query("SELECT token FROM lidar WHERE channel = ?", (MERGED_LIDAR_CHANNEL,))
        if not lidars:
            raise NuPlanDataError(self.path, f"no lidar with channel '{MERGED_LIDAR_CHANNEL}'")
        self._lidar_token = bytes(lidars[0][0])
        rows = self._query(
            "SELECT token, timestamp, scene_token, ego_pose_token FROM lidar_pc WHERE lidar_token = ? "
            "ORDER BY timestamp ASC", (self._lidar_token,))
        if not rows:
            raise NuPlanDataError(self.path, "table 'lidar_pc' has no frames of the MergedPointCloud lidar")
        self._frame_blobs: List[bytes] = [bytes(row[0]) for row in rows]
        self.frame_tokens: List[str] = [blob.hex() for blob in self._frame_blobs]  # [F] lidar_pc tokens, by time
        self.frame_index: Dict[str, int] = {token: i for i, token in enumerate(self.frame_tokens)}
        self._blob_index: Dict[bytes, int] = {blob: i for i, blob in enumerate(self._frame_blobs)}
        try:
            self.timestamps_us = np.array([row[1] for row in rows], dtype=np.int64)  # [F] lidar_pc timestamps
        except (TypeError, ValueError) as error:
            raise NuPlanDataError(self.path, f"lidar_pc.timestamp has NULL / non-integer values ({error})") from error
        self._frame_scene_blobs = [None if row[2] is None else bytes(row[2]) for row in rows]
        self._frame_ego_blobs = [bytes(row[3]) for row in rows]

    # ------------------------------------------------------------------------------------------ per-log tables
    @property
    def num_frames(self) -> int:
        return len(self.frame_tokens)

    def frame_of(self, token: str) -> int:
        """Frame index of a lidar_pc token; NuPlanDataError when it is not in this log."""
        try:
            return self.frame_index[token]
        except KeyError:
            raise NuPlanDataError(self.path, f"lidar_pc token '{token}' does not exist in this log") from None

    @property
    def ego(self) -> EgoPoses:
        """Ego poses of all frames (loaded on first use, one query)."""
        if self._ego is None:
            rows = self._query(
                "SELECT ep.token, ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, ep.vx, ep.vy, ep.acceleration_x, "
                "ep.acceleration_y, ep.angular_rate_z FROM ego_pose AS ep INNER JOIN lidar_pc AS lp "
                "ON lp.ego_pose_token = ep.token WHERE lp.lidar_token = ?", (self._lidar_token,))
            by_token = {bytes(row[0]): row[1:] for row in rows}
            missing = [i for i, blob in enumerate(self._frame_ego_blobs) if blob not in by_token]
            if missing:
                raise NuPlanDataError(self.path, f"{len(missing)} lidar_pc frame(s) have no ego_pose row "
                                                 f"(first: {self.frame_tokens[missing[0]]})")
            values = np.array([by_token[blob] for blob in self._frame_ego_blobs], dtype=np.float64)
            if not np.isfinite(values).all():
                bad = np.unique(np.nonzero(~np.isfinite(values))[1])
                names = ["x", "y", "qw", "qx", "qy", "qz", "vx", "vy", "acceleration_x", "acceleration_y",
                         "angular_rate_z"]
                raise NuPlanDataError(self.path, "ego_pose has NULL/NaN values in column(s) "
                                                 + ", ".join(names[i] for i in bad))
            heading = quaternion_yaw(values[:, 2], values[:, 3], values[:, 4], values[:, 5])
            self._ego = EgoPoses(
                rear_axle=np.stack([values[:, 0], values[:, 1], heading], axis=1),
                velocity=values[:, 6:8].copy(),
                acceleration=values[:, 8:10].copy(),
                angular_rate=values[:, 10].copy(),
            )
        return self._ego

    def _load_scenes(self) -> None:
        rows = self._query("SELECT token, name, goal_ego_pose_token, roadblock_ids FROM scene")
        goal_blobs = [bytes(row[2]) for row in rows if row[2] is not None]
        goals: Dict[bytes, tuple] = {}
        for chunk in _chunks(goal_blobs):
            for row in self._query(f"SELECT token, x, y, qw, qx, qy, qz FROM ego_pose WHERE token IN "
                                   f"({','.join('?' * len(chunk))})", chunk):
                goals[bytes(row[0])] = row[1:]
        scenes = []
        for token, name, goal_token, roadblock_ids in rows:
            goal = None
            if goal_token is not None and bytes(goal_token) in goals:
                x, y, qw, qx, qy, qz = (np.float64(v) for v in goals[bytes(goal_token)])
                goal = np.array([x, y, float(quaternion_yaw(qw, qx, qy, qz))], dtype=np.float64)
            ids = [] if roadblock_ids is None else str(roadblock_ids).split(" ")
            scenes.append(SceneRecord(bytes(token).hex(), str(name), ids, goal))
        self._scenes = scenes
        scene_of_blob = {bytes.fromhex(scene.token): i for i, scene in enumerate(scenes)}
        self.frame_scene = np.array([scene_of_blob.get(blob, -1) if blob is not None else -1
                                     for blob in self._frame_scene_blobs], dtype=np.int64)

    @property
    def scenes(self) -> List[SceneRecord]:
        """All scenes of the log, in table order (`frame_scene` indexes this list)."""
        if self._scenes is None:
            self._load_scenes()
        return self._scenes  # type: ignore[return-value]

    def scene_of_frame(self, frame: int) -> Optional[SceneRecord]:
        """The scene a frame belongs to (None if its scene_token does not resolve)."""
        scenes = self.scenes
        index = int(self.frame_scene[frame])
        return scenes[index] if index >= 0 else None

    @property
    def tags(self) -> Dict[int, List[str]]:
        """Scenario tags per frame index (frames without tags are absent)."""
        if self._tags is None:
            tags: Dict[int, List[str]] = {}
            for lidar_pc_token, tag in self._query("SELECT lidar_pc_token, type FROM scenario_tag"):
                frame = self._blob_index.get(bytes(lidar_pc_token))
                if frame is not None and tag is not None:
                    tags.setdefault(frame, []).append(str(tag))
            self._tags = tags
        return self._tags

    # ---------------------------------------------------------------------------------- per-frame large tables
    def _frame_rows(self, sql: str, frames: Sequence[int]) -> List[tuple]:
        """Rows of `sql` (its `IN ({})` filled with the frames' lidar_pc tokens), one query per chunk of frames."""
        rows: List[tuple] = []
        for chunk in _chunks(sorted({int(f) for f in frames})):
            blobs = [self._frame_blobs[f] for f in chunk]
            rows += self._query(sql.format(",".join("?" * len(blobs))), blobs)
        return rows

    def boxes(self, frames: Sequence[int]) -> BoxTable:
        """All boxes (agents and static objects) of the given frames, one query per chunk of frames."""
        rows = self._frame_rows(
            "SELECT lb.lidar_pc_token, lb.track_token, c.name, lb.x, lb.y, lb.yaw, lb.width, lb.length, "
            "lb.vx, lb.vy, lb.rowid FROM lidar_box AS lb "
            "INNER JOIN track AS t ON t.token = lb.track_token "
            "INNER JOIN category AS c ON c.token = t.category_token "
            "WHERE lb.lidar_pc_token IN ({})", frames)
        if not rows:
            return BoxTable(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                            np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), [])
        frame = np.array([self._blob_index[bytes(row[0])] for row in rows], dtype=np.int64)
        track_index: Dict[bytes, int] = {}
        track = np.array([track_index.setdefault(bytes(row[1]), len(track_index)) for row in rows], dtype=np.int64)
        try:
            tracked_type = np.array([CATEGORY_TO_TRACKED_TYPE[row[2]] for row in rows], dtype=np.int64)
        except KeyError as error:
            raise NuPlanDataError(self.path, f"unknown category name {error.args[0]!r} (expected one of "
                                             f"{sorted(CATEGORY_TO_TRACKED_TYPE)})") from None
        values = np.array([row[3:11] for row in rows], dtype=np.float64)
        if not np.isfinite(values[:, :7]).all():
            bad = np.unique(np.nonzero(~np.isfinite(values[:, :7]))[1])
            names = ["x", "y", "yaw", "width", "length", "vx", "vy"]
            raise NuPlanDataError(self.path, "lidar_box has NULL/NaN values in column(s) "
                                             + ", ".join(names[i] for i in bad))
        order = np.lexsort((values[:, 7], tracked_type, frame))  # frame, then type (TrackedObjects order), row
        values = values[order]
        return BoxTable(
            frame=frame[order], track=track[order], tracked_type=tracked_type[order],
            pose=values[:, 0:3].copy(), size=values[:, 3:5].copy(), velocity=values[:, 5:7].copy(),
            track_tokens=[blob.hex() for blob in track_index],
        )

    def traffic_lights(self, frames: Sequence[int]) -> TrafficLightTable:
        """Traffic-light status rows of the given frames."""
        frames = sorted({int(f) for f in frames})
        rows = self._frame_rows("SELECT lidar_pc_token, lane_connector_id, status FROM traffic_light_status "
                                "WHERE lidar_pc_token IN ({}) ORDER BY rowid", frames)
        frame = np.array([self._blob_index[bytes(row[0])] for row in rows], dtype=np.int64)
        ids = [str(int(row[1])) if isinstance(row[1], (int, float)) else str(row[1]) for row in rows]
        status = np.array([TRAFFIC_LIGHT_STATUS.get(str(row[2]), 3) for row in rows], dtype=np.int64)
        return TrafficLightTable(frame, ids, status)


def find_log_files(data_root: Union[str, Path], split: Optional[str] = None) -> List[Path]:
    """Log DB files, sorted by path: `<data_root>/nuplan-v1.1/splits/<split>/*.db` when `split` is given, else
    `data_root` itself (a `.db` file or a folder of them).

    :raises NuPlanDataError: the folder or file does not exist or holds no `.db` file.
    """
    root = Path(data_root)
    folder = root / "nuplan-v1.1" / "splits" / split if split is not None else root
    if folder.is_file():
        return [folder]
    if not folder.is_dir():
        raise NuPlanDataError(folder, "log folder does not exist")
    files = sorted(path for path in folder.iterdir() if path.suffix == ".db")
    if not files:
        raise NuPlanDataError(folder, "no .db log files in this folder")
    return files
