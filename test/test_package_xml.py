"""package.xml names every package the code imports, each by a rosdep key (issue 10)."""

import ast
from pathlib import Path
import sys
import xml.etree.ElementTree as ET

ROOT = Path(__file__).resolve().parents[1]
# Import name -> rosdep key (rosdistro's rosdep/base.yaml and python.yaml; ROS packages by
# their own name). mcap has no key of its own: mcap-ros2-support's pip install brings it.
ROSDEP_KEYS = {
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib', 'mpl_toolkits': 'python3-matplotlib',
    'filterpy': 'python3-filterpy-pip', 'rosbags': 'python3-rosbags-pip',
    'mcap': 'mcap-ros2-support', 'pytest': 'python3-pytest', 'hypothesis': 'python3-hypothesis',
    'flake8': 'python3-flake8', 'pydocstyle': 'pydocstyle',
    # The study command's Dask cluster: Debian's python3-distributed (it brings python3-dask).
    'dask': 'python3-distributed', 'distributed': 'python3-distributed',
    # `run --foxglove` (the live extra, imported only then): a pip key, as for filterpy.
    'foxglove': 'python3-foxglove-sdk-pip',
}
ROS_PACKAGES = {'rclpy', 'ament_index_python', 'builtin_interfaces', 'rcl_interfaces',
                'lifecycle_msgs', 'std_msgs', 'geometry_msgs', 'nav_msgs', 'sensor_msgs',
                'trajectory_msgs', 'visualization_msgs', 'diagnostic_msgs', 'rosgraph_msgs'}


def _imports(folder: str) -> set[str]:
    found = set()
    for path in (ROOT / folder).rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf8'))):
            if isinstance(node, ast.Import):
                found |= {alias.name.split('.')[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split('.')[0])
    local = {path.stem for path in (ROOT / folder).rglob('*.py')}  # helpers beside the tests
    return found - set(sys.stdlib_module_names) - local - {'needle_steering', '__future__'}


def _depends(*tags: str) -> set[str]:
    root = ET.parse(ROOT / 'package.xml').getroot()
    return {element.text.strip() for tag in tags for element in root.iter(tag)}


def test_every_import_is_an_exec_depend():
    run = _depends('exec_depend', 'depend')
    for name in sorted(_imports('needle_steering')):
        key = name if name in ROS_PACKAGES else ROSDEP_KEYS.get(name)
        assert key is not None, f'{name}: imported by the package, no rosdep key known'
        assert key in run, f'{name}: package.xml has no exec_depend {key}'


def test_every_test_import_is_a_test_depend():
    deps = _depends('exec_depend', 'depend', 'test_depend')
    for name in sorted(_imports('test')):
        key = name if name in ROS_PACKAGES else ROSDEP_KEYS.get(name)
        assert key is not None, f'{name}: imported by the tests, no rosdep key known'
        assert key in deps, f'{name}: package.xml has no test_depend {key}'
