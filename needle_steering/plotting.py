"""
Figures of motion plans: the plan tree over its scene (thesis Figs. 4.7, 4.9 and 5.3).

2D scenes are drawn in the (y, z) plane, 3D scenes with mplot3d. Data stay in metres; the tick
labels show centimetres, the unit clinicians read. Trunks (full insertions from the entry) are
bold, branches thin, each full insertion and everything branching off it in one colour; the
retraction states where branches leave are marked, and each reached target carries its reach
order (the subscripts of Fig. 4.7). matplotlib is imported inside the functions, with the Agg
canvas and no pyplot, so the rest of the package never needs it. The style, the colours and
the PNG write that every figure shares (plans, runs, studies) are in figure_style.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
import math
import os

import numpy as np

from .core.kinematics import arc_points
from .core.plan import Plan
from .core.scene import Obstacle, ObstacleSet, Scene
from .figure_style import (_cm_formatter, CM, DPI, OBSTACLE_EDGE, OBSTACLE_FACE, PALETTE,
                           save_png_atomic, STATE_3D_COLORS, STYLE, style_3d_axes, UNREACHED)

POINT_STEP = 2e-4      # spacing of the points drawn along a segment [m]
TISSUE = '#FCFAF7'
ENTRY_OPTION = '#8C8C8C'   # entry candidates / region (scene.md), grey under the used ones
TRUNK_WIDTH = 2.2
BRANCH_WIDTH = 1.1
ORDER_GID = 'reach-order'


@dataclass(frozen=True)
class _Tree:
    """What the figure needs from a plan, in world coordinates [m]."""

    points: tuple[np.ndarray, ...]   # per segment, (n, 3)
    insertion: np.ndarray            # per segment: index of its full insertion
    trunk: np.ndarray                # per segment: on the path of a full insertion
    states: np.ndarray               # (R, 3) retraction states where branches leave
    state_on_trunk: np.ndarray       # (R,) bool
    order: dict[str, int]            # target name -> reach order, from 1
    reach_insertion: dict[str, int]  # target name -> insertion that reached it
    insertions: int


def _tree(plan: Plan) -> _Tree:
    """
    Read the drawing of a plan from its segments and actions.

    A trunk is what a full insertion drives from the entry up to its first `reach`; the
    retraction states are the segment ends a branch leaves from after a retraction, or that
    have more than one child (docs/plan.md).
    """
    index = {s.id: i for i, s in enumerate(plan.segments)}
    parent_of = {s.id: s.parent for s in plan.segments}
    root_of: dict[int, int] = {}
    for sid in parent_of:
        path = []
        while sid not in root_of and parent_of.get(sid) is not None:
            path.append(sid)
            sid = parent_of[sid]
        root = root_of.get(sid, sid)
        root_of.update((p, root) for p in path + [sid])
    roots = []
    for action in plan.actions:
        sid = action.get('insert')
        if sid in index and plan.segments[index[sid]].parent is None and sid not in roots:
            roots.append(sid)
    roots += [s.id for s in plan.segments if s.parent is None and s.id not in roots]
    root_rank = {sid: k for k, sid in enumerate(roots)}
    insertion = np.array([root_rank.get(root_of[s.id], 0) for s in plan.segments], dtype=int)
    trunk = np.zeros(len(plan.segments), dtype=bool)
    states: list[int] = []
    order: dict[str, int] = {}
    reach_insertion: dict[str, int] = {}
    on_trunk = retracted = False
    tip = None
    for action in plan.actions:
        if 'insert' in action and action['insert'] in index:
            i = index[action['insert']]
            parent = plan.segments[i].parent
            on_trunk = on_trunk or parent is None
            trunk[i] |= on_trunk
            if parent is not None and retracted and parent not in states:
                states.append(parent)
            retracted = False
            tip = i
        elif 'retract_to' in action:
            retracted = True
        elif 'reach' in action:
            on_trunk = False
            name = action['reach']
            order.setdefault(name, len(order) + 1)
            if tip is not None:
                reach_insertion.setdefault(name, int(insertion[tip]))
    children = Counter(s.parent for s in plan.segments if s.parent is not None)
    states += [sid for sid, n in children.items() if n > 1 and sid not in states]
    points = []
    for s in plan.segments:
        n = max(2, int(math.ceil(s.length / POINT_STEP)) + 1)
        points.append(arc_points(s.start, np.array(s.length), np.array(s.curvature),
                                 np.array(s.phi), n))
    ends = np.array([plan.segments[index[sid]].end[:3, 3] for sid in states]).reshape(-1, 3)
    return _Tree(tuple(points), insertion, trunk, ends,
                 np.array([trunk[index[sid]] for sid in states], dtype=bool), order,
                 reach_insertion, max(1, len(roots)))


def _color(k: int) -> str:
    return PALETTE[k % len(PALETTE)]


def _default_title(plan: Plan, scene: Scene) -> str:
    reached = len(set(plan.reached))
    return (f'{scene.name}, {plan.strategy}\n'
            f'insertion length {plan.insertion_length * CM:.1f} cm, '
            f'{reached}/{len(scene.targets)} targets reached')


# --- Label placement -----------------------------------------------------------------------------

@dataclass
class _Label:
    """A target label: its name and, when reached, the reach order in a coloured badge."""

    xy: tuple[float, float]       # anchor in the axes' 2D data coordinates
    name: str
    color: str
    badge: str | None = None
    badge_color: str = 'black'


def _bbox_array(extents) -> np.ndarray:
    """Return (x0, y0, x1, y1) of the union of matplotlib Bbox objects."""
    boxes = np.array([[b.x0, b.y0, b.x1, b.y1] for b in extents])
    return np.array([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(),
                     boxes[:, 3].max()])


def _spots(gap_pt: float) -> list[tuple[float, float, float, float]]:
    """
    Return the candidate label spots, best first: (cos, sin, distance [pt], preference cost).

    Twelve directions close to the anchor, then eight farther out (with a leader line).
    """
    near = [0, 30, 330, 180, 150, 210, 60, 120, 300, 240, 90, 270]
    far = [0, 45, 315, 180, 135, 225, 90, 270]
    return ([(math.cos(math.radians(a)), math.sin(math.radians(a)), gap_pt, 0.3 * k)
             for k, a in enumerate(near)]
            + [(math.cos(math.radians(a)), math.sin(math.radians(a)), gap_pt + 8.0, 6.0 + 0.3 * k)
               for k, a in enumerate(far)])


def _label_artists(ax, lb: _Label, spot: tuple[float, float, float], leader_pt: float | None):
    """
    Draw one label at offset (cx, cy) * r [pt] from its anchor; return its artists.

    The label reads "name badge" and grows away from the anchor: the part nearer the
    anchor is placed, the other one is attached to it. With `leader_pt` a thin line joins
    the label to the anchor, stopping that far [pt] from it.
    """
    cx, cy, r = spot
    ha = 'left' if cx > 0.3 else 'right' if cx < -0.3 else 'center'
    va = 'bottom' if cy > 0.3 else 'top' if cy < -0.3 else 'center'
    leader = None
    if leader_pt is not None:
        # The line starts at the edge of the label that faces the anchor.
        leader = {'arrowstyle': '-', 'lw': 0.5, 'color': '0.35', 'shrinkA': 0.5,
                  'shrinkB': leader_pt,
                  'relpos': ({'left': 0.0, 'right': 1.0, 'center': 0.5}[ha],
                             {'bottom': 0.0, 'top': 1.0, 'center': 0.5}[va])}
    name = {'text': lb.name, 'fontsize': 7, 'color': lb.color}
    badge = {'text': lb.badge, 'fontsize': 5.5, 'color': 'white', 'fontweight': 'bold',
             'bbox': {'boxstyle': 'circle,pad=0.18', 'fc': lb.badge_color, 'ec': 'none'}}
    parts = [name] if lb.badge is None else [badge, name] if ha == 'right' else [name, badge]
    first = ax.annotate(xy=lb.xy, xycoords='data', xytext=(cx * r, cy * r),
                        textcoords='offset points', ha=ha, va=va, zorder=8,
                        annotation_clip=False, arrowprops=leader, **parts[0])
    artists = [first]
    if len(parts) == 2:
        left = ha == 'right'
        artists.append(ax.annotate(xy=(0.0 if left else 1.0, 0.5), xycoords=first,
                                   xytext=(-2.5 if left else 2.5, 0.0),
                                   textcoords='offset points', ha=ha if left else 'left',
                                   va='center', zorder=8, annotation_clip=False, **parts[1]))
    for artist in artists:
        artist.set_in_layout(False)
    return artists


def _place_labels(ax, labels: list[_Label], occupied: np.ndarray, gap_pt: float) -> None:
    """
    Place target labels around their anchors, greedily avoiding lines, markers and labels.

    Each label tries the spots of `_spots` and keeps the one whose box covers the fewest drawn
    points and other anchors, overlaps no label already placed and stays inside the axes.

    :param occupied: display coordinates of drawn points to keep clear, shape (n, 2)
    :param gap_pt: distance of the nearest spots from the anchor [pt]
    """
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    anchors = ax.transData.transform(np.array([lb.xy for lb in labels]).reshape(-1, 2))
    axes_box = ax.get_window_extent(renderer)
    px_per_pt = fig.dpi / 72.0
    pad = 1.5 * px_per_pt
    placed: list[np.ndarray] = []
    # Crowded labels first: they have the fewest good spots.
    crowd = [int(np.sum(np.linalg.norm(anchors - a, axis=1) < 40 * px_per_pt)) for a in anchors]
    for i in sorted(range(len(labels)), key=lambda i: -crowd[i]):
        others = np.delete(anchors, i, axis=0)
        # Measure the label once; its box at each spot follows from the alignment.
        artists = _label_artists(ax, labels[i], (1.0, 0.0, 0.0), None)
        name_width = artists[0].get_window_extent(renderer).width
        size = np.diff(_bbox_array([a.get_window_extent(renderer) for a in artists])
                       .reshape(2, 2), axis=0)[0]
        for artist in artists:
            artist.remove()
        best = None
        for cx, cy, r, cost in _spots(gap_pt):
            ox, oy = anchors[i] + np.array([cx, cy]) * r * px_per_pt
            x0 = (ox if cx > 0.3 else ox - size[0] if cx < -0.3 else ox - name_width / 2)
            y0 = (oy if cy > 0.3 else oy - size[1] if cy < -0.3 else oy - size[1] / 2)
            box = np.array([x0, y0, x0 + size[0], y0 + size[1]])
            lo, hi = box[:2] - pad, box[2:] + pad
            score = cost + np.sum(np.all((occupied >= lo) & (occupied <= hi), axis=1))
            score += 40.0 * np.sum(np.all((others >= lo) & (others <= hi), axis=1))
            for p in placed:
                w = min(hi[0], p[2]) - max(lo[0], p[0])
                h = min(hi[1], p[3]) - max(lo[1], p[1])
                if w > 0 and h > 0:
                    score += 200.0 + w * h / px_per_pt ** 2
            if (box[0] < axes_box.x0 or box[2] > axes_box.x1 or box[1] < axes_box.y0
                    or box[3] > axes_box.y1):
                score += 500.0
            if best is None or score < best[0]:
                best = (score, (cx, cy, r), box)
        _, spot, box = best
        _label_artists(ax, labels[i], spot, None if spot[2] == gap_pt else gap_pt - 1.0)
        placed.append(box)


def _target_labels(scene: Scene, tree: _Tree, xy: np.ndarray) -> list[_Label]:
    """Label reached targets with their reach order, in their insertion's colour."""
    labels = []
    for target, p in zip(scene.targets, xy):
        if target.name in tree.order:
            labels.append(_Label(tuple(p), target.name, 'black', str(tree.order[target.name]),
                                 _color(tree.reach_insertion.get(target.name, 0))))
        else:
            labels.append(_Label(tuple(p), target.name, UNREACHED))
    return labels


