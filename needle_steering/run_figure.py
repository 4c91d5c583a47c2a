"""
The figure of one executed closed-loop run in 3D (thesis Fig. 5.3).

Below both commands that draw it: `simulate --plot` (an in-process run) and `report --plot`
(a recorded bag).
"""

from __future__ import annotations

from collections.abc import Sequence
import os

import numpy as np

from .core.scene import Scene


def _sphere_mesh(center: np.ndarray, radius: float) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, 25), np.linspace(0.0, np.pi, 13))
    unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=0)
    return center[:, None, None] + radius * unit


def _draw_obstacles(ax, obstacles) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .figure_style import OBSTACLE_EDGE, OBSTACLE_FACE

    faces = (0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)
    for obstacle in obstacles:
        if obstacle.kind == 'sphere':
            ax.plot_surface(*_sphere_mesh(obstacle.center, obstacle.radius),
                            color=OBSTACLE_FACE, alpha=0.35, linewidth=0, shade=True, zorder=2)
        elif obstacle.kind == 'box':
            lo = np.where(np.isfinite(obstacle.box_min), obstacle.box_min, -5e-4)
            hi = np.where(np.isfinite(obstacle.box_max), obstacle.box_max, 5e-4)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])])
            ax.add_collection3d(Poly3DCollection([corners[list(f)] for f in faces],
                                                 fc=OBSTACLE_FACE, ec=OBSTACLE_EDGE,
                                                 alpha=0.3, linewidths=0.5, zorder=2))


def plot_run(path: str | os.PathLike, *, path_points: np.ndarray,
             initial_targets: np.ndarray, final_targets: np.ndarray,
             target_names: Sequence[str], reach_order: Sequence[str],
             retraction_states: np.ndarray, title: str, scene: Scene | None = None) -> None:
    """
    Draw one executed run in 3D (thesis Fig. 5.3) and write it as a PNG atomically.

    :param path_points: the executed needle path, (P, 3) [m]; NaN rows break the line
    :param initial_targets: target positions at the start, (n, 3) [m] (dots)
    :param final_targets: target positions when reached, else at the end, (n, 3) (circles)
    :param target_names: the n names, scene order
    :param reach_order: names of the reached targets in the order they were reached
    :param retraction_states: (R, 3) [m] (crosses)
    :param title: the figure title
    :param scene: draws the workspace and the obstacles (at t = 0); None: fit the data
    """
    from matplotlib import rc_context
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from .figure_style import (DPI, PALETTE, save_png_atomic, STATE_3D_COLORS, STYLE,
                               style_3d_axes, UNREACHED)

    points = np.asarray(path_points, dtype=float).reshape(-1, 3)
    initial = np.asarray(initial_targets, dtype=float).reshape(-1, 3)
    final = np.asarray(final_targets, dtype=float).reshape(-1, 3)
    states = np.asarray(retraction_states, dtype=float).reshape(-1, 3)
    rank = {name: k + 1 for k, name in enumerate(reach_order)}
    with rc_context(STYLE):
        fig = Figure(figsize=(4.8, 6.2), dpi=DPI, layout='constrained')
        ax = fig.add_subplot(projection='3d')
        ax.computed_zorder = False
        ax.view_init(elev=18, azim=-58)
        if scene is not None:
            lo, hi = scene.workspace.min.copy(), scene.workspace.max.copy()
            _draw_obstacles(ax, [o.at(0.0) for o in scene.obstacles])
            ax.scatter(*scene.entry_position, marker='^', s=40, facecolor='white',
                       edgecolor='black', depthshade=False, zorder=5)
        else:
            data = np.vstack([points, initial, final])
            data = data[np.all(np.isfinite(data), axis=1)]
            lo, hi = data.min(axis=0), data.max(axis=0)
        # A 2D scene is the plane x = 0: give the unbounded axis a thin slab.
        span = np.where(np.isfinite(hi - lo), hi - lo, 0.0)
        pad = np.maximum(0.05 * span.max(), 1e-3)
        lo = np.where(np.isfinite(lo) & (span > 0), lo, -pad)
        hi = np.where(np.isfinite(hi) & (span > 0), hi, pad)
        ax.plot(*points.T, color=PALETTE[0], lw=1.3, zorder=3)
        reached = np.array([name in rank for name in target_names], dtype=bool)
        ax.scatter(*initial.T, marker='o', s=10, color=PALETTE[4], depthshade=False, zorder=5)
        ax.scatter(*final[reached].T, marker='o', s=34, facecolor='none',
                   edgecolor=PALETTE[0], linewidths=1.0, depthshade=False, zorder=5)
        if np.any(~reached):
            ax.scatter(*final[~reached].T, marker='x', s=30, linewidths=1.6, color=UNREACHED,
                       depthshade=False, zorder=5)
        if len(states):
            ax.scatter(*states.T, marker='x', s=16, linewidths=1.0, color=STATE_3D_COLORS[0],
                       depthshade=False, zorder=4)
        for name, p in zip(target_names, final):
            label = f' {name}' + (f' ({rank[name]})' if name in rank else '')
            ax.text(*p, label, fontsize=6.5, color='black' if name in rank else UNREACHED,
                    zorder=6)
        style_3d_axes(ax, lo, hi, title, zoom=1.05)
        handles = [Line2D([], [], color=PALETTE[0], lw=1.3, label='executed needle path'),
                   Line2D([], [], ls='', marker='o', ms=3, color=PALETTE[4],
                          label='target at the start'),
                   Line2D([], [], ls='', marker='o', ms=5.5, mfc='none', mec=PALETTE[0],
                          label='target when reached (reach order)')]
        if len(states):
            handles.append(Line2D([], [], ls='', marker='x', ms=5, mew=1.0,
                                  color=STATE_3D_COLORS[0], label='retraction state'))
        if np.any(~reached):
            handles.append(Line2D([], [], ls='', marker='x', ms=6, mew=1.6, color=UNREACHED,
                                  label='not reached'))
        fig.legend(handles=handles, loc='outside lower center', ncols=2, fontsize=7,
                   frameon=False)
        save_png_atomic(fig, [], path)
