"""
`needle-steering report BAG_DIR`: what happened in a recorded closed-loop run (docs/topics.md).

Reads the bag with bagio (rosbags; a bag whose recorder died is recovered chunk by chunk,
and the loss is stated), takes the truth from `/sim/tip_pose` and `/sim/targets`, the events
from `/needle/events`, and computes the report of core.report. Optional topics fill in the
rest: `/sim/scene` (std_msgs/String, the scene YAML; target names and obstacles, so the
clearance) and `/diagnostics` statuses named 'replanner' with a key 'replan_latency_s' (one
per replanning). Without them, `--scene` names the scene file; else targets are named by
their index and clearance and latencies are null. Deaths and restarts of node processes
(`node_died`, `node_restarted` events, respawn.py) are listed as `node_events`. The strategy
and seed come from the `procedure_started` event's fields. Times are message header stamps
(the nodes' clock, simulated time under `/clock`), the time base of the events. No ROS client
library is needed: the message objects are rosbags', read by field name.
"""

from __future__ import annotations

import argparse

from .bag_run import (BagRun, extract_run, open_bag, report_from_bag,  # noqa: F401
                      SCENE_TOPIC)
from .bagio import BagContents
from .cmdline import check_output
from .core.plan import write_json_atomic
from .core.report import cut_length, format_report, nearest_indices
from .core.scene_yaml import load_scene


def _loss_line(contents: BagContents) -> str:
    loss = contents.loss
    return (f'bag {contents.path} was not closed by its recorder: recovered '
            f'{loss.messages_recovered} messages in {loss.chunks_recovered} chunks; '
            f'{loss.bytes_lost} of {loss.bytes_total} bytes unreadable'
            + (f' ({loss.error})' if loss.error else ''))


def plot_bag_run(path: str, run: BagRun, report: dict) -> None:
    """Draw the executed path, the targets and the retraction states of a bag's run."""
    from .run_figure import plot_run

    names = [t['name'] for t in report['targets']]
    final = run.target_positions[-1].copy()
    for k, target in enumerate(report['targets']):
        if target['reached']:
            final[k] = run.target_positions[nearest_indices(run.target_stamps,
                                                            target['reach_time_s']), k]
    reached = sorted((t['reach_time_s'], t['name']) for t in report['targets'] if t['reached'])
    errors = [t['error_m'] for t in report['targets'] if t['reached']]
    title = (f'{report["scene"] or "unknown scene"}, {report["strategy"] or "?"}, '
             f'seed {report["seed"] if report["seed"] is not None else "?"} (recorded)\n'
             f'{len(reached)}/{len(names)} reached, insertion '
             f'{report["insertion_length_m"] * 100:.1f} cm'
             + (f', error {min(errors) * 1e3:.2f}-{max(errors) * 1e3:.2f} mm' if errors else ''))
    plot_run(path, path_points=run.tip_positions, initial_targets=run.target_positions[0],
             final_targets=final, target_names=names, reach_order=[n for _, n in reached],
             retraction_states=cut_length(run.tip_positions)[1], title=title, scene=run.scene)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering report` to `parser`."""
    parser.add_argument('bag', metavar='BAG_DIR', help='rosbag2 bag directory (MCAP storage)')
    parser.add_argument('--json', metavar='FILE', help='write the report (docs/topics.md) as JSON')
    parser.add_argument('--plot', metavar='FILE.png', help='draw the executed path and targets')
    parser.add_argument('--scene', metavar='SCENE.yaml',
                        help=f'the run\'s scene, for a bag without {SCENE_TOPIC}')


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering report`; print the summary; return the exit code."""
    check_output(args.json, '--json')
    check_output(args.plot, '--plot')
    scene = load_scene(args.scene) if args.scene else None
    contents = open_bag(args.bag)
    if contents.recovered:
        print(_loss_line(contents), flush=True)
    bag_run = extract_run(contents, scene)
    for note in bag_run.notes:
        print(f'note: {note}')
    report = report_from_bag(bag_run)
    print(format_report(report))
    if args.json:
        write_json_atomic(args.json, report)
        print(f'report written to {args.json}')
    if args.plot:
        plot_bag_run(args.plot, bag_run, report)
        print(f'figure written to {args.plot}')
    return 0
