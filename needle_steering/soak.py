"""
The soak section of `needle-steering bench --suite soak`: one scene run again and again.

Each run is `needle-steering run SCENE --seed S --record BAG` in a process of its own, as a
user starts it, one after the other. A run passes when it exits 0, the clock never waited out
a silent node (no "fell silent" line: no stall), every tracker sample was recorded ("tracker
messages N of N") and its report (from the bag, report_cli) is the first run's. Reports are
compared on what the simulated run fixes: targets (reached, reach time, error within
REPORT_TOLERANCE_M), insertion length, obstacle clearance and duration; the replanning
latencies and deadline misses are wall-clock measures of the machine, not of the run.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_SCENE = 'biopsy-3d-7-moving'
DEFAULT_RUNS = 20
REPORT_TOLERANCE_M = 1e-9
RUN_TIMEOUT_S = 1800.0  # wall [s] for one run on a loaded machine
DEVICE = 'insertion_device'
DEVICE_KEYS = ('commands_received', 'commands_executed', 'commands_late', 'commands_refused',
               'commands_rejected')
_TRACKER = re.compile(r'tracker messages (\d+) of (\d+)')
_WALL = re.compile(r'simulated in ([0-9.]+) s wall')


def comparable(report: dict) -> dict:
    """Return the part of a report that the simulated run fixes (no wall-clock measures)."""
    return {key: report.get(key) for key in ('scene', 'strategy', 'seed', 'targets',
                                             'insertion_length_m', 'min_obstacle_clearance_m',
                                             'duration_s', 'node_events')}


def same_report(a: dict, b: dict, tolerance_m: float = REPORT_TOLERANCE_M) -> bool:
    """Whether two comparable reports agree (errors and lengths within `tolerance_m`)."""
    def close(x, y) -> bool:
        if isinstance(x, float) and isinstance(y, float):
            return abs(x - y) <= tolerance_m
        if isinstance(x, dict) and isinstance(y, dict):
            return x.keys() == y.keys() and all(close(x[k], y[k]) for k in x)
        if isinstance(x, list) and isinstance(y, list):
            return len(x) == len(y) and all(close(p, q) for p, q in zip(x, y))
        return x == y
    return close(comparable(a), comparable(b))


def one_run(scene: str, seed: int, bag: Path, timeout_s: float = RUN_TIMEOUT_S,
            options: tuple[str, ...] = ()) -> dict:
    """Run `needle-steering run` once; return its exit code, wall times, counts and report."""
    t0 = time.monotonic()
    result = subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'run', scene,
                             '--seed', str(seed), '--record', str(bag), *options],
                            capture_output=True, text=True, timeout=timeout_s)
    wall = time.monotonic() - t0
    counts = _TRACKER.search(result.stderr)
    loop = _WALL.search(result.stderr)
    run = {'exit': result.returncode, 'wall_s': wall,
           'loop_wall_s': float(loop.group(1)) if loop else None,
           'tracker_messages': int(counts.group(1)) if counts else None,
           'tracker_expected': int(counts.group(2)) if counts else None,
           'stalls': result.stderr.count('fell silent'),
           'warnings': [line for line in result.stderr.splitlines()
                        if line.startswith('warning:')],
           'report': None}
    if (bag / 'metadata.yaml').exists():
        from .bagio import read_bag
        from .core.scene_yaml import load_scene
        from .bag_run import extract_run, REPORT_TOPICS, report_from_bag
        from .simulate import resolve_scene
        contents = read_bag(bag, REPORT_TOPICS)
        run['report'] = report_from_bag(extract_run(contents, load_scene(resolve_scene(scene))))
        run['device'] = device_counts(contents)
    if (run['exit'] != 0 or run['stalls']) and bag.exists():
        # Rare events (a stall in some 60 runs, BENCHMARKS.md): keep what shows their cause.
        kept = Path(tempfile.mkdtemp(prefix='needle-steering-kept-')) / bag.name
        shutil.copytree(bag, kept)
        (kept / 'run.stderr').write_text(result.stderr)
        run['kept'] = str(kept)
    return run


def device_counts(contents) -> dict[str, int]:
    """
    Return the insertion device's command counts of a bag (its last /diagnostics values).

    A command the device refused as late (it came after its interval began) makes a run go
    another way without any stall: the soak states them.
    """
    counts: dict[str, int] = {}
    for message in contents.topic('/diagnostics'):
        for status in message.message.status:
            if status.name != DEVICE:
                continue
            for item in status.values:
                if item.key in DEVICE_KEYS and item.value.isdigit():
                    counts[item.key] = max(counts.get(item.key, 0), int(item.value))
    return counts


def soak(scene: str = DEFAULT_SCENE, runs: int = DEFAULT_RUNS, seed: int = 0,
         progress=None, options: tuple[str, ...] = ()) -> dict:
    """
    Run `scene` `runs` times in a row; return every run and whether each passed.

    :param progress: a text stream for one line per run, or None
    :param options: more options of every `needle-steering run`
    """
    out = []
    with tempfile.TemporaryDirectory(prefix='needle-steering-soak-') as work:
        for k in range(runs):
            run = one_run(scene, seed, Path(work) / f'bag{k}', options=tuple(options))
            first = out[0]['report'] if out else run['report']
            run['same_report'] = (run['report'] is not None and first is not None
                                  and same_report(run['report'], first))
            run['passed'] = (run['exit'] == 0 and run['stalls'] == 0
                             and run['tracker_messages'] is not None
                             and run['tracker_messages'] == run['tracker_expected']
                             and run['same_report'])
            out.append(run)
            if progress is not None:
                print(f'soak: run {k + 1}/{runs}: exit {run["exit"]}, {run["wall_s"]:.1f} s '
                      f'wall, tracker {run["tracker_messages"]} of {run["tracker_expected"]}, '
                      f'stalls {run["stalls"]}, same report {run["same_report"]}, '
                      f'device {run.get("device")}'
                      + (f'; bag and stderr kept in {run["kept"]}' if 'kept' in run else ''),
                      file=progress, flush=True)
    walls = [r['wall_s'] for r in out]
    first = out[0]['report'] if out else None
    return {'scene': scene, 'seed': seed, 'options': list(options), 'runs': out,
            'passed': sum(r['passed'] for r in out),
            'wall_s_min': min(walls, default=None), 'wall_s_max': max(walls, default=None),
            'wall_s_mean': sum(walls) / len(walls) if walls else None,
            'report': comparable(first) if first else None}


def section(runner, config) -> dict:
    """Run the soak as a bench section: BenchConfig.soak_runs runs of soak_scene."""
    return soak(config.soak_scene, config.soak_runs, config.seed, progress=sys.stderr)


def markdown(s: dict) -> list[str]:
    """Return the soak section as Markdown."""
    lines = [f'### Soak: {len(s["runs"])} consecutive `run`s of {s["scene"]}, seed {s["seed"]}',
             '', f'{s["passed"]} of {len(s["runs"])} passed (exit 0, no stall, every tracker '
             'sample recorded, the first run\'s report). Wall per run: '
             f'{s["wall_s_min"]:.1f} - {s["wall_s_max"]:.1f} s (mean {s["wall_s_mean"]:.1f}).',
             '', '| run | exit | wall [s] | loop [s] | tracker | stalls | late commands | '
             'same report |', '|---|---|---|---|---|---|---|---|']
    for k, r in enumerate(s['runs'], 1):
        loop = '' if r['loop_wall_s'] is None else f'{r["loop_wall_s"]:.1f}'
        late = (r.get('device') or {}).get('commands_late', '')
        lines.append(f'| {k} | {r["exit"]} | {r["wall_s"]:.1f} | {loop} | '
                     f'{r["tracker_messages"]} / {r["tracker_expected"]} | {r["stalls"]} | '
                     f'{late} | {"yes" if r["same_report"] else "NO"} |')
    report = s.get('report')
    if report:
        errors = [t['error_m'] for t in report['targets'] if t['reached']]
        lines += ['', f'Report: {len(errors)}/{len(report["targets"])} targets reached, max '
                  f'error {max(errors) * 1e3:.3f} mm, insertion '
                  f'{report["insertion_length_m"] * 100:.2f} cm, duration '
                  f'{report["duration_s"]:.1f} s.' if errors else '']
    return lines


def main(argv=None) -> int:
    """Run a soak from the command line: `python -m needle_steering.soak [SCENE] [RUNS]`."""
    argv = sys.argv[1:] if argv is None else argv
    result = soak(argv[0] if argv else DEFAULT_SCENE, int(argv[1]) if len(argv) > 1
                  else DEFAULT_RUNS, progress=sys.stderr)
    print(json.dumps(result, indent=1, default=str))
    return 0 if result['passed'] == len(result['runs']) else 1


if __name__ == '__main__':
    sys.exit(main())
