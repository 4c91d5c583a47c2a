"""Tests of scene loading, validation (core.scene_yaml) and obstacle geometry (core.scene)."""

import copy
import math
from pathlib import Path

from matplotlib.path import Path as MplPath
import numpy as np
import pytest
import yaml

from needle_steering.core.scene import Motion, Obstacle, ObstacleSet, SceneError, Tissue, Workspace
from needle_steering.core.scene_yaml import load_scene, parse_scene

HERE = Path(__file__).resolve().parent
SCENES = HERE.parent / 'config' / 'scenes'
BAD = HERE / 'scenes_bad'
EXPECTED = yaml.safe_load((BAD / 'EXPECTED.yaml').read_text())

MINIMAL_2D = {
    'name': 'minimal',
    'dimension': 2,
    'workspace': {'min': [-0.05, 0.0], 'max': [0.05, 0.1]},
    'entry': {'position': [0.0, 0.0]},
    'needle': {'kappa0': 20},
    'targets': [{'name': 'T1', 'position': [0.01, 0.08]}],
}


def _scene(**changes):
    """Return MINIMAL_2D with top-level keys replaced, parsed."""
    doc = copy.deepcopy(MINIMAL_2D)
    doc.update(changes)
    return parse_scene(doc)


# --- The shipped scenes -----------------------------------------------------------------------

@pytest.mark.parametrize('path', sorted(SCENES.glob('*.yaml')), ids=lambda p: p.stem)
def test_shipped_scenes_load(path):
    scene = load_scene(path)
    assert scene.name == path.stem
    assert scene.workspace.contains(scene.entry_position)
    assert scene.workspace.contains(scene.target_positions(0.0)).all()
    assert not scene.obstacles_at(0.0).collides(scene.entry_position)
    assert len(scene.target_names()) == len(set(scene.target_names())) >= 1


def test_benchmark_scenes_are_shipped():
    """The nine benchmark scenes are in config/scenes (the project adds its own beside them)."""
    names = {p.stem for p in SCENES.glob('*.yaml')}
    assert names >= {'biopsy-3d-7', 'biopsy-3d-7-moving', 'fig4-4-behind', 'fig4-4-in-front',
                     'homogeneous-3d-5-moving', 'prostate-10', 'unreachable-behind-obstacle',
                     'workspace-large', 'workspace-small'}


def test_prostate_2d_lifting_and_defaults():
    scene = load_scene(SCENES / 'prostate-10.yaml')
    assert scene.dimension == 2 and scene.planar
    np.testing.assert_array_equal(scene.workspace.min, [-np.inf, -0.05, 0.0])
    np.testing.assert_array_equal(scene.workspace.max, [np.inf, 0.05, 0.1])
    np.testing.assert_array_equal(scene.entry_position, [0.0, 0.0, 0.0])
    assert scene.entry_direction is None
    assert scene.kappa0 == 20.0
    assert scene.max_turn == pytest.approx(math.pi / 2)
    assert scene.target_radius == 0.001 and scene.safety_margin == 0.0005
    assert scene.target_names() == [f'T{i}' for i in range(1, 11)]
    np.testing.assert_array_equal(scene.targets[0].position, [0.0, -0.001757, 0.085165])
    assert scene.targets[0].motion is None
    box, circle = scene.obstacles
    assert box.kind == 'box' and box.name == 'O1'
    np.testing.assert_array_equal(box.box_min, [-np.inf, -0.006, 0.03])
    np.testing.assert_array_equal(box.box_max, [np.inf, 0.006, 0.04])
    assert circle.kind == 'sphere' and circle.radius == 0.006
    np.testing.assert_array_equal(circle.center, [0.0, 0.028, 0.055])
    assert not scene.has_tissue and not scene.has_tracking
    assert scene.tissue == Tissue((), 0.0, 0.0)
    assert scene.tracking.rate_hz == 25.0 and scene.tracking.position_noise == 0.0
    assert scene.from_world(scene.targets[0].position) == [-0.001757, 0.085165]


