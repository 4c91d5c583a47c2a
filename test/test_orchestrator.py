"""
`needle-steering run` machinery: bad input, child environment, graph wait, lockstep clock.

Node processes here are stand-ins (test/standin_node.py) that offer the real nodes' endpoints
and publish on their timers, so these tests check the orchestrator alone, quickly; the real
nodes run in test_integration.py.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import pytest
import yaml

from needle_steering import orchestrator as orch
from needle_steering import run_plan
from needle_steering.cli import main
from needle_steering.core.scene_yaml import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
STANDIN = Path(__file__).resolve().parent / 'standin_node.py'
BAD_SCENE = Path(__file__).resolve().parent / 'scenes_bad' / 'empty-targets.yaml'
RUN_TIMEOUT_S = 120  # wall, for one stand-in run (startup of 5 processes on 2 cores, load)


# --- Pure parts ------------------------------------------------------------------------------

def test_clock_step_divides_every_period():
    assert run_plan.clock_step_ns([0.04, 0.02, 1.0]) == 20_000_000
    assert run_plan.clock_step_ns([0.04, 1.0]) == 40_000_000
    assert run_plan.clock_step_ns([0.03, 0.05]) == 10_000_000
    with pytest.raises(ValueError):
        run_plan.clock_step_ns([0.04, 0.0])
    with pytest.raises(ValueError):
        run_plan.clock_step_ns([])


def test_timer_plan_from_scene_and_parameters():
    scene = load_scene(SCENE)  # 25 Hz tracker
    params = {'/**': {'ros__parameters': {'delta': 2.0}},
              '/**/insertion_device': {'ros__parameters': {'publish_period': 0.01}}}
    plan = run_plan.timer_plan(scene, params, None, orch.NODE_SPECS)
    assert plan.delta_s == 2.0
    # The device and the tracker catch up the ticks they stepped over: the step is the
    # replanning interval, after a first step of the finest gate period (time 0 is no jump).
    assert plan.step_ns == 2 * 10**9
    assert plan.first_step_ns == 10_000_000
    assert plan.gate_periods_ns == {'/sim/tip_pose': 10_000_000,
                                    '/needle/tracker_status': 40_000_000,
                                    '/needle/kappa_max': 2 * 10**9,
                                    '/needle/command': 2 * 10**9}
    times = [0]
    for _ in range(3):
        times.append(plan.next_ns(times[-1]))
    assert times == [0, 10_000_000, 2 * 10**9, 4 * 10**9]
    # After a stall, fine steps (a node's fallback timer fires at its time).
    assert plan.next_ns(4 * 10**9, fine=True) == 4 * 10**9 + 10_000_000
    assert plan.next_ns(4 * 10**9 + 10_000_000) == 6 * 10**9
    # A paced run steps at the finest gate period throughout.
    paced = run_plan.timer_plan(scene, params, None, orch.NODE_SPECS, coarse=False)
    assert paced.step_ns == 10_000_000 and paced.next_ns(0) == paced.next_ns(-1) + 10_000_000
    # The command line's --delta wins, and the step divides it.
    plan = run_plan.timer_plan(scene, {}, 0.5, orch.NODE_SPECS)
    assert (plan.delta_s, plan.step_ns, plan.first_step_ns) == (0.5, 500_000_000, 20_000_000)
    assert plan.gate_periods_ns['/sim/tip_pose'] == 40_000_000  # default: the tracking period
    assert run_plan.timer_plan(scene, {}, 0.5, orch.NODE_SPECS, coarse=False).step_ns == 20_000_000


def test_node_parameters_wildcards_then_node_blocks():
    params = {'/**': {'ros__parameters': {'a': 1, 'b': 1}},
              '/**/replanner': {'ros__parameters': {'b': 2}},
              'replanner': {'ros__parameters': {'c': 3}},
              '/**/tracker': {'ros__parameters': {'a': 9}}}
    assert run_plan.node_parameters(params, 'replanner') == {'a': 1, 'b': 2, 'c': 3}
    assert run_plan.node_parameters(params, 'insertion_device') == {'a': 1, 'b': 1}


def test_domain_id_is_private_and_never_the_callers():
    for pid in range(1000, 1400):
        domain = orch.choose_domain_id(pid, caller='0')
        assert 1 <= domain <= 99
        assert orch.choose_domain_id(pid, caller=str(domain)) != domain


def test_child_environment():
    env = orch.child_environment(42, base={'PATH': '/bin'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == '42'
    assert env['AMENT_PREFIX_PATH'] == sys.prefix
    assert env['PATH'] == '/bin'
    env = orch.child_environment(7, 'SUBNET', base={'AMENT_PREFIX_PATH': '/opt/ros/jazzy'})
    assert env['AMENT_PREFIX_PATH'] == '/opt/ros/jazzy'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'


def test_node_command_params_file_first_then_run_values():
    spec = orch.NODE_SPECS[3]
    argv = orch.node_command(spec, {'use_sim_time': True, 'seed': 3, 'delta': 1.0,
                                    'scene_file': '/s.yaml'}, '/p.yaml')
    assert argv[:3] == [sys.executable, '-m', 'needle_steering.ros.replanner_node']
    ros = argv[argv.index('--ros-args'):]
    assert ros[:5] == ['--ros-args', '-r', '__node:=replanner', '--params-file', '/p.yaml']
    assert ros[5:] == ['-p', 'use_sim_time:=true', '-p', 'seed:=3', '-p', 'delta:=1.0',
                       '-p', 'scene_file:=/s.yaml']
    script = orch.node_specs({'replanner': str(STANDIN)})[3]
    assert orch.node_command(script, {}, '/p.yaml')[:2] == [sys.executable, str(STANDIN)]


def test_describe_exit():
    assert orch.describe_exit(3) == 'exit code 3'
    assert orch.describe_exit(-9) == 'killed by SIGKILL'


# --- Bad input: exit 2, one line, nothing written ---------------------------------------------

def exit_code(argv: list[str]) -> int:
    """Return the exit code of the command line (argparse exits by SystemExit)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize('extra, expected', [
    (['--speed', '0'], '--speed'),
    (['--speed', 'fast'], '--speed'),
    (['--timeout', '-1'], '--timeout'),
    (['--delta', 'nan'], '--delta'),
    (['--seed', '-2'], '--seed'),
    (['--domain-id', '300'], '--domain-id'),
    (['--node', 'planner=x.py'], 'planner'),
    (['--node', 'replanner'], '--node'),
    (['--free-run'], '--free-run'),
    (['--params', 'missing.yaml'], 'missing.yaml'),
    (['--strategy', 'greedy'], '--strategy'),
])
def test_bad_options_exit_2(extra, expected, tmp_path, tmp_path_factory, capsys, monkeypatch):
    params = tmp_path_factory.mktemp('params') / 'params.yaml'
    params.write_text('/**:\n  ros__parameters: {delta: 1.0}\n')
    monkeypatch.chdir(tmp_path)
    bag = tmp_path / 'bag'
    argv = ['run', str(SCENE), '--record', str(bag), '--params', str(params)] + extra
    assert exit_code(argv) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'Traceback' not in err and expected in err
    assert list(tmp_path.iterdir()) == []


