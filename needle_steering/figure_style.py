"""
The figures' house style, shared by every figure of the package: plans, runs, studies.

The resolution, centimetre tick labels over data in metres (the unit clinicians read), the
colour-blind safe palette and the colours of obstacles and unreached targets, the rc settings,
the 3D axes, and the PNG write that leaves a whole file or none. matplotlib is imported inside
the functions, so importing this module never loads it.
"""

from __future__ import annotations

import os

import numpy as np

from .core.plan import write_file_atomic

DPI = 200
CM = 100.0             # tick labels in cm, data in m
# Colour-blind safe (Okabe-Ito, then Tol); red stays free for unreached targets.
PALETTE = ('#0072B2', '#E69F00', '#009E73', '#CC79A7', '#56B4E9', '#882255', '#999933',
           '#332288', '#44AA99', '#AA4499', '#117733', '#6699CC')
UNREACHED = '#D62728'
OBSTACLE_FACE = '#B0B0B0'
OBSTACLE_EDGE = '#505050'
STATE_3D_COLORS = ('#202020', '#1F5FBF')   # r_i on a trunk, r_i2 on a branch (Fig. 5.3)
# Light grids (mplot3d reads them when an axes is made) and crisp small type.
STYLE = {'grid.color': '0.88', 'grid.linewidth': 0.4, 'font.size': 8,
         'axes.titlesize': 9, 'axes.labelsize': 8, 'xtick.labelsize': 7.5,
         'ytick.labelsize': 7.5}


def _cm_formatter():
    from matplotlib.ticker import FuncFormatter
    return FuncFormatter(lambda v, _: f'{v * CM:.4g}'.replace('-', '\u2212'))


def style_3d_axes(ax, lo: np.ndarray, hi: np.ndarray, title: str, zoom: float) -> None:
    """Give a 3D axes the box [lo, hi] [m] at true aspect, cm ticks, clear panes, labels."""
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo, zoom=zoom)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_formatter(_cm_formatter())
        axis.set_pane_color((1.0, 1.0, 1.0, 0.0))
    ax.set_xlabel('x [cm]', labelpad=-2)
    ax.set_ylabel('y [cm]', labelpad=-2)
    ax.set_zlabel('z, insertion depth [cm]', labelpad=2)
    ax.tick_params(pad=0)
    ax.set_title(title)


def save_png_atomic(fig, placers: list, path: str | os.PathLike) -> None:
    """Lay out, place the labels, and write the PNG whole or not at all (temp file, rename)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.canvas.draw()
    # Freeze the layout so the labels placed on it stay where they were put.
    fig.set_layout_engine('none')
    for place in placers:
        place()
    try:
        write_file_atomic(path, lambda f: fig.savefig(f, format='png', dpi=DPI,
                                                      bbox_inches='tight', pad_inches=0.05),
                          binary=True)
    finally:
        fig.clear()
