"""Write a town as a nuPlan GPKG map (`map.gpkg`) and the maps-root layout with `nuplan-maps-v1.0.json` (one town per
location).

Layers and columns follow the nuPlan map schema that `GPKGMapsDB` / `NuPlanMap` read (object id = GPKG fid):
lanes_polygons, lane_connectors, gen_lane_connectors_scaled_width_polygons, baseline_paths, boundaries,
lane_groups_polygons, lane_group_connectors, intersections, stop_polygons, crosswalks, walkways, carpark_areas,
road_segments, generic_drivable_areas and a `meta` table with the projected CRS.
"""
from __future__ import annotations

import json

from pathlib import Path
from typing import Dict, List, Mapping, Sequence

import numpy as np
import pyogrio
import shapely
from pyogrio.raw import write

from rapid_planner.data.synthetic.layouts import HELD_OUT_LOCATION
from rapid_planner.data.synthetic.town import TURN_TYPES, Town

# The four locations the devkit's GPKGMapsDB always opens: location -> (map version, EPSG of its UTM zone).
NUPLAN_LOCATIONS: Dict[str, tuple] = {
    "sg-one-north": ("9.17.1964", 32648),
    "us-ma-boston": ("9.12.1817", 32619),
    "us-nv-las-vegas-strip": ("9.15.1915", 32611),
    "us-pa-pittsburgh-hazelwood": ("9.17.1937", 32617),
}
# Every location written: the four, plus the held-out town's own location (the devkit opens any location listed in
# nuplan-maps-v1.0.json by name; it only insists on finding the four).
MAP_LOCATIONS: Dict[str, tuple] = {**NUPLAN_LOCATIONS, HELD_OUT_LOCATION: ("1.0.0", 32632)}
MAP_VERSION = "nuplan-maps-v1.0"
# A fixed GPKG "last_change" stamp so that the same town gives the same bytes.
_FIXED_DATE = "2021-06-01T00:00:00.000Z"


def _layer(path: Path, name: str, geoms: Sequence[shapely.Geometry], fids: Sequence[int],
           columns: Dict[str, Sequence], geometry_type: str, epsg: int) -> None:
    fields = ["fid"] + list(columns)
    data = [np.asarray(fids, dtype=np.int64)] + [np.asarray(v) for v in columns.values()]
    write(str(path), shapely.to_wkb(np.asarray(geoms, dtype=object)), data, fields, layer=name, driver="GPKG",
          geometry_type=geometry_type, crs=f"EPSG:{epsg}", append=path.exists(), promote_to_multi=False)