def test_bad_scene_and_bag_dir_exit_2(tmp_path, capsys):
    bag = tmp_path / 'bag'
    cases = [[str(BAD_SCENE)], [str(tmp_path / 'nope.yaml')]]
    for scene in cases:
        assert main(['run'] + scene + ['--record', str(bag)]) == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and 'Traceback' not in err
    assert not bag.exists()
    bag.mkdir()
    (bag / 'keep.txt').write_text('x')
    assert main(['run', str(SCENE), '--record', str(bag)]) == 2
    assert 'not empty' in capsys.readouterr().err
    assert [p.name for p in bag.iterdir()] == ['keep.txt']
    (tmp_path / 'file').write_text('x')
    assert main(['run', str(SCENE), '--record', str(tmp_path / 'file')]) == 2
    assert 'not a directory' in capsys.readouterr().err
    params = tmp_path / 'params.yaml'
    params.write_text('- a list\n')
    assert main(['run', str(SCENE), '--params', str(params)]) == 2
    assert 'ros__parameters' in capsys.readouterr().err


# --- Runs with stand-in nodes ----------------------------------------------------------------

def standin_args(params: dict | None, tmp_path: Path) -> list[str]:
    """Return the options that replace every node by the stand-in, with its parameters."""
    blocks = {'/**': {'ros__parameters': {'delta': 1.0}}}
    for node, values in (params or {}).items():
        blocks[f'/**/{node}'] = {'ros__parameters': values}
    path = tmp_path / 'standin.yaml'
    path.write_text(yaml.safe_dump(blocks))
    args = ['--params', str(path)]
    for name in orch.NODE_NAMES:
        args += ['--node', f'{name}={STANDIN}']
    return args


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    """Run `needle-steering run` in a process of its own (as users do)."""
    return subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'run'] + args,
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT)


def node_env(log_dir: Path) -> dict[str, dict[str, str]]:
    """Return the environment each stand-in printed on its first line."""
    out = {}
    for name in orch.NODE_NAMES:
        line = (log_dir / f'{name}.log').read_text().splitlines()[0]
        assert line.startswith('env ')
        out[name] = dict(item.split('=', 1) for item in line[4:].split())
    return out


