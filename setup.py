"""Packaging for needle_steering (ament_python; also plain pip)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'needle_steering'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/config/scenes', glob('config/scenes/*.yaml')),
        ('share/' + package_name + '/config/studies', glob('config/studies/*.yaml')),
        ('share/' + package_name + '/config/foxglove', glob('config/foxglove/*.json')),
    ],
    python_requires='>=3.10',
    # rclpy and the message packages come from a sourced ROS 2 Jazzy, or from the PyPI
    # wheels of the 'ros' extra (the Makefile installs it); they are not hard requirements.
    install_requires=[
        'numpy>=1.24',
        'scipy>=1.10',
        'filterpy>=1.4.5',
        'mcap>=1.1',
        'rosbags>=0.10',
        'pyyaml>=6.0',
        'matplotlib>=3.6',
    ],
    extras_require={
        'ros': [
            'ros-jazzy-rclpy',
            'ros-jazzy-common-interfaces',
            'ros-jazzy-rmw-fastrtps-cpp',
        ],
        # `needle-steering study`: runs on a local or remote Dask cluster.
        'study': ['distributed>=2024.1'],
        'test': ['pytest', 'pytest-timeout', 'hypothesis', 'flake8', 'pydocstyle'],
        # `run --foxglove`: the live view over the Foxglove WebSocket protocol (live.py).
        'live': ['foxglove-sdk>=0.30'],
    },
    zip_safe=True,
    maintainer='needle_steering maintainers',
    maintainer_email='maintainers@needle-steering.dev',
    description='Bevel-tip needle steering: RRT planning and closed-loop simulation, ROS 2 nodes.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'needle-steering = needle_steering.cli:main',
            'insertion_device = needle_steering.ros.insertion_device_node:main',
            'ultrasound_tracker = needle_steering.ros.ultrasound_tracker_node:main',
            'curvature_estimator = needle_steering.ros.curvature_estimator_node:main',
            'replanner = needle_steering.ros.replanner_node:main',
        ],
        # The pytest plugin of bag-based integration tests (docs/testing.md).
        'pytest11': ['needle_steering = needle_steering.testing'],
    },
)
