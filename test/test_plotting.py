"""Plan figures: PNGs written atomically, what the tree drawing reads from a plan."""

from dataclasses import replace
from pathlib import Path
import struct
import subprocess
import sys

import numpy as np
import pytest

from needle_steering.core.kinematics import make_pose
from needle_steering.core.multi_target import default_config, plan_scene
from needle_steering.core.plan import PlanBuilder
from needle_steering.core.scene_yaml import load_scene
from needle_steering import plotting

SCENES = Path(__file__).resolve().parent.parent / 'config' / 'scenes'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def planned():
    """Plan the three scenes once (MT-RRT, seed 1) for all tests of this module."""
    out = {}
    for name in ('prostate-10', 'unreachable-behind-obstacle', 'biopsy-3d-7'):
        scene = load_scene(SCENES / f'{name}.yaml')
        # The figure needs a plan with a target set aside, not the proof that it must be.
        config = replace(default_config(scene), unreachable_test=False)
        out[name] = scene, plan_scene(scene, 'multi', config, seed=1)
    return out


def png_size(path: Path) -> tuple[int, int]:
    """Return (width, height) from the IHDR chunk, checking the PNG signature."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_SIGNATURE
    assert head[12:16] == b'IHDR'
    return struct.unpack('>II', head[16:24])


def has_color(image: np.ndarray, hex_color: str, tol: float = 0.08) -> bool:
    """Whether some pixel of an RGB(A) float image is within `tol` of `hex_color`."""
    rgb = np.array([int(hex_color[k:k + 2], 16) for k in (1, 3, 5)]) / 255.0
    return bool(np.any(np.all(np.abs(image[..., :3] - rgb) < tol, axis=-1)))


@pytest.mark.parametrize('name', ['prostate-10', 'unreachable-behind-obstacle', 'biopsy-3d-7'])
def test_plot_plan_writes_a_png_of_the_tree(planned, tmp_path, name):
    import matplotlib.image

    scene, plan = planned[name]
    path = tmp_path / 'figs' / 'nested' / f'{name}.png'   # the directories do not exist yet
    plotting.plot_plan(plan, scene, path)
    width, height = png_size(path)
    assert 800 <= width <= 3000 and 800 <= height <= 3000
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == (height, width)
    assert has_color(image, plotting.PALETTE[0])          # the first insertion is drawn
    assert has_color(image, plotting.UNREACHED) == bool(plan.unreached)
    assert [p.name for p in path.parent.iterdir()] == [path.name]
    assert path.stat().st_mode & 0o444 == 0o444   # readable by all, unlike a mkstemp file


def test_second_call_replaces_the_file_and_leaves_no_temp_file(planned, tmp_path):
    scene, plan = planned['prostate-10']
    path = tmp_path / 'plan.png'
    plotting.plot_plan(plan, scene, path, title='first')
    first = path.read_bytes()
    plotting.plot_plan(plan, scene, path, title='second', retraction_states=False)
    assert path.read_bytes() != first
    png_size(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['plan.png']


def test_failed_save_keeps_the_old_file_and_removes_the_temp_file(planned, tmp_path,
                                                                  monkeypatch):
    from matplotlib.figure import Figure

    scene, plan = planned['prostate-10']
    path = tmp_path / 'plan.png'
    path.write_bytes(b'old')

    def fail(self, *args, **kwargs):
        raise OSError('disk full')

    monkeypatch.setattr(Figure, 'savefig', fail)
    with pytest.raises(OSError, match='disk full'):
        plotting.plot_plan(plan, scene, path)
    assert path.read_bytes() == b'old'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['plan.png']


def test_side_by_side_compares_multi_and_sequential(planned, tmp_path):
    scene, multi = planned['prostate-10']
    sequential = plan_scene(scene, 'sequential', seed=1)
    path = tmp_path / 'compare.png'
    plotting.plot_plans_side_by_side([multi, sequential], scene, path)
    width, height = png_size(path)
    assert width > 1.4 * height   # two panels next to each other
    with pytest.raises(ValueError, match='plans'):
        plotting.plot_plans_side_by_side([], scene, tmp_path / 'none.png')
    assert not (tmp_path / 'none.png').exists()


@pytest.mark.parametrize('name', ['unreachable-behind-obstacle', 'biopsy-3d-7'])
def test_a_plan_that_reaches_nothing_is_drawn(tmp_path, name):
    scene = load_scene(SCENES / f'{name}.yaml')
    plan = PlanBuilder().build(scene.name, scene.dimension, scene.kappa0, 'multi-target',
                               scene.target_names(), 0.0)
    path = tmp_path / 'empty.png'
    plotting.plot_plan(plan, scene, path)
    png_size(path)


def test_tree_reads_trunks_branches_retraction_states_and_reach_order():
    # A full insertion of three pieces to A, a branch to B from the end of the first piece,
    # then a second full insertion to C.
    start = make_pose(np.eye(3), np.zeros(3))
    b = PlanBuilder()
    trunk = [b.add_segment(None, start, 0.01, 0.0, 0.0)]
    for _ in range(2):
        trunk.append(b.add_segment(trunk[-1], b.segments[trunk[-1]].end, 0.01, 10.0, 0.0))
    for sid in trunk:
        b.insert(sid)
    b.reach('A')
    branch = b.add_segment(trunk[0], b.segments[trunk[0]].end, 0.02, 20.0, np.pi)
    b.insert(branch)
    b.reach('B')
    b.move_to(None)
    second = b.add_segment(None, start, 0.03, 5.0, np.pi)
    b.insert(second)
    b.reach('C')
    plan = b.build('hand-made', 3, 20.0, 'multi-target', ['D'], 0.0)

    tree = plotting._tree(plan)
    assert tree.trunk.tolist() == [True, True, True, False, True]
    assert tree.insertion.tolist() == [0, 0, 0, 0, 1]
    assert tree.insertions == 2
    assert tree.order == {'A': 1, 'B': 2, 'C': 3}
    assert tree.reach_insertion == {'A': 0, 'B': 0, 'C': 1}
    np.testing.assert_allclose(tree.states, [[0.0, 0.0, 0.01]], atol=1e-12)
    assert tree.state_on_trunk.tolist() == [True]
    # Every segment is drawn from its start to its end.
    for seg, points in zip(plan.segments, tree.points):
        np.testing.assert_allclose(points[0], seg.start[:3, 3], atol=1e-12)
        np.testing.assert_allclose(points[-1], seg.end[:3, 3], atol=1e-12)


def test_importing_the_package_and_plotting_does_not_import_matplotlib():
    code = ('import sys, needle_steering.core.multi_target, needle_steering.plotting; '
            "sys.exit('matplotlib' in sys.modules)")
    assert subprocess.run([sys.executable, '-c', code], timeout=60).returncode == 0
