"""
`needle-steering run`: the command line of the closed loop as ROS 2 node processes.

Its options, the input checks (one line and exit 2 before anything is written), the run
(orchestrator.ClosedLoopRun) and what it prints: the run's outcome, its warnings and the
report of what it recorded (docs/cli.md).
"""

from __future__ import annotations

import argparse
import contextlib
import math
from pathlib import Path
import shutil
import signal
import sys
import tempfile
import threading

from .cmdline import BadInput, check_output, int_arg, positive_float, resolve_scene, speed_arg
from .orchestrator import (ClosedLoopRun, DEFAULT_TIMEOUT_S, GATE_TIMEOUT_S, node_specs,
                           RunConfig, RunOutcome, SCHEDULING, STARTUP_TIMEOUT_S)
from .processes import describe_exit, start_server
from .respawn import DEFAULT_MAX_RESTARTS, REJOIN_RETRY_S
from .rosenv import add_network_arguments, choose_domain_id
from .ros.graph import TRACKER_STATUS
from .run_plan import default_params_file, load_params_file


def _node_arg(text: str) -> tuple[str, str]:
    name, sep, target = text.partition('=')
    if not sep or not name or not target:
        raise argparse.ArgumentTypeError(f'expected NAME=MODULE_OR_SCRIPT, got {text!r}')
    return name, target


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering run` to `parser`."""
    parser.add_argument('scene', help='scene YAML file (docs/scene.md) or packaged name')
    parser.add_argument('--strategy', choices=['multi', 'sequential'], default='multi',
                        help='multi-target tree (MT-RRT) or one insertion per target')
    parser.add_argument('--seed', type=int_arg(0), default=0,
                        help='random seed of every node (same seed, same run)')
    parser.add_argument('--record', metavar='BAG_DIR',
                        help='keep the rosbag2 MCAP bag (and node logs) in BAG_DIR, which must '
                        'not exist or be empty (default: a temporary bag for the report)')
    parser.add_argument('--speed', type=speed_arg, default=None, metavar='X',
                        help='at most X simulated seconds per wall second (1: real time; '
                        'default "max": as fast as every node keeps up, exact)')
    parser.add_argument('--delta', type=positive_float, metavar='S',
                        help='replanning interval Delta [s] (default: the parameters file)')
    parser.add_argument('--timeout', type=positive_float, default=DEFAULT_TIMEOUT_S,
                        metavar='S', help='stop after S simulated seconds without '
                        f'procedure_done (default: {DEFAULT_TIMEOUT_S:g})')
    parser.add_argument('--params', metavar='FILE',
                        help='ROS 2 parameters file of the nodes (default: '
                        'config/needle_steering.yaml)')
    parser.add_argument('--free-run', action='store_true',
                        help='advance the clock at --speed without waiting for the nodes '
                        '(then a slow replanner misses deadlines; the run says so)')
    parser.add_argument('--startup-timeout', type=positive_float, default=STARTUP_TIMEOUT_S,
                        metavar='S', help='wall seconds for the node graph to connect '
                        f'(default: {STARTUP_TIMEOUT_S:g})')
    parser.add_argument('--stall-timeout', type=positive_float, default=GATE_TIMEOUT_S,
                        metavar='S', help='wall seconds a silent node may hold the clock before '
                        f'it goes on without it (default: {GATE_TIMEOUT_S:g})')
    parser.add_argument('--world', metavar='PRESET',
                        help='world preset overriding the scene\'s: ideal, clinical or hard '
                        '(docs/world.md; given to the device and tracker nodes only)')
    parser.add_argument('--respawn', type=int_arg(0, 100), default=DEFAULT_MAX_RESTARTS,
                        metavar='N', help='restart a dead ultrasound_tracker or '
                        'curvature_estimator process at most N times each, the clock holding '
                        'meanwhile (default: %(default)s; 0: any death stops the run)')
    parser.add_argument('--rejoin-retry', type=positive_float, default=REJOIN_RETRY_S,
                        metavar='S', help='wall seconds a restarted node has to rejoin the '
                        'graph before it is killed and restarted again, while --respawn '
                        'allows (lockstep; default: %(default)g)')
    parser.add_argument('--foxglove', type=int_arg(0, 65535), nargs='?', const=8765,
                        metavar='PORT', help='serve the run live to the Foxglove app over a '
                        'WebSocket on PORT (default 8765; 0: any free port), the topics and '
                        'types of the bag (needs foxglove-sdk: the live extra)')
    parser.add_argument('--foxglove-host', default='127.0.0.1', metavar='ADDR',
                        help='address the live view listens on (default: 127.0.0.1, this '
                        'machine only; 0.0.0.0: every interface)')
    parser.add_argument('--node', type=_node_arg, action='append', default=[],
                        metavar='NAME=MODULE', help='run node NAME from another python module '
                        'or script (e.g. a modified node under test); repeatable')
    parser.add_argument('--spawn', action='store_true',
                        help='start each node in a fresh interpreter, as a launch file does '
                        '(default: fork each from one process that has imported the nodes\' '
                        'modules, a faster start-up; processes.py)')
    parser.add_argument('--scheduling', choices=SCHEDULING, default='auto',
                        help='Linux scheduling policy of the node processes: batch (SCHED_BATCH: '
                        'a woken node does not preempt a running one, the faster lockstep), '
                        'normal, or auto (default: batch in lockstep at full speed, normal '
                        'with --speed or --free-run)')
    add_network_arguments(parser)


def _check_bag_dir(path: str | None, what: str = '--record') -> None:
    """Refuse a bag directory that exists and is not empty, or cannot be created."""
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise BadInput(f'{what} {path}: exists and is not a directory')
    if p.is_dir() and any(p.iterdir()):
        raise BadInput(f'{what} {path}: exists and is not empty')
    check_output(str(p / 'metadata.yaml'), what)


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering run`: the closed loop as ROS 2 nodes; print the report."""
    if not args.spawn:
        start_server()  # it imports the nodes' modules while this process checks the input
    from .core.scene_yaml import load_scene
    scene_file = resolve_scene(args.scene)
    load_scene(scene_file, args.world)  # SceneError: exit 2 before anything is written
    _check_bag_dir(args.record)
    if args.free_run and args.speed is None:
        raise BadInput('--free-run needs a --speed')
    specs = node_specs(dict(args.node))
    if args.foxglove is not None:
        from .live import check_available
        check_available()  # exit 2 before anything starts
    params_file = Path(args.params) if args.params else default_params_file()
    load_params_file(params_file)
    domain = args.domain_id if args.domain_id is not None else choose_domain_id()

    keep = args.record is not None
    work = Path(tempfile.mkdtemp(prefix='needle-steering-run-')) if not keep else None
    bag = Path(args.record) if keep else work / 'bag'
    if keep and bag.is_dir():
        bag.rmdir()  # empty (checked): the recorder creates it
    config = RunConfig(
        scene_file=Path(scene_file), bag_path=bag, log_dir=bag / 'logs',
        strategy=args.strategy, seed=args.seed, speed=args.speed, delta_s=args.delta,
        timeout_s=args.timeout, params_file=params_file, domain_id=domain,
        discovery_range=args.discovery_range, static_peers=args.static_peers,
        namespace=args.namespace, specs=tuple(specs), gated=not args.free_run,
        startup_timeout_s=args.startup_timeout, stall_timeout_s=args.stall_timeout,
        world=args.world, max_restarts=args.respawn, rejoin_retry_s=args.rejoin_retry,
        foxglove_port=args.foxglove,
        foxglove_host=args.foxglove_host, spawn=args.spawn, scheduling=args.scheduling)
    closed_loop = ClosedLoopRun(config, progress=sys.stderr)
    where = '' if args.namespace == '/' else f' under {args.namespace}'
    print(f'scene {closed_loop.scene.name}: {len(specs)} nodes{where} on ROS_DOMAIN_ID={domain} '
          f'({args.discovery_range}'
          f'{f"; static peers {args.static_peers}" if args.static_peers else ""}), '
          f'clock step {closed_loop.plan.step_ns / 1e6:g} ms, '
          f'speed {"max" if args.speed is None else f"{args.speed:g}x"}'
          f'{"" if config.gated else " (free run)"}', file=sys.stderr, flush=True)
    with _sigterm_interrupts():
        outcome = closed_loop.execute()
    code = _print_outcome(outcome, closed_loop, config)
    if work is not None:
        if code == 0:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f'needle-steering run: bag and node logs kept in {work}', file=sys.stderr)
    return code


@contextlib.contextmanager
def _sigterm_interrupts():
    """Turn SIGTERM into KeyboardInterrupt, so a terminated run still stops its nodes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _print_outcome(outcome: RunOutcome, closed_loop: ClosedLoopRun, config: RunConfig) -> int:
    err = sys.stderr
    tracker = outcome.message_counts.get('/needle/tip_pose', 0)
    # Samples at 0, 1 / rate, ... up to the last clock step.
    expected = math.floor(outcome.sim_time_s * closed_loop.scene.tracking.rate_hz + 1e-9) + 1
    # With dropouts and latency (docs/world.md) fewer samples go out than ticks: the
    # tracker's status, one per tick, says whether it kept up.
    ticks = outcome.message_counts.get(TRACKER_STATUS)
    truth = closed_loop.scene.world.tracker
    lossy = truth.dropout_rate > 0.0 or truth.latency_s > 0.0
    kept_up = tracker if ticks is None or not lossy else ticks
    if outcome.startup_s is not None:
        since = ('' if outcome.command_s is None or math.isnan(outcome.command_s)
                 else f'{outcome.command_s + outcome.startup_s:.2f} s after the command started; ')
        print(f'first clock step after {outcome.startup_s:.2f} s wall ({since}processes, '
              'discovery, every endpoint matched)', file=err)
    print(f'{outcome.message}: {outcome.sim_time_s:.2f} s simulated in '
          f'{outcome.wall_time_s:.2f} s wall ({outcome.speed:.1f}x); tracker messages '
          f'{tracker} of {expected}'
          f'{f" ({ticks} ticks; the world drops and delays samples)" if lossy else ""}',
          file=err)
    if outcome.status in ('done', 'timeout') and kept_up < expected:
        tracker = kept_up
        print(f'warning: {expected - tracker} of {expected} tracker samples were not recorded '
              '(the nodes did not keep up)', file=err)
    for record in outcome.restarts:
        if record.restart is None:
            continue
        down = record.down_wall_s
        print(f'warning: node {record.node} died at {record.stamp_s:.2f} s simulated '
              f'({record.exit}); restarted ({record.restart} of {config.max_restarts})'
              + (f', back after {down:.2f} s wall' if down is not None else ', never rejoined'),
              file=err)
    for topic, count in outcome.gate_stalls.items():
        print(f'warning: {topic} fell silent {count} time(s) for {config.stall_timeout_s:g} s; '
              'the clock went on without it', file=err)
    for name, code in outcome.exit_codes.items():
        if code == 0 or name == outcome.dead_node:
            continue
        # A clean stop on SIGINT exits 0; a node that needed SIGTERM or SIGKILL is reported.
        how = 'still running' if code is None else describe_exit(code)
        print(f'warning: node {name} did not stop cleanly ({how})', file=err)
    misses = sum(outcome.deadline_misses.values())
    if misses:
        print(f'warning: the replanner missed {misses} replanning deadline(s) at this speed '
              '(/diagnostics); the run is not exact, try a lower --speed', file=err)
    if outcome.status in ('node_died', 'not_connected', 'interrupted', 'timeout'):
        print(f'needle-steering run: {outcome.message}', file=err)
        if outcome.dead_node:
            process = next(p for p in closed_loop.processes if p.name == outcome.dead_node)
            tail = process.log_tail()
            if tail:
                print(f'last output of {process.name} ({process.log_path}):\n{tail}', file=err)
    if config.bag_path.joinpath('metadata.yaml').exists():
        _print_report(config.bag_path, config.scene_file, outcome.recorded)
    if outcome.status == 'done':
        return 0
    return 1


def _print_report(bag: Path, scene_file: Path, recorded=None) -> None:
    """
    Print the report of the recorded bag (report_cli), or why there is none.

    :param recorded: returns the report's topics as the recorder wrote them (bagio.BagWriter
        .kept): the messages `report BAG` reads, without reading the bag back (1.7 s of the
        2.2 s the report took, BENCHMARKS.md, issue 11); None: read the bag
    """
    from .core.report import format_report
    from .core.scene_yaml import load_scene
    from .bagio import without_namespace
    from .bag_run import extract_run, open_bag, REPORT_TOPICS, report_from_bag
    try:
        # Only what the report reads: decoding the whole bag took most of the time from
        # procedure_done to the exit (BENCHMARKS.md, issue 11).
        contents = (without_namespace(recorded()) if recorded is not None
                    else open_bag(bag, REPORT_TOPICS, light=True))
        report = report_from_bag(extract_run(contents, load_scene(scene_file)))
    except (BadInput, OSError, ValueError) as exc:
        print(f'no report: {exc}')
        return
    print(format_report(report))  # with the deadlines missed, from the bag's /diagnostics
