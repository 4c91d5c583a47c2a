"""
The package builds and tests with colcon (colcon-common-extensions from PyPI).

colcon goes into a directory of its own (`pip install --target`, with setuptools < 80, which
colcon's ament_python build needs) and runs on this venv's python, so the build and the tests
see the ROS 2 wheels; nothing is installed into the venv. The package is copied into a fresh
workspace, built (`colcon build`: console scripts in lib/needle_steering, the ament index
marker, config and scenes in share/) and tested (`colcon test` on a fast subset of the suite,
`colcon test-result`). Skipped, with the reason, when PyPI cannot be reached.
Measured on 2 cores: 20 s in all (install 8 s, build 2 s, test 8 s).
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'out', 'bags',
                                '__pycache__', '*.egg-info', '.pytest_cache')
PIP_TIMEOUT_S = 300
# A fast, ROS-free part of the suite is enough to show that colcon runs the package's tests.
PYTEST_ARGS = ['-q', '-p', 'no:cacheprovider', '-m', 'not ros', '-k', 'kinematics or report']

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope='module')
def colcon_env(tmp_path_factory):
    """Install colcon into a directory of its own; return the environment that runs it."""
    target = tmp_path_factory.mktemp('colcon-lib')
    result = subprocess.run(
        [sys.executable, '-m', 'pip', 'install', '-q', '--disable-pip-version-check',
         '--target', str(target), 'colcon-common-extensions', 'setuptools<80'],
        capture_output=True, text=True, timeout=PIP_TIMEOUT_S)
    if result.returncode != 0:
        tail = ' '.join(result.stderr.strip().splitlines()[-1:])
        pytest.skip(f'cannot install colcon-common-extensions from PyPI: {tail}')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(target), env.get('PYTHONPATH')]))
    env.pop('AMENT_PREFIX_PATH', None)  # colcon's install/ provides it
    return env


def colcon(env: dict, workspace: Path, *args: str) -> subprocess.CompletedProcess:
    """Run colcon in the workspace with this venv's python."""
    return subprocess.run([sys.executable, '-m', 'colcon', *args], cwd=workspace, env=env,
                          capture_output=True, text=True, timeout=600)


def test_colcon_build_and_test(colcon_env, tmp_path):
    workspace = tmp_path / 'ws'
    shutil.copytree(ROOT, workspace / 'src' / 'needle_steering', ignore=IGNORE)

    build = colcon(colcon_env, workspace, 'build', '--event-handlers', 'console_direct-')
    assert build.returncode == 0, build.stdout + build.stderr
    assert 'Summary: 1 package finished' in build.stdout
    install = workspace / 'install' / 'needle_steering'
    assert (install / 'lib' / 'needle_steering' / 'needle-steering').exists()
    share = install / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'needle_steering').exists()
    assert (share / 'needle_steering' / 'package.xml').exists()
    assert (share / 'needle_steering' / 'config' / 'scenes' / 'short-3d-2.yaml').exists()

    test = colcon(colcon_env, workspace, 'test', '--event-handlers', 'console_direct-',
                  '--pytest-args', *PYTEST_ARGS)
    assert test.returncode == 0, test.stdout + test.stderr
    result = colcon(colcon_env, workspace, 'test-result', '--verbose')
    assert result.returncode == 0, result.stdout + result.stderr
    summary = [line for line in result.stdout.splitlines() if line.startswith('Summary:')]
    assert summary and ' 0 errors, 0 failures' in summary[-1], result.stdout
    assert int(summary[-1].split()[1]) >= 20  # the subset ran (pytest's junit xml)
