"""
The README's example test, as a user writes one: only the needle_steering pytest plugin.

Nothing here comes from the project's test directory (no conftest fixture, no helper): the
fixtures are the plugin's (needle_steering.testing, a pytest11 entry point).
"""

from pathlib import Path

import pytest

from needle_steering.testing import assert_bags_agree

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'short-3d-2'

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def test_estimator_reproduces_the_recorded_estimates(ros_node_process, bag_recorder,
                                                     bag_replay):
    ros_node_process('needle_steering.ros.curvature_estimator_node',
                     {'scene_file': ROOT / 'config/scenes/short-3d-2.yaml'})
    recording = bag_recorder(['/needle/kappa_max'])  # waits for the estimator's publisher
    bag_replay(BAG, ['/needle/tip_pose', '/needle/joint_states', '/needle/tracker_status'],
               speed=2, wait_for=['curvature_estimator'])
    assert_bags_agree(BAG, recording.stop(), ['/needle/kappa_max'])
