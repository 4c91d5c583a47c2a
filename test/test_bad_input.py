"""
Bad input: every command refuses a malformed scene with exit 2 and one line, writing nothing.

The corpus of test/scenes_bad (with EXPECTED.yaml, the key path each file must name) goes
through `plan`, `simulate` and `run`, in process and as real `python -m needle_steering.cli`
processes, with every output option pointing into an empty directory that must stay empty.
A hypothesis property test then mutates the shipped scenes as documents (keys deleted or
renamed, types swapped, NaN and inf, negative numbers, vectors of the wrong length, duplicate
names, empty lists): each generated document either loads, and then `plan` writes a valid
plan, or is refused by all three commands the same way, never with a traceback.
"""

import contextlib
import copy
import io
import math
from pathlib import Path
import re
import subprocess
import sys
import tempfile
from unittest import mock

from hypothesis import event, given, HealthCheck, settings, strategies as st
import pytest
import yaml

from needle_steering.cli import main
from needle_steering.core import multi_target
from needle_steering.core.plan import read_plan, validate_plan
from needle_steering.core.rrt import RRTConfig
from needle_steering.core.scene import SceneError
from needle_steering.core.scene_yaml import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / 'config' / 'scenes'
BAD = Path(__file__).resolve().parent / 'scenes_bad'
BAD_FILES = sorted(p for p in BAD.iterdir() if p.name != 'EXPECTED.yaml')
EXPECTED = yaml.safe_load((BAD / 'EXPECTED.yaml').read_text())
COMMANDS = ('plan', 'simulate', 'run')
# Shipped scenes the property test starts from: 2D and 3D, static and moving, with every
# obstacle shape, tissue layers and tracking.
SEED_SCENES = ('prostate-10', 'short-3d-2', 'fig4-4-behind', 'homogeneous-3d-5-moving',
               'workspace-small')
# One key path: name, name[3], name.sub[0][1] ... or a file path (file-level problems).
KEY_PATH = re.compile(r'[^\s\[\].:]+(\[\d+\])*(\.[^\s\[\].:]+(\[\d+\])*)*')


def output_args(command: str, out: Path) -> list[str]:
    """Return every output option of a command, each pointing into `out`."""
    if command == 'plan':
        return ['-o', str(out / 'plan.json'), '--plot', str(out / 'plan.png')]
    if command == 'simulate':
        return ['--json', str(out / 'runs.json'), '--plot', str(out / 'runs.png'),
                '--runs', '2']
    return ['--record', str(out / 'bag')]


def run_in_process(argv: list[str]) -> tuple[int, str]:
    """Return the exit code and stderr of the command line run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    return code, err.getvalue()


def assert_refused(code: int, err: str, command: str, key_path: str | None = None) -> None:
    """Exit 2, exactly one line `needle-steering CMD: error: KEY: message`, no traceback."""
    assert code == 2, err
    assert err.count('\n') == 1 and err.endswith('\n'), err
    assert 'Traceback' not in err
    prefix = f'needle-steering {command}: error: '
    assert err.startswith(prefix), err
    if key_path is not None:
        assert err.startswith(f'{prefix}{key_path}: '), err


def expected_key(path: Path) -> str:
    return EXPECTED[path.name].replace('<file>', str(path))


def test_corpus_is_complete():
    """Every file has its expected key path, and the corpus covers the issue's cases."""
    assert sorted(EXPECTED) == [p.name for p in BAD_FILES]
    assert len(BAD_FILES) >= 30
    for path in BAD_FILES:
        with pytest.raises(SceneError) as exc:
            load_scene(path)
        assert exc.value.key_path == expected_key(path), path.name


