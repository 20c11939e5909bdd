"""Devkit-free reader of a nuPlan map (GPKG via pyogrio, geometry via shapely 2, spatial index via STRtree).

Maps root layout: `<maps_root>/nuplan-maps-v1.0.json` maps each location to a version, and the map of a location is
`<maps_root>/<location>/<version>/map.gpkg`. Object ids are the GPKG `fid`s as strings (as in the devkit), and every
layer keeps its storage order ("layer order"), which is the order the devkit's queries return objects in.

Facts of nuplan-devkit v1.2.2 `common/maps/nuplan_map/` that this module reproduces:
- lanes are `lanes_polygons` rows; their baseline is the `baseline_paths` row with that `lane_fid`, their boundaries
  the `boundaries` rows named by `left_boundary_fid` / `right_boundary_fid`;
- lane connectors are `lane_connectors` rows (geometry: a line, which is what box queries match); baseline from
  `baseline_paths.lane_connector_fid`, polygon and boundaries from `gen_lane_connectors_scaled_width_polygons`;
- lane graph: a lane's successors are the connectors whose `exit_lane_fid` is the lane, its predecessors those whose
  `entry_lane_fid` is; a connector leads from `exit_lane_fid` to `entry_lane_fid`; left / right neighbours are the
  lanes of the same lane group with `lane_index` - 1 / + 1 (0 = leftmost);
- roadblocks are `lane_groups_polygons`, roadblock connectors `lane_group_connectors` (from / to lane group);
- box queries (`get_proximal_map_objects`) keep objects whose geometry intersects the axis-aligned square;
- a missing speed limit (NULL / NaN) is None.

One `VectorMap` is loaded per map file and cached per process (`load_map`).
"""
from __future__ import annotations

import dataclasses
import json
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import shapely
from shapely import STRtree

from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.scene import MapContext, MapLane, TrafficLight

MAPS_JSON = "nuplan-maps-v1.0.json"

# Layer names in the GPKG (the devkit's `SemanticMapLayer` → layer mapping).
LANES = "lanes_polygons"
LANE_CONNECTORS = "lane_connectors"
LANE_CONNECTOR_POLYGONS = "gen_lane_connectors_scaled_width_polygons"
BASELINE_PATHS = "baseline_paths"
BOUNDARIES = "boundaries"
ROADBLOCKS = "lane_groups_polygons"
ROADBLOCK_CONNECTORS = "lane_group_connectors"
INTERSECTIONS = "intersections"
STOP_LINES = "stop_polygons"
CROSSWALKS = "crosswalks"
WALKWAYS = "walkways"
CAR_PARKS = "carpark_areas"
ROAD_SEGMENTS = "road_segments"
GENERIC_DRIVABLE_AREAS = "generic_drivable_areas"

REQUIRED_LAYERS = (LANES, LANE_CONNECTORS, LANE_CONNECTOR_POLYGONS, BASELINE_PATHS, BOUNDARIES, ROADBLOCKS,
                   ROADBLOCK_CONNECTORS)
OPTIONAL_LAYERS = (INTERSECTIONS, STOP_LINES, CROSSWALKS, WALKWAYS, CAR_PARKS, ROAD_SEGMENTS, GENERIC_DRIVABLE_AREAS)
DRIVABLE_AREA_LAYERS = (ROAD_SEGMENTS, INTERSECTIONS, GENERIC_DRIVABLE_AREAS, CAR_PARKS)


def _id(value) -> Optional[str]:
    """A GPKG integer reference as an id string (None for NULL / NaN / '')."""
    if value is None:
        return None
    if isinstance(value, (float, np.floating)):
        return None if value != value else str(int(value))
    text = str(value).strip()
    return text or None


def _speed(value) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    return None if value != value else value