# --- 2D ------------------------------------------------------------------------------------------

def _margin_outline(ax, obstacle: Obstacle, margin: float) -> None:
    """Draw the obstacle inflated by the safety margin, dashed (what the planner avoided)."""
    from matplotlib.patches import Circle, FancyBboxPatch

    style = {'fill': False, 'ec': OBSTACLE_EDGE, 'lw': 0.7, 'ls': (0, (3, 2)), 'zorder': 3}
    if obstacle.kind == 'sphere':
        ax.add_patch(Circle(obstacle.center[1:], obstacle.radius + margin, **style))
    elif obstacle.kind == 'box':
        lo, hi = obstacle.box_min[1:], obstacle.box_max[1:]
        # A box grown by a disc of radius `margin` is the box with rounded corners.
        ax.add_patch(FancyBboxPatch(lo, *(hi - lo),
                                    boxstyle=f'round,pad={margin},rounding_size={margin}',
                                    **style))
    else:
        # A polygon grown by a disc has no patch of its own: contour its distance field.
        lo = obstacle.vertices.min(axis=0) - 2 * margin
        hi = obstacle.vertices.max(axis=0) + 2 * margin
        y, z = np.meshgrid(np.linspace(lo[0], hi[0], 300), np.linspace(lo[1], hi[1], 300))
        grid = np.stack([np.zeros_like(y), y, z], axis=-1)
        distance = ObstacleSet([obstacle]).distances(grid)[..., 0]
        ax.contour(y, z, distance, levels=[margin], colors=OBSTACLE_EDGE, linewidths=0.7,
                   linestyles='--', zorder=3)


