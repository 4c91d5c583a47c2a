"""Tests of the sound unreachability proof (needle_steering.core.unreachability)."""

import math
from pathlib import Path

import numpy as np
import pytest

from needle_steering.core.scene import Obstacle, ObstacleSet
from needle_steering.core.scene_yaml import load_scene
from needle_steering.core.unreachability import (
    _displacement_box, prove_scene_unreachable, prove_unreachable_2d)

SCENES = Path(__file__).resolve().parent.parent / 'config' / 'scenes'
REACHABLE_SCENES = ('prostate-10', 'workspace-small', 'workspace-large', 'fig4-4-in-front',
                    'fig4-4-behind')
KAPPA = 20.0     # [1/m]
MARGIN = 5e-4    # [m]
RADIUS = 1e-3    # [m]


# --- The scenes of the project ----------------------------------------------------------------

def test_target_behind_obstacle_is_proven_unreachable():
    scene = load_scene(SCENES / 'unreachable-behind-obstacle.yaml')
    result = prove_scene_unreachable(scene)
    names = scene.target_names()
    assert [names[i] for i in np.flatnonzero(result.unreachable)] == ['T4']
    assert result.reason[names.index('T4')].startswith('unreachable')
    assert all(r.startswith('not proven') for i, r in enumerate(result.reason) if i != 3)
    assert result.unreachable.shape == (10,) and result.elapsed_s > 0.0


@pytest.mark.parametrize('name', REACHABLE_SCENES)
def test_reachable_scenes_are_not_declared_unreachable(name):
    # The thesis' planner reaches every target of these scenes (Figs. 4.4, 4.7, 4.10).
    result = prove_scene_unreachable(load_scene(SCENES / f'{name}.yaml'))
    assert not result.unreachable.any()


def test_result_is_deterministic():
    scene = load_scene(SCENES / 'unreachable-behind-obstacle.yaml')
    first, second = prove_scene_unreachable(scene), prove_scene_unreachable(scene)
    assert np.array_equal(first.unreachable, second.unreachable)
    assert first.reason == second.reason


# --- Simple geometry with a known answer ------------------------------------------------------

def _empty_workspace(targets, heading=None, **options):
    return prove_unreachable_2d(np.zeros(2), heading, np.asarray(targets), RADIUS, KAPPA,
                                np.array([-0.05, 0.0]), np.array([0.05, 0.1]), ObstacleSet([]),
                                MARGIN, **options)


def test_convex_empty_workspace_reaches_everything_with_a_free_heading():
    # A straight line from the entry reaches every point of a convex obstacle-free workspace.
    rng = np.random.default_rng(3)
    targets = np.column_stack([rng.uniform(-0.05, 0.05, 40), rng.uniform(0.0, 0.1, 40)])
    targets = np.vstack([targets, [[0.05, 0.0], [-0.05, 0.1], [0.0, 0.1], [0.05, 0.1]]])
    assert not _empty_workspace(targets).unreachable.any()


def test_fixed_heading_cannot_turn_into_the_turning_disc():
    # Heading +z from the origin: (0.03, 0.005) lies deep inside the right turning disc of
    # radius 5 cm; with the wall at y = 0.05 there is no room to loop back to it.
    result = _empty_workspace([[0.03, 0.005], [-0.03, 0.005], [0.0, 0.06]], heading=0.0)
    assert result.unreachable.tolist() == [True, True, False]
    assert not _empty_workspace([[0.03, 0.005], [-0.03, 0.005]]).unreachable.any()


def test_target_disc_outside_the_workspace_is_unreachable():
    result = _empty_workspace([[0.0, -0.002], [0.053, 0.05], [0.0, -0.0005]])
    assert result.unreachable.tolist() == [True, True, False]


def test_resolution_options_are_checked():
    with pytest.raises(ValueError):
        _empty_workspace([[0.0, 0.05]], heading_bins=2)
    with pytest.raises(TypeError):
        _empty_workspace([[0.0, 0.05]], resolution=1)


