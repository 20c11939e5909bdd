"""A picture of every town of the synthetic world (local frame): drivable area, lanes, lane connectors by junction
kind, crosswalks, stop lines and the car park.

`python -m rapid_planner.data.synthetic.town_figure OUT.png` writes one panel per town.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Dict, Union

import shapely

from rapid_planner.data.synthetic.layouts import HELD_OUT_TOWNS, TOWNS
from rapid_planner.data.synthetic.town import STOP_PED_CROSSING, Town
from rapid_planner.figures import pyplot, save_figure

KIND_COLOURS = {"signal": "tab:red", "stop": "tab:orange", "merge": "tab:purple"}


def _fill(ax, polygon, **kw) -> None:
    """Fill a (multi)polygon, its holes left white."""
    for g in getattr(polygon, "geoms", [polygon]):
        ax.fill(*g.exterior.xy, **kw)
        for hole in g.interiors:
            ax.fill(*hole.xy, color="white", lw=0)


def plot_town(town: Town, ax, title: str = "") -> None:
    """Draw `town` on the matplotlib axes `ax`."""
    _fill(ax, town.drivable_area(), color="0.85", lw=0)
    for a in town.carparks:
        _fill(ax, shapely.Polygon(a.polygon), color="tab:olive", alpha=0.4, lw=0)
    for c in town.crosswalks:
        _fill(ax, shapely.Polygon(c.polygon), color="white", alpha=0.9, lw=0)
    for a in town.stop_lines:
        colour = "tab:blue" if a.attrs["stop_polygon_type_fid"] == STOP_PED_CROSSING else "k"
        _fill(ax, shapely.Polygon(a.polygon), color=colour, lw=0)
    for lane in town.plain_lanes():
        ax.plot(lane.centerline[:, 0], lane.centerline[:, 1], color="tab:gray", lw=0.6)
    kinds = {j.index: j.kind for j in town.junctions}
    for c in town.connectors():
        ax.plot(c.centerline[:, 0], c.centerline[:, 1], color=KIND_COLOURS[kinds[c.junction]], lw=0.5)
    for j in town.junctions:
        ax.annotate(f"{j.name} ({j.kind})", j.centre + 22.0, fontsize=6)
    ax.set_title(title, fontsize=8)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)


def save_towns_figure(path: Union[str, Path], towns: Dict[str, Town] = None) -> Path:
    """One panel per town (location: layout name), written to `path` (PNG)."""
    plt = pyplot()
    towns = towns or {loc: Town(layout) for loc, layout in TOWNS.items()}
    cols = 3
    rows = -(-len(towns) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 4.6 * rows), squeeze=False)
    for ax in axes.ravel()[len(towns):]:
        ax.axis("off")
    for ax, (loc, town) in zip(axes.ravel(), towns.items()):
        held = " — held out" if loc in HELD_OUT_TOWNS else ""
        plot_town(town, ax, f"{loc}: {town.layout.name}{held}")
    return save_figure(fig, path, dpi=140)


if __name__ == "__main__":
    print(save_towns_figure(sys.argv[1] if len(sys.argv) > 1 else "results/world/towns.png"))