def _obstacle_patch(obstacle: Obstacle):
    from matplotlib.patches import Circle, Polygon, Rectangle

    style = {'fc': OBSTACLE_FACE, 'ec': OBSTACLE_EDGE, 'lw': 0.8, 'zorder': 2}
    if obstacle.kind == 'sphere':
        return Circle(obstacle.center[1:], obstacle.radius, **style)
    if obstacle.kind == 'box':
        lo, hi = obstacle.box_min[1:], obstacle.box_max[1:]
        return Rectangle(lo, *(hi - lo), **style)
    return Polygon(obstacle.vertices, closed=True, **style)


def _draw_2d(ax, plan: Plan, scene: Scene, title: str, retraction_states: bool):
    """Draw a 2D plan into `ax`; return the legend handles and the label placer."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch

    tree = _tree(plan)
    lo, hi = scene.workspace.min[1:], scene.workspace.max[1:]
    # The axes frame is the workspace boundary.
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect('equal')
    ax.set_facecolor(TISSUE)
    obstacles = [o.at(0.0) for o in scene.obstacles]
    for obstacle in obstacles:
        patch = _obstacle_patch(obstacle)
        ax.add_patch(patch)
        if scene.safety_margin > 0.0:
            _margin_outline(ax, obstacle, scene.safety_margin)
    for trunk, width in ((False, BRANCH_WIDTH), (True, TRUNK_WIDTH)):
        keep = np.flatnonzero(tree.trunk == trunk)
        if keep.size:
            ax.add_collection(LineCollection(
                [tree.points[i][:, 1:] for i in keep],
                colors=[_color(tree.insertion[i]) for i in keep],
                linewidths=width, capstyle='round', joinstyle='round', zorder=4))
    if retraction_states and len(tree.states):
        ax.plot(tree.states[:, 1], tree.states[:, 2], 'o', ms=3.2, mfc='black', mec='white',
                mew=0.4, zorder=6)
    targets = scene.target_positions(0.0)[:, 1:]
    unreached = [k for k, t in enumerate(scene.targets) if t.name not in tree.order]
    reached = [k for k in range(len(scene.targets)) if k not in unreached]
    for k, p in enumerate(targets):
        ax.add_patch(Circle(p, scene.target_radius, fill=False, lw=0.6, zorder=5,
                            ec=UNREACHED if k in unreached else 'black'))
    ax.plot(targets[reached, 0], targets[reached, 1], 'o', ms=2.6, color='black', zorder=7)
    ax.plot(targets[unreached, 0], targets[unreached, 1], 'x', ms=6, mew=1.6, color=UNREACHED,
            zorder=7)
    options, chosen = _entry_marks(plan, scene)
    if isinstance(options, np.ndarray):
        ax.plot(options[:, 1], options[:, 2], ls='', marker='^', ms=5, mfc='white',
                mec=ENTRY_OPTION, mew=0.8, zorder=6, clip_on=False)
    elif options is not None:
        a, b = options
        ax.plot([a[1], b[1]], [a[2], b[2]], color=ENTRY_OPTION, lw=2.4, zorder=6,
                solid_capstyle='butt', clip_on=False)
    for entry in chosen[:, 1:]:
        ax.plot(*entry, marker='^', ms=7, mfc='white', mec='black', mew=1.0, zorder=7,
                clip_on=False)
    ax.xaxis.set_major_formatter(_cm_formatter())
    ax.yaxis.set_major_formatter(_cm_formatter())
    ax.set_xlabel('y [cm]')
    ax.set_ylabel('z, insertion depth [cm]')
    ax.set_title(title)

    # Labels last, once the layout is fixed, avoiding what is drawn.
    def place() -> None:
        drawn = [pts[:, 1:] for pts in tree.points] + [tree.states[:, 1:], targets]
        for obstacle in obstacles:
            patch = _obstacle_patch(obstacle)
            drawn.append(patch.get_patch_transform().transform(
                patch.get_path().interpolated(40).vertices))
        occupied = ax.transData.transform(np.concatenate(drawn))
        # Labels start just outside the target circle.
        ends = ax.transData.transform([[0.0, 0.0], [scene.target_radius, 0.0]])
        circle_pt = float(np.linalg.norm(ends[1] - ends[0])) * 72.0 / ax.figure.dpi
        _place_labels(ax, _target_labels(scene, tree, targets), occupied, circle_pt + 2.5)

    handles = _tree_handles(tree)
    if retraction_states and len(tree.states):
        handles.append(Line2D([], [], ls='', marker='o', ms=3.2, mfc='black', mec='white',
                              label='retraction state'))
    if reached:
        handles.append((Line2D([], [], ls='', marker='o', ms=7, mfc='none', mec='black',
                               mew=0.6),
                        Line2D([], [], ls='', marker='o', ms=2.6, color='black',
                               label=f'target, radius {scene.target_radius * 1e3:g} mm')))
        handles += _order_handle()
    if unreached:
        names = ', '.join(scene.targets[k].name for k in unreached)
        handles.append(Line2D([], [], ls='', marker='x', ms=6, mew=1.6, color=UNREACHED,
                              label=f'unreached: {names}'))
    if obstacles:
        handles.append(Patch(fc=OBSTACLE_FACE, ec=OBSTACLE_EDGE, label='obstacle'))
        if scene.safety_margin > 0.0:
            handles.append(Line2D([], [], color=OBSTACLE_EDGE, lw=0.7, ls=(0, (3, 2)),
                                  label=f'safety margin {scene.safety_margin * 1e3:g} mm'))
    handles += _entry_handles(scene)
    return handles, place


def _entry_marks(plan: Plan, scene: Scene) -> tuple:
    """
    Return the entry choice and the entry points the plan's insertions start at.

    :returns: (candidates (K, 3), or the region's (min, max), or None; chosen points (n, 3))
    """
    roots = [s.start[:3, 3] for s in plan.segments if s.parent is None]
    chosen = np.unique(np.round(np.array(roots), 9), axis=0) if roots else \
        np.asarray(scene.entry_position, dtype=float)[None]
    candidates = getattr(scene, 'entry_candidates', None)
    region = getattr(scene, 'entry_region', None)
    if candidates is not None:
        return np.asarray(candidates, dtype=float), chosen
    if region is not None:
        return (np.asarray(region.min, dtype=float), np.asarray(region.max, dtype=float)), chosen
    return None, chosen


def _entry_handles(scene: Scene) -> list:
    """Return the legend entries of the entry point, or of the candidates / region."""
    from matplotlib.lines import Line2D
    candidates = getattr(scene, 'entry_candidates', None)
    region = getattr(scene, 'entry_region', None)
    if candidates is None and region is None:
        return [Line2D([], [], ls='', marker='^', ms=7, mfc='white', mec='black',
                       label='entry point')]
    option = (Line2D([], [], ls='', marker='^', ms=5, mfc='white', mec=ENTRY_OPTION,
                     label='entry candidate') if candidates is not None else
              Line2D([], [], color=ENTRY_OPTION, lw=2.4, label='entry region'))
    return [option, Line2D([], [], ls='', marker='^', ms=7, mfc='white', mec='black',
                           label='entry point used')]


def _tree_handles(tree: _Tree) -> list:
    """Return the legend proxies of the line styles the tree uses."""
    from matplotlib.lines import Line2D

    styles = ((True, TRUNK_WIDTH, 'full insertion (trunk)'), (False, BRANCH_WIDTH, 'branch'))
    return [Line2D([], [], color='0.25', lw=width, label=label)
            for trunk, width, label in styles if np.any(tree.trunk == trunk)]


def _order_handle() -> list:
    """Return the legend proxy of the reach-order badge (drawn by `_legend`)."""
    from matplotlib.lines import Line2D

    return [Line2D([], [], label='reach order', gid=ORDER_GID)]


# --- 3D ------------------------------------------------------------------------------------------

def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Return the 8 corners of an axis-aligned box, index bits (x, y, z), shape (8, 3)."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _draw_3d(ax, plan: Plan, scene: Scene, title: str, retraction_states: bool):
    """Draw a 3D plan into an mplot3d `ax`; return the legend handles and the label placer."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d import proj3d
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    tree = _tree(plan)
    lo, hi = scene.workspace.min, scene.workspace.max
    targets = scene.target_positions(0.0)
    obstacles = [o.at(0.0) for o in scene.obstacles]
    unreached = [k for k, t in enumerate(scene.targets) if t.name not in tree.order]
    reached = [k for k in range(len(scene.targets)) if k not in unreached]
    # Fixed layers (walls, obstacles, needle, markers): depth sorting would let the see-through
    # obstacles and the wall shadows cover the needle paths.
    ax.computed_zorder = False
    azim = -58.0
    ax.view_init(elev=18, azim=azim)
    corners = _box_corners(lo, hi)
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count('1') == 1]
    ax.add_collection3d(Line3DCollection([corners[[a, b]] for a, b in edges], colors='0.7',
                                         linewidths=0.5, zorder=1))
    faces = (0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)
    # Shadows of the tree, targets and obstacles on the two back walls give the depth that
    # one view loses.
    back_x = lo[0] if math.cos(math.radians(azim)) > 0 else hi[0]
    back_y = hi[1] if math.sin(math.radians(azim)) < 0 else lo[1]
    angle = np.linspace(0.0, 2.0 * np.pi, 48)
    for axis, wall in ((0, back_x), (1, back_y)):
        def onto(p, axis=axis, wall=wall):
            p = np.array(p, dtype=float)
            p[..., axis] = wall
            return p

        for obstacle in obstacles:
            if obstacle.kind == 'sphere':
                ring = np.insert(np.column_stack([np.cos(angle), np.sin(angle)]), axis, 0.0,
                                 axis=1)
                outline = [onto(obstacle.center + obstacle.radius * ring)]
            else:
                box = _box_corners(obstacle.box_min, obstacle.box_max)
                outline = [onto(box[list(f)]) for f in faces]
            ax.add_collection3d(Poly3DCollection(outline, fc='0.92', ec='0.78', lw=0.4,
                                                 zorder=1))
        if tree.points:   # mplot3d refuses an empty collection
            ax.add_collection3d(Line3DCollection([onto(p) for p in tree.points],
                                                 colors='0.72', linewidths=0.6, zorder=1.5))
        ax.scatter(*onto(targets).T, marker='o', s=4, color='0.6', depthshade=False,
                   zorder=1.5)
    sphere = np.stack(np.meshgrid(np.linspace(0.0, 2.0 * np.pi, 25),
                                  np.linspace(0.0, np.pi, 13)), axis=-1)
    sphere = np.stack([np.cos(sphere[..., 0]) * np.sin(sphere[..., 1]),
                       np.sin(sphere[..., 0]) * np.sin(sphere[..., 1]),
                       np.cos(sphere[..., 1])], axis=-1)
    for obstacle in obstacles:
        if obstacle.kind == 'sphere':
            surface = obstacle.center + obstacle.radius * sphere
            ax.plot_surface(*np.moveaxis(surface, -1, 0), color=OBSTACLE_FACE, alpha=0.4,
                            linewidth=0, shade=True, zorder=2)
        else:
            box = _box_corners(obstacle.box_min, obstacle.box_max)
            ax.add_collection3d(Poly3DCollection([box[list(f)] for f in faces],
                                                 fc=OBSTACLE_FACE, ec=OBSTACLE_EDGE, alpha=0.35,
                                                 linewidths=0.5, zorder=2))
    if tree.points:
        ax.add_collection3d(Line3DCollection(list(tree.points),
                                             colors=[_color(k) for k in tree.insertion],
                                             linewidths=np.where(tree.trunk, TRUNK_WIDTH,
                                                                 BRANCH_WIDTH), zorder=3))
    if retraction_states:
        for on_trunk, color in zip((True, False), STATE_3D_COLORS):
            states = tree.states[tree.state_on_trunk == on_trunk]
            if len(states):
                ax.scatter(*states.T, marker='x', s=14, linewidths=1.0, color=color,
                           depthshade=False, zorder=4)
    ax.scatter(*targets[reached].T, marker='o', s=12, color='black', depthshade=False,
               zorder=5)
    if unreached:
        ax.scatter(*targets[unreached].T, marker='x', s=30, linewidths=1.6, color=UNREACHED,
                   depthshade=False, zorder=5)
    options, chosen = _entry_marks(plan, scene)
    if isinstance(options, np.ndarray):
        ax.scatter(*options.T, marker='^', s=18, facecolor='white', edgecolor=ENTRY_OPTION,
                   depthshade=False, zorder=4)
    elif options is not None:
        a, b = options
        corners = np.array([[a[0], a[1]], [b[0], a[1]], [b[0], b[1]], [a[0], b[1]],
                            [a[0], a[1]]])
        for z in sorted({a[2], b[2]}):
            ax.plot(corners[:, 0], corners[:, 1], np.full(5, z), color=ENTRY_OPTION, lw=1.6,
                    zorder=4)
    ax.scatter(*chosen.T, marker='^', s=40, facecolor='white', edgecolor='black',
               depthshade=False, zorder=5)
    style_3d_axes(ax, lo, hi, title, zoom=1.1)

    def place() -> None:
        proj = ax.get_proj()

        def flat(p):
            x, y, _ = proj3d.proj_transform(p[:, 0], p[:, 1], p[:, 2], proj)
            return np.column_stack([x, y])

        drawn = np.concatenate([flat(pts) for pts in tree.points]
                               + [flat(tree.states), flat(targets)])
        _place_labels(ax, _target_labels(scene, tree, flat(targets)),
                      ax.transData.transform(drawn), 3.0)

    handles = _tree_handles(tree)
    if retraction_states:
        kinds = ((True, 'retraction state $r_i$ (trunk)'),
                 (False, 'retraction state $r_{i2}$ (branch)'))
        handles += [Line2D([], [], ls='', marker='x', ms=5, mew=1.0, color=color, label=label)
                    for (on_trunk, label), color in zip(kinds, STATE_3D_COLORS)
                    if np.any(tree.state_on_trunk == on_trunk)]
    if reached:
        handles.append(Line2D([], [], ls='', marker='o', ms=3.5, color='black', label='target'))
        handles += _order_handle()
    if unreached:
        names = ', '.join(scene.targets[k].name for k in unreached)
        handles.append(Line2D([], [], ls='', marker='x', ms=6, mew=1.6, color=UNREACHED,
                              label=f'unreached: {names}'))
    if obstacles:
        handles.append(Patch(fc=OBSTACLE_FACE, ec=OBSTACLE_EDGE, alpha=0.6, label='obstacle'))
    handles.append(Line2D([], [], color='0.72', lw=0.6, label='shadow on the back walls'))
    handles += _entry_handles(scene)
    return handles, place