def assert_all_exited(log_dir: Path):
    for entry in json.loads((log_dir / 'processes.json').read_text()):
        with pytest.raises(ProcessLookupError):
            os.kill(entry['pid'], 0)


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_lockstep_run_with_standins(tmp_path):
    from needle_steering.bagio import read_bag

    bag = tmp_path / 'bag'
    result = run_cli([str(SCENE), '--record', str(bag)] + standin_args(None, tmp_path))
    assert result.returncode == 0, result.stderr
    assert 'procedure done' in result.stderr
    assert 'targets reached 2/2' in result.stdout  # the report of the recorded bag
    contents = read_bag(bag)
    assert not contents.recovered
    events = [json.loads(m.message.data) for m in contents.topic('/needle/events')]
    assert [e['event'] for e in events] == ['procedure_started', 'target_reached',
                                            'target_reached', 'procedure_done']
    done = events[-1]['stamp']
    assert done == pytest.approx(3.0)  # the stand-in's fourth tick, exactly on time
    # Lockstep: every tick of every gated timer came, on time, and was recorded.
    stamps = [m.message.header.stamp.sec + m.message.header.stamp.nanosec * 1e-9
              for m in contents.topic('/needle/tip_pose')]
    clock = contents.topic('/clock')
    end = clock[-1].message.clock.sec + clock[-1].message.clock.nanosec * 1e-9
    assert end == pytest.approx(done)  # stopped at the step of procedure_done
    # A first step of one tracker period (time 0 is no jump), then one interval per step:
    # each node handles every tick it stepped over.
    times = [m.message.clock.sec + m.message.clock.nanosec * 1e-9 for m in clock]
    assert times == pytest.approx([0.0, 0.04] + [float(k) for k in range(1, round(end) + 1)])
    assert len(stamps) == round(25 * end) + 1  # from t = 0
    assert stamps == pytest.approx([0.04 * k for k in range(len(stamps))], abs=1e-9)
    assert len(contents.topic('/sim/tip_pose')) == round(25 * end) + 1  # the tracking period
    # Log times are the simulated time each message arrived at.
    commands = contents.topic('/needle/command')
    # (tick 0 is caught up at the first step, 40 ms)
    assert [m.log_time_ns for m in commands][:4] == [40_000_000] + [k * 10**9 for k in (1, 2, 3)]
    assert [m.message.header.stamp.sec for m in commands][:4] == [1, 2, 3, 4]  # one ahead
    env = node_env(bag / 'logs')
    domains = {e['ROS_DOMAIN_ID'] for e in env.values()}
    assert len(domains) == 1 and domains != {os.environ['ROS_DOMAIN_ID']}
    assert f'ROS_DOMAIN_ID={domains.pop()} (LOCALHOST)' in result.stderr
    assert {e['ROS_AUTOMATIC_DISCOVERY_RANGE'] for e in env.values()} == {'LOCALHOST'}
    assert all(e['AMENT_PREFIX_PATH'] for e in env.values())
    graph = json.loads((bag / 'logs' / 'graph.json').read_text())
    assert '/needle/command' in graph['connected']['insertion_device']['subscribes']
    assert_all_exited(bag / 'logs')


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_explicit_domain_and_no_record(tmp_path):
    domain = 1 + (os.getpid() + 50) % 99
    result = run_cli([str(SCENE), '--domain-id', str(domain), '--speed', '20']
                     + standin_args(None, tmp_path))
    assert result.returncode == 0, result.stderr
    assert f'ROS_DOMAIN_ID={domain} (LOCALHOST)' in result.stderr
    assert 'speed 20x' in result.stderr
    assert 'targets reached 2/2' in result.stdout


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_graph_wait_names_what_is_missing(tmp_path):
    bag = tmp_path / 'bag'
    params = {'curvature_estimator': {'skip_endpoint': '/needle/kappa_max'}}
    result = run_cli([str(SCENE), '--record', str(bag), '--startup-timeout', '12']
                     + standin_args(params, tmp_path))
    assert result.returncode == 1
    assert 'the graph did not connect within 12 s' in result.stderr
    assert 'curvature_estimator does not publish /needle/kappa_max' in result.stderr
    assert 'nobody publishes /needle/kappa_max (replanner subscribes to it)' in result.stderr
    assert (bag / 'metadata.yaml').exists()  # the (empty) bag is closed
    assert_all_exited(bag / 'logs')


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_a_device_stuck_before_its_configure_answers_is_restarted(tmp_path, monkeypatch):
    """The real run goes on with a new device process; the stuck one's stacks are logged."""
    marker = tmp_path / 'hung'
    monkeypatch.setenv('NEEDLE_HANG_ONCE', str(marker))
    bag = tmp_path / 'bag'
    result = run_cli([str(SCENE), '--seed', '1', '--record', str(bag), '--node',
                      f'insertion_device={Path(__file__).resolve().parent / "hung_device.py"}'])
    assert marker.exists()
    assert result.returncode == 0, result.stderr
    assert 'targets reached 2/2' in result.stdout
    assert 'WARN insertion_device: insertion_device: lifecycle transition 1 failed' in \
        result.stderr and 'restarted' in result.stderr
    logs = bag / 'logs'
    assert 'on_configure' in (logs / 'insertion_device.log').read_text()  # where it was stuck
    assert (logs / 'insertion_device.restart1.log').exists()
    pids = {p['name']: p['pid'] for p in json.loads((logs / 'processes.json').read_text())}
    assert set(pids) == set(orch.NODE_NAMES)


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_a_slow_configure_is_waited_for(tmp_path, monkeypatch):
    """11 s: longer than two questions of the state (5 s each), shorter than the 15 s limit."""
    monkeypatch.setenv('NEEDLE_SLOW_CONFIGURE_S', '11')
    bag = tmp_path / 'bag'
    result = run_cli([str(SCENE), '--seed', '1', '--record', str(bag), '--node',
                      f'insertion_device={Path(__file__).resolve().parent / "slow_device.py"}'])
    assert result.returncode == 0, result.stderr
    assert 'targets reached 2/2' in result.stdout
    assert 'WARN' not in result.stderr and 'restart' not in result.stderr
    assert not (bag / 'logs' / 'insertion_device.restart1.log').exists()


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_node_death_stops_the_run_and_keeps_the_bag(tmp_path):
    from needle_steering.bagio import read_bag

    bag = tmp_path / 'bag'
    params = {'replanner': {'die_at': 2.5}}  # SIGKILL itself (kill -9) mid-run
    result = run_cli([str(SCENE), '--record', str(bag)] + standin_args(params, tmp_path))
    assert result.returncode == 1
    assert 'node replanner died (killed by SIGKILL)' in result.stderr
    assert 'Traceback' not in result.stderr
    contents = read_bag(bag)
    assert not contents.recovered  # closed properly: metadata.yaml and summary
    tips = contents.topic('/sim/tip_pose')
    assert 2.4 <= tips[-1].message.header.stamp.sec + tips[-1].message.header.stamp.nanosec * 1e-9
    events = [json.loads(m.message.data) for m in contents.topic('/needle/events')]
    assert [e['event'] for e in events] == ['procedure_started', 'target_reached',
                                            'target_reached', 'node_died']  # 0, 1, 2, 2.5 s
    assert events[-1]['node'] == 'replanner' and events[-1]['restart'] is None  # respawn.py
    assert_all_exited(bag / 'logs')


