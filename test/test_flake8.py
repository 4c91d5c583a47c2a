"""The code keeps ROS 2 Python style: flake8 at 99 columns and pep257 docstrings."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_flake8():
    from flake8.api import legacy
    style = legacy.get_style_guide(max_line_length=99, quiet=1)
    report = style.check_files([str(ROOT / name) for name in ('needle_steering', 'test',
                                                              'setup.py')])
    assert report.total_errors == 0, 'flake8 found errors (run: python -m flake8)'


def test_pep257():
    import pydocstyle
    # ament_pep257's choice: pep257 minus the missing-docstring and two layout checks.
    ignore = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107', 'D203', 'D212',
              'D404']
    files = [str(p) for name in ('needle_steering', 'test') for p in sorted(
        (ROOT / name).rglob('*.py'))]
    properties = {'property', 'cached_property', 'functools.cached_property'}  # as its CLI
    errors = [str(e) for e in pydocstyle.check(files, ignore=ignore,
                                               property_decorators=properties)]
    assert not errors, '\n'.join(errors[:20])