# --- Figures -------------------------------------------------------------------------------------

def _label_of(handle) -> str:
    """Return the legend label of a handle (the last artist's, for an overlaid tuple)."""
    return (handle[-1] if isinstance(handle, tuple) else handle).get_label()


def _legend(owner, handles: list, **kwargs) -> None:
    """Add the legend to a figure or an axes; the reach-order key is drawn as a badge."""
    from matplotlib.legend_handler import HandlerBase

    class _BadgeHandler(HandlerBase):
        """Draw the reach-order legend key as the badge it stands for."""

        def create_artists(self, legend, orig, x0, y0, width, height, fontsize, trans):
            from matplotlib.patches import Circle
            from matplotlib.text import Text

            c = (x0 + width / 2, y0 + height / 2)
            return [Circle(c, 0.42 * fontsize, fc='0.25', ec='none', transform=trans),
                    Text(*c, '1', color='white', fontsize=0.7 * fontsize, fontweight='bold',
                         ha='center', va='center', transform=trans)]

    badge = [h for h in handles if not isinstance(h, tuple) and h.get_gid() == ORDER_GID]
    owner.legend(handles, [_label_of(h) for h in handles], fontsize=7, frameon=False,
                 handlelength=2.2, handler_map={h: _BadgeHandler() for h in badge}, **kwargs)