def test_biopsy_moving_closed_loop_keys():
    scene = load_scene(SCENES / 'biopsy-3d-7-moving.yaml')
    assert scene.dimension == 3 and not scene.planar
    assert scene.has_tissue and scene.has_tracking
    assert scene.tissue.kappa_layers == ((0.0, 0.02, 1.0), (0.02, 0.05, 0.85), (0.05, 0.1, 1.1))
    assert scene.tissue.kappa_noise == 0.05
    assert scene.tissue.phi_noise == pytest.approx(math.radians(3.0))
    assert scene.tracking.rate_hz == 25.0 and scene.tracking.position_noise == 0.0002
    target = scene.targets[0]
    assert target.motion.kind == 'sinusoid' and target.motion.period == 5.0
    t = 1.25
    expected = target.position + np.array([-0.002065, 0.002176, -6.4e-05]) * math.sin(
        2 * math.pi * t / 5.0 + 6.174)
    np.testing.assert_allclose(target.position_at(t), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(scene.target_positions(t)[0], expected, rtol=0, atol=1e-15)
    mover = scene.obstacles[1]
    assert mover.motion.kind == 'linear'
    np.testing.assert_array_equal(mover.motion.velocity, [0.0, 2.0e-05, 0.0])
    np.testing.assert_allclose(mover.at(10.0).center, [0.012, -0.008 + 2.0e-4, 0.06])
    assert scene.obstacles[0].at(10.0) is scene.obstacles[0]


def test_homogeneous_tissue_without_layers():
    scene = load_scene(SCENES / 'homogeneous-3d-5-moving.yaml')
    assert scene.has_tissue and scene.tissue.kappa_layers == ()
    assert scene.tissue.scale_at(0.05) == 1.0
    assert len(scene.obstacles) == 0 and len(scene.obstacles_at(3.0)) == 0
    np.testing.assert_allclose(scene.targets[0].position_at(2.0),
                               scene.targets[0].position + 2.0 * np.array([-2.1e-05, 2.2e-05,
                                                                           -1.7e-05]))


# --- Parsing details --------------------------------------------------------------------------

def test_minimal_scene_defaults():
    scene = _scene()
    assert scene.max_turn == pytest.approx(math.pi / 2)
    assert scene.target_radius == 0.001 and scene.safety_margin == 0.0
    assert scene.obstacles == () and len(scene.obstacles_at()) == 0
    assert scene.kappa0 == 20.0 and isinstance(scene.kappa0, float)
    assert scene.tracking.orientation_noise == 0.0


def test_direction_is_lifted_and_normalized():
    scene = _scene(entry={'position': [0.0, 0.0], 'direction': [0.0, 2.0]})
    np.testing.assert_array_equal(scene.entry_direction, [0.0, 0.0, 1.0])
    scene = _scene(entry={'position': [0.0, 0.0], 'direction': [3.0, 4.0]})
    np.testing.assert_allclose(scene.entry_direction, [0.0, 0.6, 0.8])


def test_degrees_become_radians():
    scene = _scene(needle={'kappa0': 20, 'max_turn_deg': 180},
                   tissue={'phi_noise_deg': 90}, tracking={'orientation_noise_deg': 45})
    assert scene.max_turn == pytest.approx(math.pi)
    assert scene.tissue.phi_noise == pytest.approx(math.pi / 2)
    assert scene.tracking.orientation_noise == pytest.approx(math.pi / 4)


def test_yaml_exponent_floats_and_ints(tmp_path):
    text = (SCENES / 'prostate-10.yaml').read_text().replace('kappa0: 20.0', 'kappa0: 2e1')
    text = text.replace('target_radius: 0.001', 'target_radius: 1.0e-3')
    path = tmp_path / 'exp.yaml'
    path.write_text(text + 'tracking: {rate_hz: 30}\n')
    scene = load_scene(path)
    assert scene.kappa0 == 20.0 and scene.target_radius == 0.001
    assert scene.tracking.rate_hz == 30.0


def test_target_named_like_obstacle_is_fine():
    scene = _scene(obstacles=[{'name': 'T1', 'sphere': {'center': [0.0, 0.05],
                                                        'radius': 0.002}}])
    assert scene.obstacles[0].name == scene.targets[0].name == 'T1'


def test_entry_on_surface_or_within_margin_is_accepted():
    # Only an entry strictly inside an obstacle at t = 0 is refused; margins are for planning.
    scene = _scene(safety_margin=0.001,
                   obstacles=[{'name': 'O1', 'box': {'min': [-0.01, 0.0], 'max': [0.01, 0.02]}},
                              {'name': 'O2', 'sphere': {'center': [0.0, -0.0005],
                                                        'radius': 0.0004}}])
    assert len(scene.obstacles) == 2
    with pytest.raises(SceneError) as info:
        _scene(obstacles=[{'name': 'O1', 'polygon': {
            'vertices': [[-0.01, -0.01], [0.01, -0.01], [0.0, 0.01]]}}])
    assert info.value.key_path == 'entry.position' and "'O1'" in info.value.message


def test_entry_inside_obstacle_only_at_t0():
    # Moving away later does not matter, nor does a sinusoid's offset from its given centre.
    with pytest.raises(SceneError) as info:
        _scene(obstacles=[{'name': 'O1', 'sphere': {'center': [0.0, 0.0], 'radius': 0.003},
                           'motion': {'kind': 'linear', 'velocity': [0.0, 0.01]}}])
    assert info.value.key_path == 'entry.position'
    scene = _scene(obstacles=[{'name': 'O1', 'sphere': {'center': [0.0, 0.0], 'radius': 0.003},
                               'motion': {'kind': 'sinusoid', 'amplitude': [0.0, 0.01],
                                          'period': 4, 'phase': math.pi / 2}}])
    np.testing.assert_allclose(scene.obstacles_at(0.0).obstacles[0].center, [0.0, 0.0, 0.01])


def test_error_str_is_key_path_and_message():
    error = SceneError('targets[3].position', 'expected 3 numbers,\ngot 2')
    assert str(error) == 'targets[3].position: expected 3 numbers, got 2'
    assert isinstance(error, ValueError) and error.message == 'expected 3 numbers, got 2'


@pytest.mark.parametrize('doc, key_path', [
    (None, 'src'), ([1, 2], 'src'), ('text', 'src'),
    ({**MINIMAL_2D, 'targets': [{'name': 'T1', 'position': [0.0, 0.08, 0.0]}]},
     'targets[0].position'),
    ({**MINIMAL_2D, 'needle': {'kappa0': np.float64('nan')}}, 'needle.kappa0'),
    ({**MINIMAL_2D, 'needle': {'kappa0': 10 ** 400}}, 'needle.kappa0'),
    ({**MINIMAL_2D, 'dimension': 2.0}, 'dimension'),
    ({**MINIMAL_2D, 'dimension': True}, 'dimension'),
    ({**MINIMAL_2D, 'name': '   '}, 'name'),
    ({**MINIMAL_2D, 7: 'x'}, '[7]'),
    ({**MINIMAL_2D, 'bad\nkey': 1}, "['bad\\nkey']"),
])
def test_parse_scene_refuses(doc, key_path):
    with pytest.raises(SceneError) as info:
        parse_scene(doc, source='src')
    assert info.value.key_path == key_path
    assert '\n' not in str(info.value)


# --- The malformed corpus ---------------------------------------------------------------------

def test_corpus_is_complete():
    files = {p.name for p in BAD.iterdir()} - {'EXPECTED.yaml'}
    assert files == set(EXPECTED)
    assert len(files) >= 35


@pytest.mark.parametrize('name', sorted(EXPECTED))
def test_malformed_scene_is_refused(name):
    path = BAD / name
    with pytest.raises(SceneError) as info:
        load_scene(path)
    expected = str(path) if EXPECTED[name] == '<file>' else EXPECTED[name]
    assert info.value.key_path == expected
    text = str(info.value)
    assert '\n' not in text and text == f'{expected}: {info.value.message}'
    assert info.value.message


def test_missing_file_and_directory(tmp_path):
    missing = tmp_path / 'nope.yaml'
    with pytest.raises(SceneError) as info:
        load_scene(missing)
    assert info.value.key_path == str(missing) and 'no such file' in str(info.value)
    with pytest.raises(SceneError) as info:
        load_scene(str(tmp_path))
    assert info.value.key_path == str(tmp_path)


def test_utf8_bom_is_accepted(tmp_path):
    path = tmp_path / 'bom.yaml'
    path.write_bytes(b'\xef\xbb\xbf' + (SCENES / 'fig4-4-behind.yaml').read_bytes())
    assert load_scene(path).name == 'fig4-4-behind'


# --- Geometry ---------------------------------------------------------------------------------

def _ref_box(p, lo, hi):
    """Brute-force signed distance to a box: clamp outside, nearest face inside."""
    out = []
    for q in p:
        if np.all(q >= lo) and np.all(q <= hi):
            out.append(-min(np.min(q - lo), np.min(hi - q)))
        else:
            out.append(np.linalg.norm(q - np.clip(q, lo, hi)))
    return np.array(out)


def _ref_polygon(yz, vertices):
    """Brute-force signed distance to a polygon: loop over points and edges."""
    path = MplPath(vertices)
    out = []
    for q in yz:
        best = np.inf
        for a, b in zip(vertices, np.roll(vertices, -1, axis=0)):
            d = b - a
            t = min(max(np.dot(q - a, d) / np.dot(d, d), 0.0), 1.0)
            best = min(best, np.linalg.norm(q - a - t * d))
        out.append(-best if path.contains_point(q) else best)
    return np.array(out)


CONCAVE = np.array([[0.0, 0.0], [0.03, 0.0], [0.03, 0.01], [0.01, 0.01], [0.01, 0.04],
                    [0.0, 0.04]])  # an L shape
STAR = np.array([[np.cos(a) * r, np.sin(a) * r + 0.05]
                 for a, r in zip(np.linspace(0, 2 * np.pi, 10, endpoint=False),
                                 [0.02, 0.008] * 5)])


def test_sphere_distance_matches_reference():
    rng = np.random.default_rng(1)
    centers = rng.uniform(-0.02, 0.02, (4, 3))
    radii = rng.uniform(0.002, 0.01, 4)
    obstacles = ObstacleSet([Obstacle(f'S{i}', 'sphere', center=c, radius=r)
                             for i, (c, r) in enumerate(zip(centers, radii))])
    points = rng.uniform(-0.03, 0.03, (500, 3))
    ref = np.linalg.norm(points[:, None] - centers, axis=-1) - radii
    np.testing.assert_allclose(obstacles.distances(points), ref, atol=1e-15)
    np.testing.assert_allclose(obstacles.distance(points), ref.min(axis=1), atol=1e-15)
    assert ((ref < 0).any(axis=1) == obstacles.collides(points)).all()


def test_box_distance_matches_reference():
    rng = np.random.default_rng(2)
    lows = rng.uniform(-0.02, 0.0, (3, 3))
    highs = lows + rng.uniform(0.002, 0.02, (3, 3))
    obstacles = ObstacleSet([Obstacle(f'B{i}', 'box', box_min=lo, box_max=hi)
                             for i, (lo, hi) in enumerate(zip(lows, highs))])
    points = rng.uniform(-0.03, 0.03, (400, 3))
    ref = np.stack([_ref_box(points, lo, hi) for lo, hi in zip(lows, highs)], axis=1)
    assert (ref < 0).any() and (ref > 0).any()
    np.testing.assert_allclose(obstacles.distances(points), ref, atol=1e-15)


@pytest.mark.parametrize('vertices', [CONCAVE, CONCAVE[::-1], STAR], ids=['L', 'L-cw', 'star'])
def test_polygon_distance_matches_reference(vertices):
    rng = np.random.default_rng(3)
    lo, hi = vertices.min(axis=0) - 0.01, vertices.max(axis=0) + 0.01
    yz = rng.uniform(lo, hi, (600, 2))
    points = np.column_stack([rng.uniform(-1.0, 1.0, len(yz)), yz])  # x is ignored
    obstacles = ObstacleSet([Obstacle('P', 'polygon', vertices=vertices)])
    ref = _ref_polygon(yz, vertices)
    assert (ref < 0).sum() > 30 and (ref > 0).sum() > 30
    np.testing.assert_allclose(obstacles.distance(points), ref, atol=1e-15)


def test_polygon_with_repeated_vertex():
    repeated = np.insert(CONCAVE, 2, CONCAVE[2], axis=0)
    points = np.random.default_rng(4).uniform(-0.01, 0.05, (300, 3))
    np.testing.assert_allclose(ObstacleSet([Obstacle('P', 'polygon', vertices=repeated)])
                               .distance(points),
                               ObstacleSet([Obstacle('P', 'polygon', vertices=CONCAVE)])
                               .distance(points), atol=1e-15)


def test_margin_inflation():
    rng = np.random.default_rng(5)
    obstacles = ObstacleSet([
        Obstacle('S', 'sphere', center=[0.0, 0.0, 0.05], radius=0.005),
        Obstacle('B', 'box', box_min=[-0.01, 0.01, 0.02], box_max=[0.01, 0.02, 0.03])])
    points = rng.uniform([-0.02, -0.01, 0.01], [0.02, 0.03, 0.07], (2000, 3))
    sphere = np.linalg.norm(points - [0.0, 0.0, 0.05], axis=1) - 0.005
    box = _ref_box(points, np.array([-0.01, 0.01, 0.02]), np.array([0.01, 0.02, 0.03]))
    for margin in (0.0, 0.001, 0.004):
        expected = (sphere < margin) | (box < margin)
        np.testing.assert_array_equal(obstacles.collides(points, margin), expected)
    assert obstacles.collides(points, 0.004).sum() > obstacles.collides(points).sum()
    # A surface point collides only with a positive margin.
    surface = np.array([0.0, 0.015, 0.03])  # on the box's top face
    assert not obstacles.collides(surface) and obstacles.collides(surface, 1e-6)


def test_2d_scene_geometry_ignores_x():
    scene = _scene(obstacles=[
        {'name': 'B', 'box': {'min': [0.015, 0.045], 'max': [0.03, 0.065]}},
        {'name': 'P', 'polygon': {'vertices': CONCAVE.tolist()}}])
    rng = np.random.default_rng(6)
    yz = rng.uniform([-0.05, 0.0], [0.05, 0.1], (500, 2))
    at_plane = scene.to_world(yz)
    off_plane = at_plane + np.column_stack([rng.uniform(-5, 5, len(yz)), np.zeros((500, 2))])
    obstacles = scene.obstacles_at()
    np.testing.assert_array_equal(obstacles.distances(at_plane), obstacles.distances(off_plane))
    ref_box = _ref_box(yz, np.array([0.015, 0.045]), np.array([0.03, 0.065]))
    np.testing.assert_allclose(obstacles.distances(at_plane)[:, 0], ref_box, atol=1e-15)
    assert scene.workspace.contains(off_plane).all()


def test_moving_obstacles():
    doc = {'name': 'S', 'sphere': {'center': [0.02, 0.05], 'radius': 0.004},
           'motion': {'kind': 'linear', 'velocity': [0.001, -0.002]}}
    poly = {'name': 'P', 'polygon': {'vertices': STAR.tolist()},
            'motion': {'kind': 'sinusoid', 'amplitude': [0.003, 0.001], 'period': 2.0}}
    box = {'name': 'B', 'box': {'min': [-0.03, 0.02], 'max': [-0.02, 0.03]}}
    scene = _scene(obstacles=[doc, poly, box])
    points = np.random.default_rng(7).uniform([0, -0.05, 0.0], [0, 0.05, 0.1], (800, 3))
    for t in (0.0, 0.3, 1.7):
        moved = scene.obstacles_at(t)
        shift_s = np.array([0.0, 0.001, -0.002]) * t
        shift_p = np.array([0.003, 0.001]) * math.sin(math.pi * t)
        np.testing.assert_allclose(
            moved.distances(points)[:, 0],
            np.linalg.norm(points - ([0.0, 0.02, 0.05] + shift_s), axis=1) - 0.004, atol=1e-15)
        np.testing.assert_allclose(moved.distances(points)[:, 1],
                                   _ref_polygon(points[:, 1:], STAR + shift_p), atol=1e-15)
        np.testing.assert_allclose(moved.distances(points)[:, 2],
                                   scene.obstacles_at(0.0).distances(points)[:, 2])
    assert scene.obstacles_at(0.0) is scene.obstacles_at()
    static = _scene(obstacles=[box])
    assert static.obstacles_at(5.0) is static.obstacles_at(0.0)


def test_motion_offset_shapes():
    linear = Motion('linear', velocity=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(linear.offset(2.0), [2.0, 4.0, 6.0])
    assert linear.offset(np.arange(4.0)).shape == (4, 3)
    wave = Motion('sinusoid', amplitude=[0.0, 1.0, 0.0], period=4.0, phase=0.5)
    np.testing.assert_allclose(wave.offset(np.array([0.0, 1.0]))[:, 1],
                               [math.sin(0.5), math.sin(math.pi / 2 + 0.5)])


def test_distance_shapes_and_empty_set():
    obstacles = ObstacleSet([Obstacle('S', 'sphere', center=[0, 0, 0], radius=1.0)])
    grid = np.zeros((4, 5, 3))
    assert obstacles.distance(grid).shape == (4, 5)
    assert obstacles.distances(grid).shape == (4, 5, 1)
    assert obstacles.distance(np.zeros((0, 3))).shape == (0,)
    assert np.ndim(obstacles.distance([2.0, 0.0, 0.0])) == 0
    empty = ObstacleSet([])
    assert len(empty) == 0
    assert np.isposinf(empty.distance(grid)).all() and empty.distance(grid).shape == (4, 5)
    assert not empty.collides(grid, margin=1.0).any()
    with pytest.raises(ValueError):
        obstacles.distance(np.zeros((3, 2)))


def test_many_points_across_chunks_match_single_obstacles():
    rng = np.random.default_rng(8)
    obstacles = [Obstacle(f'S{i}', 'sphere', center=rng.uniform(-0.02, 0.02, 3), radius=0.003)
                 for i in range(4)]
    obstacles += [Obstacle(f'B{i}', 'box', box_min=lo, box_max=lo + 0.005)
                  for i, lo in enumerate(rng.uniform(-0.02, 0.02, (3, 3)))]
    obstacles += [Obstacle('L', 'polygon', vertices=CONCAVE),
                  Obstacle('star', 'polygon', vertices=STAR - [0.0, 0.05]),
                  Obstacle('T', 'polygon', vertices=[[0.0, 0.0], [0.01, 0.0], [0.0, 0.01]])]
    obstacle_set = ObstacleSet(obstacles)
    points = rng.uniform(-0.03, 0.03, (60000, 3))
    combined = obstacle_set.distances(points)
    assert combined.shape == (60000, 10)
    for j, obstacle in enumerate(obstacles):
        np.testing.assert_array_equal(combined[:, j], ObstacleSet([obstacle]).distance(points))
    np.testing.assert_array_equal(obstacle_set.distance(points), combined.min(axis=1))


def test_workspace_contains():
    space = Workspace([-np.inf, -0.05, 0.0], [np.inf, 0.05, 0.1])
    points = np.array([[1e6, 0.0, 0.05], [0.0, 0.05, 0.1], [0.0, 0.05 + 1e-10, 0.0],
                       [0.0, 0.051, 0.05], [0.0, 0.0, -0.001]])
    np.testing.assert_array_equal(space.contains(points), [True, True, True, False, False])
    assert not space.contains(points[2], tol=0.0)
    assert space.contains(np.zeros((2, 3, 3))).shape == (2, 3)


def test_tissue_scale_at():
    tissue = Tissue(((0.0, 0.02, 1.0), (0.02, 0.05, 0.85), (0.06, 0.1, 1.1)))
    np.testing.assert_array_equal(tissue.scale_at(np.array([-0.01, 0.01, 0.02, 0.03, 0.055,
                                                            0.08, 0.2])),
                                  [1.0, 1.0, 1.0, 0.85, 1.0, 1.1, 1.0])
    assert tissue.scale_at(0.03) == 0.85 and isinstance(tissue.scale_at(0.03), float)
    assert Tissue().scale_at(np.zeros(3)).tolist() == [1.0, 1.0, 1.0]


def test_to_world_and_back():
    planar = _scene()
    np.testing.assert_array_equal(planar.to_world([0.01, 0.02]), [0.0, 0.01, 0.02])
    assert planar.to_world(np.zeros((5, 2))).shape == (5, 3)
    assert planar.from_world([0.0, 0.01, 0.02]) == [0.01, 0.02]
    spatial = load_scene(SCENES / 'biopsy-3d-7.yaml')
    assert spatial.from_world(spatial.to_world([1.0, 2.0, 3.0])) == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError):
        planar.to_world([1.0, 2.0, 3.0])


def test_records_are_read_only():
    scene = load_scene(SCENES / 'prostate-10.yaml')
    with pytest.raises(ValueError):
        scene.targets[0].position[0] = 1.0
    with pytest.raises(AttributeError):
        scene.kappa0 = 1.0