def write_map_gpkg(town: Town, path: Path, epsg: int) -> None:
    """Write `town` (in its UTM placement) to a new GPKG file `path`."""
    pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": _FIXED_DATE, "OGR_SQLITE_JOURNAL": "OFF"})
    if path.exists():
        path.unlink()
    g = town.to_global
    poly = lambda pts: shapely.Polygon(g(pts))  # noqa: E731
    line = lambda pts: shapely.LineString(g(pts))  # noqa: E731

    bfids = sorted(town.boundaries)
    _layer(path, "boundaries", [line(town.boundaries[f]) for f in bfids], bfids,
           {"boundary_type_fid": np.full(len(bfids), 2)}, "LineString", epsg)
    lanes = sorted(town.plain_lanes(), key=lambda l: l.fid)
    _layer(path, "lanes_polygons", [poly(l.polygon) for l in lanes], [l.fid for l in lanes], {
        "lane_fid": [l.fid for l in lanes], "lane_group_fid": [l.roadblock for l in lanes],
        "lane_index": [l.lane_index for l in lanes], "speed_limit_mps": [float(l.speed_limit) for l in lanes],
        "left_boundary_fid": [l.left_boundary for l in lanes], "right_boundary_fid": [l.right_boundary for l in lanes],
        "lane_type_fid": np.zeros(len(lanes), dtype=np.int64)}, "Polygon", epsg)
    rbs = sorted((r for r in town.roadblocks.values() if not r.is_connector), key=lambda r: r.fid)
    _layer(path, "lane_groups_polygons", [poly(r.polygon) for r in rbs], [r.fid for r in rbs], {}, "Polygon", epsg)
    segs = town.road_segments
    _layer(path, "road_segments", [poly(a.polygon) for a in segs], [a.fid for a in segs],
           {"lane_group_fids": np.array([a.attrs["lane_group_fids"] for a in segs], dtype=object)}, "Polygon", epsg)
    js = town.junctions
    _layer(path, "intersections", [poly(j.polygon) for j in js], [j.fid for j in js],
           {"intersection_type_fid": np.ones(len(js), dtype=np.int64)}, "Polygon", epsg)
    rbcs = sorted((r for r in town.roadblocks.values() if r.is_connector), key=lambda r: r.fid)
    _layer(path, "lane_group_connectors", [poly(r.polygon) for r in rbcs], [r.fid for r in rbcs], {
        "from_lane_group_fid": [r.from_roadblock for r in rbcs], "to_lane_group_fid": [r.to_roadblock for r in rbcs],
        "intersection_fid": [r.intersection for r in rbcs]}, "Polygon", epsg)
    conns = sorted(town.connectors(), key=lambda l: l.fid)
    _layer(path, "lane_connectors", [line(c.centerline) for c in conns], [c.fid for c in conns], {
        "exit_lane_fid": [c.exit_lane for c in conns], "entry_lane_fid": [c.entry_lane for c in conns],
        "exit_lane_group_fid": [town.lanes[c.exit_lane].roadblock for c in conns],
        "entry_lane_group_fid": [town.lanes[c.entry_lane].roadblock for c in conns],
        "lane_group_connector_fid": [c.roadblock for c in conns], "intersection_fid": [c.intersection for c in conns],
        "traffic_light_stop_line_fids": np.array([",".join(map(str, c.stop_lines)) if c.signalised else ""
                                                  for c in conns], dtype=object),
        "speed_limit_mps": [float(c.speed_limit) for c in conns],
        "turn_type_fid": [TURN_TYPES[c.turn] for c in conns]}, "LineString", epsg)
    _layer(path, "gen_lane_connectors_scaled_width_polygons", [poly(c.polygon) for c in conns],
           [c.polygon_fid for c in conns], {
               "lane_connector_fid": [c.fid for c in conns], "left_boundary_fid": [c.left_boundary for c in conns],
               "right_boundary_fid": [c.right_boundary for c in conns],
               "baseline_path_fid": [c.baseline_fid for c in conns]}, "Polygon", epsg)
    allseg = lanes + conns
    _layer(path, "baseline_paths", [line(l.centerline) for l in allseg], [l.baseline_fid for l in allseg], {
        "lane_fid": np.array([float(l.fid) if not l.is_connector else np.nan for l in allseg]),
        "lane_connector_fid": np.array([float(l.fid) if l.is_connector else np.nan for l in allseg]),
        "path_type_fid": np.zeros(len(allseg), dtype=np.int64)}, "LineString", epsg)
    sl = town.stop_lines
    _layer(path, "stop_polygons", [poly(a.polygon) for a in sl], [a.fid for a in sl], {
        "stop_polygon_type_fid": [a.attrs["stop_polygon_type_fid"] for a in sl],
        "lane_connector_fids": np.array([a.attrs["lane_connector_fids"] for a in sl], dtype=object)}, "Polygon", epsg)
    cw = town.crosswalks
    _layer(path, "crosswalks", [poly(c.polygon) for c in cw], [c.fid for c in cw], {}, "Polygon", epsg)
    ww = town.walkways
    _layer(path, "walkways", [poly(a.polygon) for a in ww], [a.fid for a in ww], {}, "Polygon", epsg)
    cp = town.carparks
    _layer(path, "carpark_areas", [poly(a.polygon) for a in cp], [a.fid for a in cp],
           {"heading": [float(town.heading_to_global(a.attrs["heading"])) for a in cp]}, "Polygon", epsg)
    ga = town.generic_areas
    _layer(path, "generic_drivable_areas", [poly(a.polygon) for a in ga], [a.fid for a in ga], {}, "Polygon", epsg)
    write(str(path), None, [np.array([1, 2], dtype=np.int64), np.array(["projectedCoordSystem",
                                                                         "geographicCoordSystem"], dtype=object),
                            np.array([f"EPSG:{epsg}", "EPSG:4326"], dtype=object)], ["fid", "key", "value"],
          layer="meta", driver="GPKG", append=True)


def write_maps_root(towns: Mapping[str, Town], maps_root: Path) -> List[Path]:
    """Write `nuplan-maps-v1.0.json` and one `map.gpkg` per location of `towns` (location -> its town, in its zone's
    EPSG).

    Returns the written gpkg paths."""
    maps_root.mkdir(parents=True, exist_ok=True)
    meta = {}
    written = []
    for loc, town in towns.items():
        if loc not in MAP_LOCATIONS:
            raise ValueError(f"no map version / EPSG known for location {loc!r} (known: {sorted(MAP_LOCATIONS)})")
        version, epsg = MAP_LOCATIONS[loc]
        out = maps_root / loc / version / "map.gpkg"
        out.parent.mkdir(parents=True, exist_ok=True)
        write_map_gpkg(town, out, epsg)
        meta[loc] = {"version": version, "layers": {}}
        written.append(out)
    (maps_root / f"{MAP_VERSION}.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return written