def plot_plan(plan: Plan, scene: Scene, path: str | os.PathLike, *, title: str | None = None,
              retraction_states: bool = True) -> None:
    """
    Draw a plan over its scene and write it as a PNG.

    2D scenes are drawn in the (y, z) plane (Figs. 4.7 and 4.9), 3D scenes in perspective
    (Fig. 5.3). Obstacles and targets are drawn at t = 0, where preoperative plans are made.

    :param plan: the plan to draw (2D or 3D, any strategy)
    :param scene: the scene it was planned for
    :param path: the PNG file; its directory is created; the file is replaced atomically
    :param title: the figure title; default: scene, strategy, insertion length, reached
    :param retraction_states: mark the retraction states where branches leave
    """
    from matplotlib import rc_context
    from matplotlib.figure import Figure

    title = _default_title(plan, scene) if title is None else title
    with rc_context(STYLE):
        if scene.dimension == 3:
            fig = Figure(figsize=(4.8, 6.4), dpi=DPI, layout='constrained')
            ax = fig.add_subplot(projection='3d')
            handles, place = _draw_3d(ax, plan, scene, title, retraction_states)
            _legend(fig, handles, loc='outside lower center', ncols=2)
        else:
            extent = scene.workspace.max[1:] - scene.workspace.min[1:]
            fig = Figure(figsize=(3.9 * min(1.6, extent[0] / extent[1]) + 2.6, 4.6), dpi=DPI,
                         layout='constrained')
            ax = fig.add_subplot()
            handles, place = _draw_2d(ax, plan, scene, title, retraction_states)
            _legend(ax, handles, loc='center left', bbox_to_anchor=(1.02, 0.5))
        save_png_atomic(fig, [place], path)


