"""A spatial index over one devkit map's vector layers: `get_proximal_map_objects`' square query without pandas.

`NuPlanMap.get_proximal_map_objects(point, r, layers)` filters each layer's GeoDataFrame with
`frame.geometry.intersects(box(x ± r, y ± r))` and looks every hit up again by id; through pandas that costs
milliseconds per layer and call, every planning step. `MapIndex` reads each layer's ids and geometries once (the
devkit keeps the layers in memory anyway), puts them in a shapely `STRtree` and answers the same square with the same
GEOS `intersects` predicate (evaluated by the tree on its envelope candidates), in layer order: the same ids as the
devkit's query, at any ego position (the index covers the whole map, so no area has to be re-queried when the ego
moves). It also keeps a per-map memo for what callers convert from the map's objects once (lanes, polygons).

A map API without the devkit's vector layers (another `AbstractMap` implementation) is answered by its own
`get_proximal_map_objects`. Every devkit import is lazy.
"""
from __future__ import annotations

import threading
import weakref
from typing import Any, Callable, Dict, Hashable, List, Optional, Tuple

import numpy as np
import shapely
from shapely import STRtree


class MapIndex:
    """Square queries and a conversion memo for one devkit map API (shared: use `MapIndex.of`).

    :param map_api: a devkit `AbstractMap` (`NuPlanMap` gets the index; others fall back to their own query).
    """

    _cache: "weakref.WeakKeyDictionary[Any, MapIndex]" = weakref.WeakKeyDictionary()
    _lock = threading.Lock()

    def __init__(self, map_api: Any) -> None:
        self.map_api = map_api
        self.indexed = hasattr(map_api, "_get_vector_map_layer")  # False: every query goes to the map API
        self._layers: Dict[Any, Tuple[List[Any], np.ndarray, Optional[STRtree]]] = {}
        self._memo: Dict[Hashable, Any] = {}

    @classmethod
    def of(cls, map_api: Any) -> "MapIndex":
        """The (shared) index of `map_api`, created on first use; layers are read when first queried."""
        with cls._lock:
            index = cls._cache.get(map_api)
            if index is None:
                index = cls._cache[map_api] = cls(map_api)
            return index

    def _layer(self, layer: Any) -> Tuple[List[Any], np.ndarray, Optional[STRtree]]:
        entry = self._layers.get(layer)
        if entry is None:
            frame = self.map_api._get_vector_map_layer(layer)
            ids = frame["fid"].tolist()
            geometries = np.asarray(frame.geometry.to_numpy(), dtype=object)
            entry = self._layers[layer] = (ids, geometries, STRtree(geometries) if len(ids) else None)
        return entry

    def ids(self, layer: Any, x: float, y: float, half_size: float) -> List[Any]:
        """Ids (layer order) of `layer`'s objects whose geometry intersects the square [x ± half_size]²."""
        if not self.indexed:
            return [obj.id for obj in self._proximal(layer, x, y, half_size)]
        ids, geometries, tree = self._layer(layer)
        if tree is None:
            return []
        patch = shapely.box(x - half_size, y - half_size, x + half_size, y + half_size)
        rows = np.sort(np.asarray(tree.query(patch, predicate="intersects"), dtype=np.int64))
        return [ids[row] for row in rows]

    def objects(self, layer: Any, x: float, y: float, half_size: float) -> List[Any]:
        """The devkit map objects of `ids` (what `get_proximal_map_objects` returns for `layer`)."""
        if not self.indexed:
            return self._proximal(layer, x, y, half_size)
        return [self.map_api.get_map_object(i, layer) for i in self.ids(layer, x, y, half_size)]

    def _proximal(self, layer: Any, x: float, y: float, half_size: float) -> List[Any]:
        from nuplan.common.actor_state.state_representation import Point2D

        return list(self.map_api.get_proximal_map_objects(Point2D(x, y), half_size, [layer])[layer])

    def memo(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """`make()` computed once per map and key (values are shared: keep them read-only)."""
        value = self._memo.get(key)
        if value is None:
            value = self._memo[key] = make()
        return value
