"""The command line: outputs, exit codes and one-line errors (docs/cli.md)."""

import json
from pathlib import Path
import subprocess
import sys

import pytest
import yaml

from needle_steering.cli import main
from needle_steering.core.plan import read_plan, validate_plan
from needle_steering.core.scene_yaml import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / 'config' / 'scenes'
BAD = Path(__file__).resolve().parent / 'scenes_bad'
BAD_FILES = sorted(p for p in BAD.iterdir() if p.name != 'EXPECTED.yaml')


def test_plan_writes_a_valid_plan(tmp_path, capsys):
    out = tmp_path / 'sub' / 'plan.json'
    assert main(['plan', str(SCENES / 'workspace-small.yaml'), '--seed', '5', '-o',
                 str(out)]) == 0
    text = capsys.readouterr().out
    assert 'reached 10/10 targets' in text and 'insertion length' in text
    assert 'planning time' in text
    plan = read_plan(out)
    assert validate_plan(plan, load_scene(SCENES / 'workspace-small.yaml')) == []
    assert json.loads(out.read_text())['strategy'] == 'multi-target'


def test_plan_sequential_and_unreachable(tmp_path, capsys):
    out = tmp_path / 'plan.json'
    assert main(['plan', str(SCENES / 'unreachable-behind-obstacle.yaml'), '--strategy',
                 'sequential', '-o', str(out)]) == 0
    assert 'unreachable (set aside): T4' in capsys.readouterr().out
    assert read_plan(out).unreached == ['T4']


def test_help_exits_zero():
    with pytest.raises(SystemExit) as exc:
        main(['plan', '--help'])
    assert exc.value.code == 0


@pytest.mark.parametrize('path', BAD_FILES, ids=[p.name for p in BAD_FILES])
def test_bad_scene_is_refused_with_one_line(path, tmp_path, capsys):
    expected = yaml.safe_load((BAD / 'EXPECTED.yaml').read_text())[path.name]
    expected = expected.replace('<file>', str(path))
    out = tmp_path / 'plan.json'
    assert main(['plan', str(path), '-o', str(out), '--plot', str(tmp_path / 'p.png')]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'Traceback' not in err
    assert f'error: {expected}:' in err
    assert list(tmp_path.iterdir()) == []


def test_missing_scene_and_bad_options(tmp_path, capsys):
    assert main(['plan', str(tmp_path / 'nope.yaml')]) == 2
    assert capsys.readouterr().err.count('\n') == 1
    with pytest.raises(SystemExit) as exc:
        main(['plan', str(SCENES / 'prostate-10.yaml'), '--strategy', 'zigzag'])
    assert exc.value.code == 2
    assert capsys.readouterr().err.count('\n') == 1
    assert main(['plan', str(SCENES / 'prostate-10.yaml'), '-o', str(tmp_path)]) == 2


def test_console_script_prints_no_traceback(tmp_path):
    """The real process: exit 2, one line on stderr, nothing written."""
    out = tmp_path / 'plan.json'
    proc = subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'plan',
                           str(BAD_FILES[0]), '-o', str(out)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count('\n') == 1 and 'Traceback' not in proc.stderr
    assert not out.exists()


def test_kappa_min_option(tmp_path, capsys):
    """Section 4.4: a curvature floor makes plans no shorter; out-of-range values exit 2."""
    scene = SCENES / 'workspace-small.yaml'
    free, floor = tmp_path / 'free.json', tmp_path / 'floor.json'
    assert main(['plan', str(scene), '-o', str(free)]) == 0
    assert main(['plan', str(scene), '--kappa-min', '15', '-o', str(floor)]) == 0
    plan = read_plan(floor)
    assert validate_plan(plan, load_scene(scene)) == []
    assert all(s.curvature >= 15 - 1e-6 for s in plan.segments)
    assert plan.insertion_length > read_plan(free).insertion_length
    capsys.readouterr()
    assert main(['plan', str(scene), '--kappa-min', '30']) == 2
    assert 'kappa-min' in capsys.readouterr().err