@pytest.mark.ros
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_deadline_misses_and_silent_node_are_reported(tmp_path):
    from needle_steering.bagio import read_bag

    bag = tmp_path / 'bag'
    params = {'replanner': {'deadline_misses': 3},
              'ultrasound_tracker': {'silent_from': 1.0, 'silent_to': 2.0}}
    result = run_cli([str(SCENE), '--record', str(bag), '--stall-timeout', '0.5']
                     + standin_args(params, tmp_path))
    assert result.returncode == 0, result.stderr
    assert 'the replanner missed 3 replanning deadline(s)' in result.stderr
    assert 'replanning deadlines missed: 3' in result.stdout
    assert 'warning: /needle/tracker_status fell silent 1 time(s)' in result.stderr
    stamps = [m.message.header.stamp.sec + m.message.header.stamp.nanosec * 1e-9
              for m in read_bag(bag).topic('/needle/tip_pose')]
    # 25 Hz from 0 to 3 s, less the silent second (stopped within a step of the end)
    assert 76 - 25 <= len(stamps) <= 76 - 25 + 1


def test_cpu_seconds_and_process_age_from_proc():
    """Both read /proc/PID/stat at proc(5)'s field numbers (utime, stime; starttime)."""
    import time
    from needle_steering.processes import cpu_seconds, process_age_s
    sum(i * i for i in range(200_000))  # some CPU time of its own
    assert 0.0 < cpu_seconds(os.getpid()) <= time.process_time() + 0.02
    uptime_s = float(open('/proc/uptime').read().split()[0])
    assert 0.0 < process_age_s() < uptime_s  # the test process has run a while
    assert cpu_seconds(2**22 + 12345) is None  # no such process