def plot_plans_side_by_side(plans: Sequence[Plan], scene: Scene, path: str | os.PathLike, *,
                            title: str | None = None, retraction_states: bool = True) -> None:
    """
    Draw several plans of one scene next to each other (e.g. multi-target vs sequential).

    :param plans: the plans, one panel each, left to right
    :param scene: the scene they were planned for
    :param path: the PNG file, written as in `plot_plan`
    :param title: the figure title; default: the scene name
    :param retraction_states: mark the retraction states where branches leave
    """
    from matplotlib import rc_context

    if not plans:
        raise ValueError('plans: expected at least one plan')
    with rc_context(STYLE):
        _side_by_side(plans, scene, path, title, retraction_states)


def _side_by_side(plans: Sequence[Plan], scene: Scene, path: str | os.PathLike,
                  title: str | None, retraction_states: bool) -> None:
    """Draw the panels of `plot_plans_side_by_side` and save them, under its style."""
    from matplotlib.figure import Figure

    n = len(plans)
    three_d = scene.dimension == 3
    fig = Figure(figsize=(4.0 * n, 5.6 if three_d else 4.9), dpi=DPI, layout='constrained')
    handles: dict[str, object] = {}
    placers = []
    for k, plan in enumerate(plans):
        reached = len(set(plan.reached))
        panel = (f'{plan.strategy}: {plan.insertion_length * CM:.1f} cm, '
                 f'{reached}/{len(scene.targets)} reached')
        if three_d:
            ax = fig.add_subplot(1, n, k + 1, projection='3d')
            drawn, place = _draw_3d(ax, plan, scene, panel, retraction_states)
        else:
            ax = fig.add_subplot(1, n, k + 1)
            drawn, place = _draw_2d(ax, plan, scene, panel, retraction_states)
        placers.append(place)
        for h in drawn:
            if _label_of(h).startswith('unreached'):
                # Each panel lists its own unreached targets; the shared legend names none.
                h.set_label('unreached target')
            handles.setdefault(_label_of(h), h)
    fig.suptitle(scene.name if title is None else title, fontsize=10)
    legend = list(handles.values())
    _legend(fig, legend, loc='outside lower center', ncols=min(5, len(legend)))
    save_png_atomic(fig, placers, path)