@pytest.mark.parametrize('command', COMMANDS)
@pytest.mark.parametrize('path', BAD_FILES, ids=[p.name for p in BAD_FILES])
def test_bad_scene_refused_in_process(path, command, tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    code, err = run_in_process([command, str(path)] + output_args(command, out))
    assert_refused(code, err, command, expected_key(path))
    assert list(out.iterdir()) == []


@pytest.mark.parametrize('command', COMMANDS)
def test_missing_scene_file_refused(command, tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    missing = tmp_path / 'no-such-scene.yaml'
    code, err = run_in_process([command, str(missing)] + output_args(command, out))
    assert_refused(code, err, command, str(missing))
    assert 'no such file' in err
    assert list(out.iterdir()) == []


@pytest.mark.parametrize('command', COMMANDS)
def test_directory_as_scene_refused(command, tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    scene_dir = tmp_path / 'scene.yaml'
    scene_dir.mkdir()
    code, err = run_in_process([command, str(scene_dir)] + output_args(command, out))
    assert_refused(code, err, command, str(scene_dir))
    assert list(out.iterdir()) == []


# A few files of each kind of problem, as real processes (the console script's path).
SUBPROCESS_FILES = ('binary.yaml', 'nan-kappa0.yaml', 'unknown-target-key.yaml')


@pytest.mark.parametrize('command', COMMANDS)
@pytest.mark.parametrize('name', SUBPROCESS_FILES)
def test_bad_scene_refused_by_a_real_process(name, command, tmp_path):
    path = BAD / name
    out = tmp_path / 'out'
    out.mkdir()
    proc = subprocess.run([sys.executable, '-m', 'needle_steering.cli', command, str(path)]
                          + output_args(command, out), capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert_refused(proc.returncode, proc.stderr, command, expected_key(path))
    assert proc.stdout == ''
    assert list(out.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out']


# --- Property test over scene documents ----------------------------------------------------

def _paths(doc, prefix=()) -> list[tuple]:
    """Return the path (keys and indices) of every node below the document's root."""
    out = []
    items = doc.items() if isinstance(doc, dict) else (
        enumerate(doc) if isinstance(doc, list) else ())
    for key, value in items:
        out.append(prefix + (key,))
        out += _paths(value, prefix + (key,))
    return out


def _parent(doc, path: tuple):
    node = doc
    for key in path[:-1]:
        node = node[key]
    return node


NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    st.integers(-10**6, 10**6), st.sampled_from([0, 0.0, -0.0, -1e-3, 1e300]))
SCALARS = st.one_of(NUMBERS, st.booleans(), st.none(), st.text(max_size=6))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=4), st.just({}),
                   st.dictionaries(st.sampled_from(['min', 'max', 'x']), SCALARS, max_size=2))


OPTIONAL_KEYS = {'target_radius', 'safety_margin', 'obstacles', 'tissue', 'tracking', 'motion',
                 'direction', 'max_turn_deg', 'kappa_layers', 'kappa_noise', 'phi_noise_deg',
                 'rate_hz', 'position_noise', 'phase'}
# Mutations and the nodes they apply to. Some keep a scene valid (an optional key dropped, a
# number nudged), so that both outcomes of the property occur often.
MUTATIONS = ('delete', 'drop_optional', 'rename', 'replace', 'nonfinite', 'negate', 'nudge',
             'resize', 'duplicate', 'empty')


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _applies(kind: str, path: tuple, value, parent) -> bool:
    if kind in ('negate', 'nudge', 'nonfinite'):
        return _is_number(value)
    if kind == 'drop_optional':
        return path[-1] in OPTIONAL_KEYS
    if kind == 'rename':
        return isinstance(parent, dict)
    if kind == 'resize':
        return isinstance(value, list)
    if kind == 'duplicate':
        return isinstance(parent, list)
    if kind == 'empty':
        return isinstance(value, (list, dict))
    return True


@st.composite
def mutated_documents(draw):
    """Draw a shipped scene as a document and apply one to three mutations."""
    name = draw(st.sampled_from(SEED_SCENES))
    doc = yaml.safe_load((SCENES / f'{name}.yaml').read_text())
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(MUTATIONS))
        paths = [p for p in _paths(doc) if _applies(kind, p, _parent(doc, p)[p[-1]],
                                                    _parent(doc, p))]
        if not paths:
            continue
        path = paths[draw(st.integers(0, len(paths) - 1))]
        parent, key = _parent(doc, path), path[-1]
        value = parent[key]
        if kind in ('delete', 'drop_optional'):
            del parent[key]
        elif kind == 'rename':
            parent[f'{key}{draw(st.sampled_from(["_", "s", "x"]))}'] = parent.pop(key)
        elif kind == 'replace':
            parent[key] = draw(VALUES)
        elif kind == 'nonfinite':
            parent[key] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        elif kind == 'negate':
            parent[key] = -value if value else -1.0
        elif kind == 'nudge':
            parent[key] = value * draw(st.floats(0.8, 1.2))
        elif kind == 'resize':
            if value and draw(st.booleans()):
                value.pop()
            else:
                value.append(copy.deepcopy(value[-1]) if value else 0.0)
        elif kind == 'duplicate':
            parent.insert(key, copy.deepcopy(value))  # same name twice, or a repeated number
        else:
            parent[key] = type(value)()
    return doc


def _tiny_config(scene):
    """Return a planner with a tiny budget: every generated scene plans in well under 1 s."""
    config = _default_config(scene)
    return multi_target.PlannerConfig(
        rrt=RRTConfig(trees=4, max_iterations=40, quorum=0.5, time_budget_s=0.3),
        second_level=config.second_level, candidates=1, retry_factor=1,
        first_attempt_iterations=10)


_default_config = multi_target.default_config


@settings(max_examples=200, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(mutated_documents())
def test_mutated_scene_documents_load_or_are_refused(doc):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene_file = tmp / 'scene.yaml'
        scene_file.write_text(yaml.safe_dump(doc, sort_keys=False), encoding='utf8')
        out = tmp / 'out'
        out.mkdir()
        try:
            scene = load_scene(scene_file)
        except SceneError as exc:
            event('refused')
            assert '\n' not in str(exc)
            assert KEY_PATH.fullmatch(exc.key_path), exc.key_path
            for command in COMMANDS:
                code, err = run_in_process([command, str(scene_file)]
                                           + output_args(command, out))
                assert_refused(code, err, command, exc.key_path)
                assert list(out.iterdir()) == []
            return
        event('loads')
        with mock.patch.object(multi_target, 'default_config', _tiny_config):
            code, err = run_in_process(['plan', str(scene_file), '-o', str(out / 'plan.json')])
        assert code == 0, err
        assert err == ''
        plan = read_plan(out / 'plan.json')
        assert validate_plan(plan, scene) == []
        assert sorted(plan.reached + plan.unreached) == sorted(scene.target_names())


@pytest.mark.parametrize('argv, expected', [
    (['run', str(SCENES / 'short-3d-2.yaml'), '--record', '{nonempty}'], 'not empty'),
    (['simulate', str(SCENES / 'short-3d-2.yaml'), '--runs', '0'], '--runs'),
    (['report', '{missing}'], 'no such bag'),
    (['replay', '{missing}'], 'no such bag'),
])
def test_bad_options_of_other_modules_in_a_real_process(argv, expected, tmp_path):
    """Check BadInput raised outside cli.py is one line too when run as `python -m ...cli`."""
    nonempty = tmp_path / 'full'
    nonempty.mkdir()
    (nonempty / 'keep').write_text('x')
    argv = [a.format(nonempty=nonempty, missing=tmp_path / 'missing') for a in argv]
    proc = subprocess.run([sys.executable, '-m', 'needle_steering.cli', *argv],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert_refused(proc.returncode, proc.stderr, argv[0])
    assert expected in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ['full']
    assert [p.name for p in nonempty.iterdir()] == ['keep']
