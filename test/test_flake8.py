"""The code keeps ROS 2 Python style: flake8 (pycodestyle, pyflakes) at 99 columns."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_flake8():
    legacy = pytest.importorskip('flake8.api.legacy')
    style = legacy.get_style_guide(max_line_length=99, quiet=1)
    report = style.check_files([str(ROOT / name) for name in ('needle_steering', 'test',
                                                              'setup.py')])
    assert report.total_errors == 0, 'flake8 found errors (run: python -m flake8)'
