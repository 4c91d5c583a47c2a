"""
Two rigs on one ROS domain: `run --namespace` puts every node and topic of a run under /NS.

Two runs of short-3d-2 (seeds 1 and 2) at the same time, on the same --domain-id, under
/rig1 and /rig2. Each bag has every topic under its own namespace only, the device's lifecycle
transitions among them, and reports exactly what the same run reports alone (the in-process
run, which test_integration holds the ROS run to).
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import pytest
from rosbags.highlevel import AnyReader

from needle_steering.core.closed_loop import run_closed_loop
from needle_steering.core.report import report_from_record
from needle_steering.core.scene_yaml import load_scene
from needle_steering.ros.qos import TOPIC_TYPES

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
RUN_TIMEOUT_S = 600
RIGS = {'rig1': 1, 'rig2': 2}  # namespace -> seed

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(2 * RUN_TIMEOUT_S)]


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """Start both runs together on the test's domain; return {namespace: bag directory}."""
    work = tmp_path_factory.mktemp('namespaces')
    domain = os.environ['ROS_DOMAIN_ID']  # conftest: this test run's own
    processes, bags = {}, {}
    for namespace, seed in RIGS.items():
        bags[namespace] = work / namespace
        processes[namespace] = subprocess.Popen(
            [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--seed', str(seed),
             '--record', str(bags[namespace]), '--domain-id', domain, '--namespace', namespace],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for namespace, process in processes.items():
        out, err = process.communicate(timeout=RUN_TIMEOUT_S)
        assert process.returncode == 0, f'{namespace}:\n{out}\n{err}'
        assert f'under /{namespace} on ROS_DOMAIN_ID={domain}' in err
    return bags


def _bag(path):
    with AnyReader([path]) as reader:
        topics = {conn.topic: conn.msgtype for conn in reader.connections}
        messages = {topic: [] for topic in topics}
        for conn, _, raw in reader.messages():
            messages[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return topics, messages


@pytest.mark.parametrize('namespace', sorted(RIGS))
def test_each_bag_is_complete_under_its_namespace(runs, namespace):
    topics, messages = _bag(runs[namespace])
    expected = {f'/{namespace}{topic}': msgtype for topic, msgtype in TOPIC_TYPES.items()}
    assert topics == expected  # every topic, /clock too (/rigN/clock), nothing of the other
    for topic in ('/needle/tip_pose', '/sim/tip_pose', '/needle/events', '/clock',
                  '/needle/joint_states', '/needle/command'):
        assert messages[f'/{namespace}{topic}'], topic
    transitions = [(e.start_state.label, e.goal_state.label)
                   for e in messages[f'/{namespace}/insertion_device/transition_event']]
    assert transitions == [('unconfigured', 'configuring'), ('configuring', 'inactive'),
                           ('inactive', 'activating'), ('activating', 'active')]
    graph = json.loads((runs[namespace] / 'logs' / 'graph.json').read_text())
    for node, endpoints in graph['connected'].items():
        assert all(t.startswith(f'/{namespace}/') for t in endpoints['publishes']
                   if t not in ('/rosout', '/parameter_events')), (node, endpoints)


@pytest.mark.parametrize('namespace', sorted(RIGS))
def test_each_run_reports_as_alone(runs, namespace):
    out = runs[namespace].parent / f'{namespace}.json'
    subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(runs[namespace]),
                    '--json', str(out)], check=True, capture_output=True, timeout=120, cwd=ROOT)
    report = json.loads(out.read_text())
    alone = report_from_record(run_closed_loop(load_scene(SCENE), 'multi', RIGS[namespace], 1.0))
    assert (report['scene'], report['seed']) == ('short-3d-2', RIGS[namespace])
    assert report['duration_s'] == alone['duration_s']
    assert report['insertion_length_m'] == pytest.approx(alone['insertion_length_m'], abs=1e-9)
    for got, want in zip(report['targets'], alone['targets']):
        assert (got['name'], got['reached']) == (want['name'], want['reached'])
        if want['reached']:
            assert got['reach_time_s'] == want['reach_time_s']
            assert got['error_m'] == pytest.approx(want['error_m'], abs=1e-9)
