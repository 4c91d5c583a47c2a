"""Without rclpy the suite fails loudly, naming it; `make test-core` alone runs without it."""

from pathlib import Path
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]


def _pytest_without_rclpy(tmp_path, *args, core_only=False):
    # A package named rclpy that fails to import stands for a machine without ROS 2.
    fake = tmp_path / 'no_ros' / 'rclpy'
    fake.mkdir(parents=True)
    (fake / '__init__.py').write_text("raise ImportError('No module named rclpy')\n")
    env = {'PATH': '/usr/bin:/bin', 'PYTHONPATH': str(fake.parent), 'HOME': str(tmp_path)}
    if core_only:
        env['NEEDLE_STEERING_CORE_ONLY'] = '1'
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)


def test_the_suite_stops_naming_rclpy(tmp_path):
    result = _pytest_without_rclpy(tmp_path, 'test/test_structure.py')
    assert result.returncode != 0
    assert 'rclpy cannot be imported' in result.stdout + result.stderr


def test_core_only_runs_the_core_tests_and_leaves_out_the_ros_modules(tmp_path):
    # The whole folder is collected (modules importing ROS 2 at their top left out), one
    # core test selected.
    result = _pytest_without_rclpy(tmp_path, '-m', 'not ros', '-k', 'only_cli_imports', 'test',
                                   core_only=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert '1 passed' in result.stdout
