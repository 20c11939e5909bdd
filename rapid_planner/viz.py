"""Bird's-eye-view pictures of a `Scene` in the ego frame, with optional candidate trajectories, and atomic PNG writes.

    from rapid_planner.viz import plot_scene, save_scene_png
    save_scene_png("scene.png", scene, candidates_m=out.candidates, q=out.q, selected=out.index)

The picture is centred on the current ego rear axle with +x along the ego heading (the frame of DiffusionPlanner's
features and of RAPiD's candidates): lanes and lane connectors (centrelines, boundaries; lanes on the route
highlighted), crosswalks, stop lines and car parks, the current agent boxes coloured by type with a short trail of
their observed history, static objects, the ego box and the mission goal when it is in view. Candidates `[K, F, ≥2]`
(metres, ego frame) are thin lines coloured by their critic value `q` when given, and the `selected` one is thick.

matplotlib is imported inside the functions (Agg backend), so importing this module needs numpy only.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Optional, Sequence, Union

import numpy as np

from rapid_planner.data.scene import AgentType, Scene
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.boxes import FRONT_LEFT, FRONT_RIGHT, box_corners
from rapid_planner.figures import pyplot, save_figure
from rapid_planner.geometry.frames import points_to_ego_frame

PathLike = Union[str, "os.PathLike[str]"]


@dataclass(frozen=True)
class SceneStyle:
    """Colours and line widths of the bird's-eye view."""

    lane_color: str = "#b0b0b0"  # lane / connector centrelines
    boundary_color: str = "#d8d8d8"  # lane boundaries
    route_color: str = "#5b9bd5"  # centrelines of lanes whose roadblock is on the route
    crosswalk_color: str = "#f2e6b8"  # crosswalk fill
    stop_line_color: str = "#e8a0a0"  # stop-polygon fill
    car_park_color: str = "#eeeeee"  # car-park fill
    vehicle_color: str = "#1f77b4"  # vehicle boxes
    pedestrian_color: str = "#ff7f0e"  # pedestrian boxes
    bicycle_color: str = "#2ca02c"  # bicycle boxes
    static_color: str = "#555555"  # static-object boxes
    ego_color: str = "#d62728"  # ego box
    candidate_color: str = "#9467bd"  # candidates when no q is given
    selected_color: str = "#e31a1c"  # the selected candidate
    candidate_width: float = 0.8  # [pt] candidate line width
    selected_width: float = 3.0  # [pt] selected candidate line width
    colormap: str = "viridis"  # colormap of q


AGENT_COLORS = {AgentType.VEHICLE: "vehicle_color", AgentType.PEDESTRIAN: "pedestrian_color",
                AgentType.BICYCLE: "bicycle_color"}


def _near(points: np.ndarray, reach: float) -> bool:
    """Whether any of the ego-frame points [P, 2] lies in the square of half-side `reach`."""
    return len(points) > 0 and bool(np.any(np.max(np.abs(points), axis=-1) <= reach))


def _check_candidates(candidates_m, q, selected):
    """Validate and convert the candidate arguments → (candidates [K, F, 2] or None, q [K] or None, selected)."""
    if candidates_m is None:
        if q is not None or selected is not None:
            raise ValueError("plot_scene: q and selected need candidates_m")
        return None, None, None
    cand = np.asarray(candidates_m, dtype=float)
    if cand.ndim != 3 or cand.shape[-1] < 2:
        raise ValueError(f"plot_scene: candidates_m must be [K, F, >=2] (metres, ego frame), got shape {cand.shape}")
    k = cand.shape[0]
    q_arr = None
    if q is not None:
        q_arr = np.asarray(q, dtype=float).reshape(-1)
        if q_arr.shape[0] != k:
            raise ValueError(f"plot_scene: q must have one value per candidate ({k}), got {q_arr.shape[0]}")
    if selected is not None:
        selected = int(selected)
        if not 0 <= selected < k:
            raise ValueError(f"plot_scene: selected={selected} is not a candidate index (K={k})")
    return cand[..., :2], q_arr, selected