def test_displacement_box_holds_random_curvature_bounded_steps():
    # The one bound the proof rests on: every heading profile with |theta'| <= kappa that
    # starts in bin i (and ends in bin i + d at the step end) moves inside the box.
    rng = np.random.default_rng(11)
    n_bins, m, pieces = 32, 2, 64
    dth = 2.0 * np.pi / n_bins
    step = m * dth / KAPPA * (1.0 - 1e-9)
    n = 4000
    i = rng.integers(0, n_bins, n)
    start = (i + rng.random(n)) * dth
    # Piecewise-constant curvature: uniform, or bang-bang with one switch (the extremes).
    rate = rng.uniform(-KAPPA, KAPPA, (n, pieces))
    sign = np.where(rng.random((n, 1)) < 0.5, KAPPA, -KAPPA)
    switch = rng.integers(0, pieces + 1, (n, 1))
    bang = np.where(np.arange(pieces) < switch, sign, -sign)
    rate = np.where(rng.random((n, 1)) < 0.5, bang, rate)
    ds = step / pieces
    heading = start[:, None] + np.concatenate([np.zeros((n, 1)), np.cumsum(rate * ds, 1)], 1)
    half = 0.5 * rate * ds    # exact displacement of each constant-curvature piece
    mid = heading[:, :-1] + half
    chord = ds * np.sinc(half / np.pi)
    dy = np.cumsum(chord * np.sin(mid), 1)
    dz = np.cumsum(chord * np.cos(mid), 1)
    end_bin = np.floor(heading[:, -1] / dth).astype(int)
    d = end_bin - i
    assert np.abs(d).max() <= m
    for k in (pieces // 4 - 1, pieces // 2 - 1, pieces - 1):
        sigma = (k + 1) * ds
        for box in (_displacement_box(i * dth, dth, KAPPA, sigma),
                    _displacement_box(i * dth, dth, KAPPA, sigma, d, step)):
            assert np.all(box[:, 0] <= dy[:, k]) and np.all(dy[:, k] <= box[:, 1])
            assert np.all(box[:, 2] <= dz[:, k]) and np.all(dz[:, k] <= box[:, 3])


# --- Randomized soundness check ---------------------------------------------------------------

def _arc(theta, curvature, length):
    """Return the displacement [y, z] after `length` from heading theta, shape (..., 2)."""
    turn = curvature * length
    chord = length * np.sinc(turn / (2.0 * np.pi))
    mid = theta + 0.5 * turn
    return np.stack([chord * np.sin(mid), chord * np.cos(mid)], axis=-1)


def _random_scene(rng):
    """Return a random scene, targets just behind its obstacles and then `loose` anywhere."""
    half_width, depth = rng.uniform(0.025, 0.05), rng.uniform(0.06, 0.12)
    low, high = np.array([-half_width, 0.0]), np.array([half_width, depth])
    entry = np.array([rng.uniform(-0.5, 0.5) * half_width, 0.0])
    obstacles, targets = [], []
    for k in range(rng.integers(1, 4)):
        if rng.random() < 0.6:
            size = np.array([rng.uniform(0.004, 0.025), rng.uniform(0.003, 0.012)])
            centre = np.array([rng.uniform(-1.0, 1.0) * (half_width - size[0] / 2),
                               rng.uniform(0.02, 0.8 * depth)])
            lo, hi = centre - size / 2, centre + size / 2
            obstacles.append(Obstacle(f'O{k}', 'box', box_min=[-np.inf, *lo],
                                      box_max=[np.inf, *hi]))
            targets += [[rng.uniform(lo[0] - 2e-3, hi[0] + 2e-3),
                         hi[1] + MARGIN + rng.uniform(2e-4, 4e-3)] for _ in range(3)]
        else:
            radius = rng.uniform(0.003, 0.009)
            centre = np.array([rng.uniform(-1.0, 1.0) * (half_width - radius),
                               rng.uniform(0.02, 0.8 * depth)])
            obstacles.append(Obstacle(f'O{k}', 'sphere', center=[0.0, *centre], radius=radius))
            away = math.atan2(*(centre - entry))
            for _ in range(3):
                angle = away + rng.uniform(-0.5, 0.5)
                targets.append(centre + (radius + MARGIN + rng.uniform(2e-4, 4e-3))
                               * np.array([math.sin(angle), math.cos(angle)]))
    targets = np.array(targets).reshape(-1, 2)
    behind = targets[np.all((targets >= low) & (targets <= high), axis=1)]
    loose = np.column_stack([rng.uniform(low[0], high[0], 6), rng.uniform(0.005, depth, 6)])
    obstacle_set = ObstacleSet(obstacles)
    if obstacle_set.distance(np.array([0.0, *entry])) < MARGIN + 1e-3:
        return _random_scene(rng)
    heading = None if rng.random() < 0.6 else rng.uniform(-0.6, 0.6)
    return dict(entry=entry, heading=heading, low=low, high=high, obstacles=obstacle_set,
                targets=np.vstack([behind, loose]), loose=len(loose))


def _clear(scene, points, spacing):
    """
    Return whether points sampled at most `spacing` apart along arcs keep the whole arcs valid.

    Clearance margin + spacing / 2 covers the obstacles between samples; the sagitta
    kappa spacing^2 / 8 covers the workspace walls.
    """
    sagitta = KAPPA * spacing * spacing / 8.0 + 1e-9
    ok = np.all((points >= scene['low'] + sagitta) & (points <= scene['high'] - sagitta), -1)
    flat = points.reshape(-1, 2)
    lifted = np.column_stack([np.zeros(len(flat)), flat])
    return ok & (scene['obstacles'].distance(lifted).reshape(ok.shape) >= MARGIN + spacing / 2)


def _witnesses(scene, rng, wanted, n_paths=400, arcs=4, spacing=5e-4, attempts=2000):
    """
    Return, per wanted target (bool mask), whether a genuine path into its disc was found.

    Random arc chains from the entry (curvature bang-bang, zero or uniform); each valid
    prefix is a path, so a target is witnessed when a valid point lies in its disc or when the
    single arc of curvature <= kappa from a valid state to the target centre is valid.
    """
    targets = scene['targets']
    found = np.zeros(len(targets), dtype=bool)
    span = float(np.max(scene['high'] - scene['low']))
    if scene['heading'] is None:
        theta = rng.uniform(-np.pi / 2 + 0.05, np.pi / 2 - 0.05, n_paths)
    else:
        theta = np.full(n_paths, scene['heading'])
    curvature = rng.choice([-KAPPA, KAPPA, 0.0], size=(n_paths, arcs), p=[0.35, 0.35, 0.3])
    curvature = np.where(rng.random((n_paths, arcs)) < 0.3,
                         rng.uniform(-KAPPA, KAPPA, (n_paths, arcs)), curvature)
    lengths = rng.uniform(0.0, 0.5 * span, (n_paths, arcs))
    samples = int(np.ceil(0.5 * span / spacing)) + 1
    position = np.tile(scene['entry'], (n_paths, 1))
    alive = np.ones(n_paths, dtype=bool)
    states_p, states_h = [], []
    for k in range(arcs):
        s = lengths[:, k:k + 1] * np.linspace(0.0, 1.0, samples)
        points = position[:, None, :] + _arc(theta[:, None], curvature[:, k:k + 1], s)
        ok = _clear(scene, points, spacing)
        if k == 0:
            ok[:, 0] = True   # the entry lies on the workspace edge; the first arc moves in
        prefix = np.cumprod(ok, axis=1).astype(bool) & alive[:, None]
        states_p.append(points[prefix])
        states_h.append((theta[:, None] + curvature[:, k:k + 1] * s)[prefix])
        alive &= prefix[:, -1]
        position = points[:, -1]
        theta = theta + curvature[:, k] * lengths[:, k]
    p, h = np.concatenate(states_p), np.concatenate(states_h)
    found |= wanted & (np.linalg.norm(p[:, None] - targets[None], axis=-1) < RADIUS).any(0)
    for t in np.flatnonzero(wanted & ~found):
        # The circle through the target tangent to the heading (eqs. 4.1-4.2, signed).
        delta = targets[t] - p
        ahead = delta[:, 0] * np.sin(h) + delta[:, 1] * np.cos(h)
        aside = delta[:, 0] * np.cos(h) - delta[:, 1] * np.sin(h)   # along d(forward)/d(theta)
        k_arc = 2.0 * aside / np.maximum(ahead ** 2 + aside ** 2, 1e-300)
        straight = np.abs(aside) < 1e-12
        length = np.where(straight, ahead,
                          2.0 * np.arctan2(aside, ahead) / np.where(straight, 1.0, k_arc))
        usable = np.flatnonzero((np.abs(k_arc) <= KAPPA * (1 - 1e-9)) & (length > 0.0)
                                & (length <= 2.0 * span))
        if usable.size > attempts:
            usable = rng.choice(usable, size=attempts, replace=False)
        for chunk in np.array_split(usable, max(1, usable.size // 500)):
            if chunk.size == 0:
                continue
            s = length[chunk, None] * np.linspace(0.0, 1.0, int(np.ceil(
                length[chunk].max() / spacing)) + 1)
            arc = p[chunk, None] + _arc(h[chunk, None], k_arc[chunk, None], s)
            if _clear(scene, arc, spacing).all(axis=1).any():
                found[t] = True
                break
    return found


def test_proven_targets_have_no_witness_in_random_scenes():
    scene_rng, path_rng = np.random.default_rng(2024), np.random.default_rng(7)
    proven = tried = witnessed = 0
    for _ in range(6):
        scene = _random_scene(scene_rng)
        result = prove_unreachable_2d(scene['entry'], scene['heading'], scene['targets'],
                                      RADIUS, KAPPA, scene['low'], scene['high'],
                                      scene['obstacles'], MARGIN)
        # Search every proven target, and two loose ones to show that the search has teeth.
        loose = np.arange(len(scene['targets']) - scene['loose'], len(scene['targets']))
        others = path_rng.permutation(loose[~result.unreachable[loose]])[:2]
        wanted = result.unreachable.copy()
        wanted[others] = True
        found = _witnesses(scene, path_rng, wanted)
        assert not (found & result.unreachable).any(), 'a proven target has a valid path'
        proven += int(result.unreachable.sum())
        tried += len(others)
        witnessed += int(found[others].sum())
    assert proven >= 10 and witnessed >= tried // 2