def _coords(geometry) -> np.ndarray:
    """Exterior / line coordinates as a read-only [P, 2] float64 array."""
    if geometry is None:
        return np.zeros((0, 2))
    if geometry.geom_type in ("Polygon",):
        geometry = geometry.exterior
    elif geometry.geom_type.startswith("Multi"):
        geometry = max(geometry.geoms, key=lambda g: g.area if g.area > 0 else g.length)
        if geometry.geom_type == "Polygon":
            geometry = geometry.exterior
    array = np.array(shapely.get_coordinates(geometry), dtype=np.float64)
    array.flags.writeable = False
    return array


@dataclass
class Layer:
    """One GPKG layer: ids (fids as strings) in storage order, shapely geometries, attribute columns."""

    name: str  # layer name
    ids: List[str]  # [K] fids as strings
    geometries: np.ndarray  # [K] shapely geometries (object array)
    fields: Dict[str, np.ndarray]  # attribute name → [K] values
    index: Dict[str, int] = field(default_factory=dict)  # fid → row
    _tree: Optional[STRtree] = None

    def __post_init__(self) -> None:
        self.index = {fid: i for i, fid in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def tree(self) -> STRtree:
        if self._tree is None:
            self._tree = STRtree(self.geometries)
        return self._tree

    def column(self, name: str) -> np.ndarray:
        if name not in self.fields:
            return np.array([None] * len(self.ids), dtype=object)
        return self.fields[name]

    def query(self, geometry, predicate: str = "intersects", distance: Optional[float] = None) -> np.ndarray:
        """Rows (ascending = layer order) whose geometry satisfies `predicate` with `geometry`."""
        if len(self.ids) == 0:
            return np.zeros(0, np.int64)
        if distance is not None:
            rows = self.tree.query(geometry, predicate="dwithin", distance=distance)
        else:
            rows = self.tree.query(geometry, predicate=predicate)
        return np.sort(np.asarray(rows, dtype=np.int64))


def _read_layer(path: Path, name: str, crs: Optional[str]) -> Layer:
    from pyogrio.raw import read

    try:
        meta, fids, wkb, values = read(str(path), layer=name, return_fids=True)
    except Exception as error:  # pyogrio raises its own DataLayerError / DataSourceError
        raise NuPlanDataError(path, f"cannot read layer '{name}' ({error})") from error
    geometries = shapely.from_wkb(wkb) if wkb is not None else np.array([None] * len(fids), dtype=object)
    layer_crs = meta.get("crs")
    if crs is not None and layer_crs is not None and layer_crs != crs and len(fids):
        geometries = _reproject(path, name, geometries, layer_crs, crs)
    fields = {str(column): np.asarray(column_values) for column, column_values in zip(meta["fields"], values)}
    return Layer(name, [str(int(fid)) for fid in fids], np.asarray(geometries, dtype=object), fields)


def _reproject(path: Path, name: str, geometries: np.ndarray, source: str, target: str) -> np.ndarray:
    try:
        from pyproj import Transformer
    except ImportError:
        raise NuPlanDataError(path, f"layer '{name}' is in {source} but the map's projectedCoordSystem is {target}; "
                                    "reprojection needs pyproj (pip install pyproj)") from None
    transformer = Transformer.from_crs(source, target, always_xy=True)
    return shapely.transform(geometries, lambda xy: np.stack(transformer.transform(xy[:, 0], xy[:, 1]), axis=1))


class VectorMap:
    """All vector layers of one nuPlan map, with the lane / roadblock graphs and spatial indices.

    :param path: the `map.gpkg` file.
    :param location: map location name (e.g. 'us-nv-las-vegas-strip').
    :raises NuPlanDataError: the file is missing / unreadable or lacks a required layer.
    """

    def __init__(self, path: Union[str, Path], location: str = "") -> None:
        self.path = Path(path)
        self.location = location
        if not self.path.is_file():
            raise NuPlanDataError(self.path, "map file does not exist")
        try:
            import pyogrio

            available = {str(row[0]) for row in pyogrio.list_layers(str(self.path))}
        except Exception as error:
            raise NuPlanDataError(self.path, f"not a readable GPKG map ({error})") from error
        missing = [name for name in REQUIRED_LAYERS if name not in available]
        if missing:
            raise NuPlanDataError(self.path, f"map lacks required layer(s) {', '.join(missing)}")
        self.crs: Optional[str] = None
        if "meta" in available:
            meta = _read_layer(self.path, "meta", None)
            for key, value in zip(meta.column("key"), meta.column("value")):
                if key == "projectedCoordSystem":
                    self.crs = str(value)
        self.layers: Dict[str, Layer] = {}
        for name in REQUIRED_LAYERS + OPTIONAL_LAYERS:
            if name in available:
                self.layers[name] = _read_layer(self.path, name, self.crs)
            else:
                self.layers[name] = Layer(name, [], np.zeros(0, dtype=object), {})
        self._lock = threading.Lock()
        self._lane_cache: Dict[str, MapLane] = {}
        self._build_graph()

    # ------------------------------------------------------------------------------------------------ building
    def _build_graph(self) -> None:
        lanes, connectors = self.layers[LANES], self.layers[LANE_CONNECTORS]
        baselines = self.layers[BASELINE_PATHS]
        self.lane_baseline_row: Dict[str, int] = {}
        self.connector_baseline_row: Dict[str, int] = {}
        for row, (lane_fid, connector_fid) in enumerate(zip(baselines.column("lane_fid"),
                                                            baselines.column("lane_connector_fid"))):
            if _id(lane_fid) is not None:
                self.lane_baseline_row.setdefault(_id(lane_fid), row)
            if _id(connector_fid) is not None:
                self.connector_baseline_row.setdefault(_id(connector_fid), row)
        polygons = self.layers[LANE_CONNECTOR_POLYGONS]
        self.connector_polygon_row: Dict[str, int] = {}
        for row, connector_fid in enumerate(polygons.column("lane_connector_fid")):
            if _id(connector_fid) is not None:
                self.connector_polygon_row.setdefault(_id(connector_fid), row)

        self.lane_roadblock = {fid: _id(v) or "" for fid, v in zip(lanes.ids, lanes.column("lane_group_fid"))}
        self.connector_roadblock = {fid: _id(v) or "" for fid, v in
                                    zip(connectors.ids, connectors.column("lane_group_connector_fid"))}
        self.connector_exit = {fid: _id(v) for fid, v in zip(connectors.ids, connectors.column("exit_lane_fid"))}
        self.connector_entry = {fid: _id(v) for fid, v in zip(connectors.ids, connectors.column("entry_lane_fid"))}
        self.lane_successors: Dict[str, List[str]] = {fid: [] for fid in lanes.ids}
        self.lane_predecessors: Dict[str, List[str]] = {fid: [] for fid in lanes.ids}
        for fid in connectors.ids:
            if self.connector_exit[fid] is not None:
                self.lane_successors.setdefault(self.connector_exit[fid], []).append(fid)
            if self.connector_entry[fid] is not None:
                self.lane_predecessors.setdefault(self.connector_entry[fid], []).append(fid)
        by_group: Dict[Tuple[str, int], str] = {}
        lane_index = {}
        for fid, group, index in zip(lanes.ids, lanes.column("lane_group_fid"), lanes.column("lane_index")):
            if index is not None and index == index:
                by_group.setdefault((_id(group) or "", int(index)), fid)
                lane_index[fid] = int(index)
        self.lane_left: Dict[str, Optional[str]] = {}
        self.lane_right: Dict[str, Optional[str]] = {}
        for fid in lanes.ids:
            group, index = self.lane_roadblock[fid], lane_index.get(fid)
            self.lane_left[fid] = None if index is None else by_group.get((group, index - 1))
            self.lane_right[fid] = None if index is None else by_group.get((group, index + 1))

        # roadblock graph (ids are strings; interior / edges in layer order, as the devkit returns them)
        self.roadblock_lanes: Dict[str, List[str]] = {fid: [] for fid in self.layers[ROADBLOCKS].ids}
        for fid in lanes.ids:
            self.roadblock_lanes.setdefault(self.lane_roadblock[fid], []).append(fid)
        rb_connectors = self.layers[ROADBLOCK_CONNECTORS]
        self.roadblock_connector_lanes: Dict[str, List[str]] = {fid: [] for fid in rb_connectors.ids}
        for fid in connectors.ids:
            self.roadblock_connector_lanes.setdefault(self.connector_roadblock[fid], []).append(fid)
        self.roadblock_outgoing: Dict[str, List[str]] = {fid: [] for fid in self.layers[ROADBLOCKS].ids}
        self.roadblock_incoming: Dict[str, List[str]] = {fid: [] for fid in self.layers[ROADBLOCKS].ids}
        self.connector_block_from: Dict[str, Optional[str]] = {}
        self.connector_block_to: Dict[str, Optional[str]] = {}
        for fid, source, target in zip(rb_connectors.ids, rb_connectors.column("from_lane_group_fid"),
                                       rb_connectors.column("to_lane_group_fid")):
            source, target = _id(source), _id(target)
            self.connector_block_from[fid], self.connector_block_to[fid] = source, target
            if source is not None:
                self.roadblock_outgoing.setdefault(source, []).append(fid)
            if target is not None:
                self.roadblock_incoming.setdefault(target, []).append(fid)

    # ------------------------------------------------------------------------------------------------ queries
    def has_roadblock(self, block_id: str) -> bool:
        """True for an id of a roadblock or a roadblock connector."""
        return block_id in self.layers[ROADBLOCKS].index or block_id in self.layers[ROADBLOCK_CONNECTORS].index

    def is_roadblock_connector(self, block_id: str) -> bool:
        """True when the id is a roadblock connector (roadblocks take precedence, as in the devkit)."""
        return block_id not in self.layers[ROADBLOCKS].index and block_id in self.layers[ROADBLOCK_CONNECTORS].index

    def block_polygon(self, block_id: str):
        """Polygon (shapely) of a roadblock or roadblock connector."""
        layer = self.layers[ROADBLOCK_CONNECTORS if self.is_roadblock_connector(block_id) else ROADBLOCKS]
        return layer.geometries[layer.index[block_id]]

    def block_interior(self, block_id: str) -> List[str]:
        """Lane ids of a roadblock, or lane-connector ids of a roadblock connector (layer order)."""
        if self.is_roadblock_connector(block_id):
            return self.roadblock_connector_lanes.get(block_id, [])
        return self.roadblock_lanes.get(block_id, [])

    def block_outgoing(self, block_id: str) -> List[str]:
        """Roadblock-graph successors (connectors of a roadblock, the target roadblock of a connector)."""
        if self.is_roadblock_connector(block_id):
            target = self.connector_block_to.get(block_id)
            return [target] if target is not None else []
        return self.roadblock_outgoing.get(block_id, [])

    def block_incoming(self, block_id: str) -> List[str]:
        """Roadblock-graph predecessors."""
        if self.is_roadblock_connector(block_id):
            source = self.connector_block_from.get(block_id)
            return [source] if source is not None else []
        return self.roadblock_incoming.get(block_id, [])

    def box_query(self, layer: str, x: float, y: float, half_size: float) -> List[str]:
        """Ids (layer order) whose geometry intersects the square [x ± half_size] × [y ± half_size]."""
        patch = shapely.box(x - half_size, y - half_size, x + half_size, y + half_size)
        table = self.layers[layer]
        return [table.ids[row] for row in table.query(patch)]

    def radius_query(self, layer: str, x: float, y: float, radius: float) -> List[str]:
        """Ids (layer order) whose geometry is within `radius` of the point."""
        table = self.layers[layer]
        return [table.ids[row] for row in table.query(shapely.Point(x, y), distance=radius)]

    def nearest(self, layer: str, x: float, y: float) -> Tuple[Optional[str], Optional[float]]:
        """(id, distance) of the layer object nearest to the point (first in layer order on ties)."""
        table = self.layers[layer]
        if len(table) == 0:
            return None, None
        distances = shapely.distance(table.geometries, shapely.Point(x, y))
        row = int(np.argmin(distances))
        return table.ids[row], float(distances[row])

    def contains(self, layer: str, x: float, y: float) -> List[str]:
        """Ids of the layer's polygons that contain the point."""
        table = self.layers[layer]
        return [table.ids[row] for row in table.query(shapely.Point(x, y), predicate="intersects")
                if table.geometries[row].contains(shapely.Point(x, y))]

    def polygons(self, layer: str, ids: Sequence[str]) -> List[np.ndarray]:
        """Exterior coordinates of the given objects of a polygon layer."""
        table = self.layers[layer]
        return [_coords(table.geometries[table.index[i]]) for i in ids]

    def baseline(self, lane_id: str, is_connector: bool) -> np.ndarray:
        """[P, 2] baseline path points of a lane or lane connector."""
        rows = self.connector_baseline_row if is_connector else self.lane_baseline_row
        if lane_id not in rows:
            kind = "lane connector" if is_connector else "lane"
            raise NuPlanDataError(self.path, f"{kind} {lane_id} has no baseline path")
        return _coords(self.layers[BASELINE_PATHS].geometries[rows[lane_id]])

    def _boundary(self, boundary_id: Optional[str], owner: str) -> np.ndarray:
        boundaries = self.layers[BOUNDARIES]
        if boundary_id is None or boundary_id not in boundaries.index:
            raise NuPlanDataError(self.path, f"{owner} refers to boundary {boundary_id} which does not exist")
        return _coords(boundaries.geometries[boundaries.index[boundary_id]])

    def lane(self, lane_id: str) -> MapLane:
        """The lane or lane connector with this id (lanes take precedence), traffic light UNKNOWN; cached.

        The returned object and its arrays are shared between callers: treat them as read-only.
        """
        cached = self._lane_cache.get(lane_id)
        if cached is not None:
            return cached
        lanes, connectors = self.layers[LANES], self.layers[LANE_CONNECTORS]
        if lane_id in lanes.index:
            row = lanes.index[lane_id]
            lane = MapLane(
                id=lane_id, is_connector=False, roadblock_id=self.lane_roadblock[lane_id],
                centerline=self.baseline(lane_id, False),
                left_boundary=self._boundary(_id(lanes.column("left_boundary_fid")[row]), f"lane {lane_id}"),
                right_boundary=self._boundary(_id(lanes.column("right_boundary_fid")[row]), f"lane {lane_id}"),
                speed_limit_mps=_speed(lanes.column("speed_limit_mps")[row]),
                polygon=_coords(lanes.geometries[row]),
                successors=list(self.lane_successors.get(lane_id, [])),
                predecessors=list(self.lane_predecessors.get(lane_id, [])),
                left_neighbor=self.lane_left.get(lane_id), right_neighbor=self.lane_right.get(lane_id))
        elif lane_id in connectors.index:
            row = connectors.index[lane_id]
            polygons = self.layers[LANE_CONNECTOR_POLYGONS]
            if lane_id not in self.connector_polygon_row:
                raise NuPlanDataError(self.path, f"lane connector {lane_id} has no row in {LANE_CONNECTOR_POLYGONS}")
            prow = self.connector_polygon_row[lane_id]
            owner = f"lane connector {lane_id}"
            lane = MapLane(
                id=lane_id, is_connector=True, roadblock_id=self.connector_roadblock[lane_id],
                centerline=self.baseline(lane_id, True),
                left_boundary=self._boundary(_id(polygons.column("left_boundary_fid")[prow]), owner),
                right_boundary=self._boundary(_id(polygons.column("right_boundary_fid")[prow]), owner),
                speed_limit_mps=_speed(connectors.column("speed_limit_mps")[row]),
                polygon=_coords(polygons.geometries[prow]),
                successors=[self.connector_entry[lane_id]] if self.connector_entry[lane_id] else [],
                predecessors=[self.connector_exit[lane_id]] if self.connector_exit[lane_id] else [])
        else:
            raise NuPlanDataError(self.path, f"no lane or lane connector with id {lane_id}")
        with self._lock:
            self._lane_cache[lane_id] = lane
        return lane

    def connector_stop_lines(self, connector_id: str) -> List[str]:
        """Stop-line (stop polygon) ids of a lane connector's traffic light, '' → none."""
        connectors = self.layers[LANE_CONNECTORS]
        value = connectors.column("traffic_light_stop_line_fids")[connectors.index[connector_id]]
        return [part for part in str(value or "").replace(" ", "").split(",") if part]

    def map_context(self, x: float, y: float, half_size: float,
                    traffic_lights: Optional[Dict[str, TrafficLight]] = None,
                    extra_roadblock_ids: Sequence[str] = ()) -> MapContext:
        """Map elements intersecting the square [x ± half_size] × [y ± half_size].

        Lanes are matched by their polygon and lane connectors by their `lane_connectors` line (the devkit's box
        query), lanes first then connectors, each in layer order; connectors carry the given traffic-light status.
        `roadblock_polygons` holds the roadblocks / connectors of the selected lanes plus `extra_roadblock_ids`.
        """
        traffic_lights = traffic_lights or {}
        lanes: List[MapLane] = [self.lane(i) for i in self.box_query(LANES, x, y, half_size)]
        for connector_id in self.box_query(LANE_CONNECTORS, x, y, half_size):
            lane = self.lane(connector_id)
            status = traffic_lights.get(connector_id)
            if status is not None and status != TrafficLight.UNKNOWN:
                lane = dataclasses.replace(lane, traffic_light=TrafficLight(status))
            lanes.append(lane)
        block_ids = list(dict.fromkeys([lane.roadblock_id for lane in lanes] + list(extra_roadblock_ids)))
        roadblock_polygons = {block: _coords(self.block_polygon(block)) for block in block_ids
                              if self.has_roadblock(block)}
        patch = shapely.box(x - half_size, y - half_size, x + half_size, y + half_size)

        def near(layer: str) -> List[np.ndarray]:
            table = self.layers[layer]
            return [_coords(table.geometries[row]) for row in table.query(patch)]

        return MapContext(lanes=lanes, car_parks=near(CAR_PARKS), crosswalks=near(CROSSWALKS),
                          intersections=near(INTERSECTIONS), stop_lines=near(STOP_LINES),
                          roadblock_polygons=roadblock_polygons)


@dataclass(frozen=True)
class MapsRoot:
    """The maps folder: `nuplan-maps-v1.0.json` + `<location>/<version>/map.gpkg`."""

    root: Path  # maps root folder

    def versions(self) -> Dict[str, str]:
        """Location → map version, from the JSON."""
        path = Path(self.root) / MAPS_JSON
        if not path.is_file():
            raise NuPlanDataError(path, "maps index JSON does not exist")
        try:
            data = json.loads(path.read_text())
            return {str(location): str(entry["version"]) for location, entry in data.items()}
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            raise NuPlanDataError(path, f"maps index JSON is malformed ({error!r})") from error

    def map_file(self, location: str) -> Path:
        """Path of the GPKG of a location."""
        versions = self.versions()
        if location not in versions:
            raise NuPlanDataError(Path(self.root) / MAPS_JSON,
                                  f"map location '{location}' is not listed (have: {', '.join(sorted(versions))})")
        return Path(self.root) / location / versions[location] / "map.gpkg"


@lru_cache(maxsize=16)
def _load_map_cached(path: str, location: str, mtime_ns: int) -> VectorMap:
    return VectorMap(path, location)


def load_map(maps_root: Union[str, Path], location: str) -> VectorMap:
    """The `VectorMap` of a location under a maps root, loaded once per process (and per file version)."""
    path = MapsRoot(Path(maps_root)).map_file(location)
    if not path.is_file():
        raise NuPlanDataError(path, f"map file of location '{location}' does not exist")
    return _load_map_cached(str(path.resolve()), location, path.stat().st_mtime_ns)