def plot_scene(scene: Scene, candidates_m=None, selected: Optional[int] = None, q=None, ax=None,
               radius: float = 60.0, title: str = "", style: SceneStyle = SceneStyle(),
               vehicle: VehicleParameters = VehicleParameters()):
    """Draw `scene` in the ego frame on `ax` (a new figure when None) and return the axes.

    :param candidates_m: [K, F, >=2] candidate trajectories (x, y in metres, ego frame; extra columns ignored).
    :param selected: index of the selected candidate, drawn thick.
    :param q: [K] values colouring the candidates (a colour bar is added).
    :param radius: [m] half-side of the square view around the ego.
    """
    plt = pyplot()
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cand, q_arr, selected = _check_candidates(candidates_m, q, selected)
    if ax is None:
        _, ax = plt.subplots(figsize=(7.0, 7.0))
    anchor = np.asarray(scene.ego.current, dtype=float)
    reach = 1.5 * radius  # elements with no point this close are skipped (drawing would clip them anyway)

    def to_ego(points) -> np.ndarray:
        return points_to_ego_frame(np.asarray(points, dtype=float).reshape(-1, 2), anchor)

    def polygons(rings: Sequence[np.ndarray], color: str, z: float) -> None:
        local = [p for p in (to_ego(r) for r in rings) if _near(p, reach)]
        if local:
            ax.add_collection(PolyCollection(local, facecolors=color, edgecolors="none", zorder=z))

    polygons(scene.map.car_parks, style.car_park_color, 0.5)
    polygons(scene.map.crosswalks, style.crosswalk_color, 0.7)
    polygons(scene.map.stop_lines, style.stop_line_color, 0.8)

    route = set(scene.route_roadblock_ids)
    centres: List[np.ndarray] = []
    route_centres: List[np.ndarray] = []
    bounds: List[np.ndarray] = []
    for lane in scene.map.lanes:
        centre = to_ego(lane.centerline)
        if not _near(centre, reach):
            continue
        (route_centres if lane.roadblock_id in route else centres).append(centre)
        bounds += [to_ego(lane.left_boundary), to_ego(lane.right_boundary)]
    ax.add_collection(LineCollection(bounds, colors=style.boundary_color, linewidths=0.6, zorder=1))
    ax.add_collection(LineCollection(centres, colors=style.lane_color, linewidths=0.8, linestyles="--", zorder=2))
    ax.add_collection(LineCollection(route_centres, colors=style.route_color, linewidths=2.0, alpha=0.8, zorder=2))

    agents = scene.agents
    if len(agents):
        now = np.asarray(agents.valid[:, -1], bool)
        pose, size, types = agents.pose[now, -1], agents.size[now, -1], np.asarray(agents.types)[now]
        center = to_ego(pose[:, :2])
        keep = np.max(np.abs(center), axis=-1) <= reach
        center, heading = center[keep], pose[keep, 2] - anchor[2]
        size, types = size[keep], types[keep]
        corners = box_corners(center, heading, size[:, 1], size[:, 0])
        colors = [getattr(style, AGENT_COLORS.get(int(t), "vehicle_color")) for t in types]
        ax.add_collection(PolyCollection(list(corners), facecolors=colors, edgecolors="black", linewidths=0.4,
                                         alpha=0.85, zorder=4))
        front = (corners[:, FRONT_LEFT] + corners[:, FRONT_RIGHT]) / 2.0  # heading tick: centre → front edge
        ax.add_collection(LineCollection(list(np.stack([center, front], axis=1)), colors="black", linewidths=0.6,
                                         zorder=5))
        trails = []
        for i in np.flatnonzero(now)[keep]:
            seen = np.asarray(agents.valid[i], bool)
            if seen.sum() > 1:
                trails.append(to_ego(agents.pose[i, seen, :2]))
        if trails:
            ax.add_collection(LineCollection(trails, colors="black", linewidths=0.5, alpha=0.3, zorder=3))

    static = scene.static_objects
    if len(static):
        center = to_ego(static.pose[:, :2])
        corners = box_corners(center, static.pose[:, 2] - anchor[2], static.size[:, 1], static.size[:, 0])
        ax.add_collection(PolyCollection(list(corners), facecolors=style.static_color, edgecolors="black",
                                         linewidths=0.4, zorder=4))

    ego_box = box_corners(np.array([[vehicle.rear_axle_to_center, 0.0]]), np.zeros(1), vehicle.length,
                          vehicle.width)
    ax.add_collection(PolyCollection(list(ego_box), facecolors=style.ego_color, edgecolors="black", linewidths=0.8,
                                     zorder=6))

    if scene.mission_goal is not None:
        goal = to_ego(np.asarray(scene.mission_goal)[:2])[0]
        if np.max(np.abs(goal)) <= radius:
            ax.plot([goal[0]], [goal[1]], marker="*", markersize=14, color="gold", markeredgecolor="black", zorder=7)

    handles = [Line2D([], [], color=style.lane_color, linestyle="--", label="lane"),
               Line2D([], [], color=style.route_color, linewidth=2.0, label="route lane"),
               Patch(color=style.vehicle_color, label="vehicle"),
               Patch(color=style.pedestrian_color, label="pedestrian"),
               Patch(color=style.bicycle_color, label="bicycle"),
               Patch(color=style.static_color, label="static object"),
               Patch(color=style.ego_color, label="ego")]
    if cand is not None:
        if q_arr is not None:
            from matplotlib.colors import Normalize

            lo, hi = float(np.nanmin(q_arr)), float(np.nanmax(q_arr))
            norm = Normalize(lo, hi if hi > lo else lo + 1e-9)
            lines = LineCollection(list(cand), cmap=style.colormap, norm=norm, linewidths=style.candidate_width,
                                   alpha=0.9, zorder=8)
            lines.set_array(q_arr)
            ax.add_collection(lines)
            plt.colorbar(lines, ax=ax, fraction=0.046, pad=0.04, label="critic value q")
        else:
            ax.add_collection(LineCollection(list(cand), colors=style.candidate_color, linewidths=style.candidate_width,
                                             alpha=0.7, zorder=8))
        handles.append(Line2D([], [], color=style.candidate_color if q_arr is None else "#21918c",
                              linewidth=style.candidate_width, label=f"candidates (K={len(cand)})"))
        if selected is not None:
            ax.plot(cand[selected, :, 0], cand[selected, :, 1], color=style.selected_color,
                    linewidth=style.selected_width, zorder=9)
            handles.append(Line2D([], [], color=style.selected_color, linewidth=style.selected_width,
                                  label="selected"))

    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego heading)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title or scene.scenario_type or scene.token or "scene")
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
    return ax


def save_scene_png(path: PathLike, scene: Scene, candidates_m=None, selected: Optional[int] = None, q=None,
                   radius: float = 60.0, title: str = "", dpi: int = 100, **plot_kwargs: Any) -> Path:
    """`plot_scene` on a new figure, written to `path` as a PNG atomically; returns the path."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 7.0))
    try:
        plot_scene(scene, candidates_m=candidates_m, selected=selected, q=q, ax=ax, radius=radius, title=title,
                   **plot_kwargs)
    except BaseException:
        plt.close(fig)
        raise
    return save_figure(fig, path, dpi=dpi)


def save_scene_grid_png(path: PathLike, scenes: Sequence[Scene], titles: Sequence[str], radius: float = 60.0,
                        columns: int = 3, dpi: int = 90) -> Path:
    """`plot_scene` of several scenes side by side (no candidates), written to `path` as a PNG atomically."""
    if len(scenes) != len(titles) or not scenes:
        raise ValueError(f"save_scene_grid_png: {len(scenes)} scenes and {len(titles)} titles (need as many, >= 1)")
    plt = pyplot()
    cols = min(columns, len(scenes))
    rows = -(-len(scenes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 6.0 * rows), squeeze=False)
    try:
        for ax, scene, title in zip(axes.flat, scenes, titles):
            plot_scene(scene, ax=ax, radius=radius, title=title)
        for ax in list(axes.flat)[len(scenes):]:
            ax.axis("off")
        fig.tight_layout()
    except BaseException:
        plt.close(fig)
        raise
    return save_figure(fig, path, dpi=dpi)

