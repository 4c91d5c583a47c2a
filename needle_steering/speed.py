"""
The speed section of `needle-steering bench --suite speed`: `run` against `simulate`.

The same scene and seed, whole commands as a user types them, side by side in one session:
`needle-steering simulate SCENE --runs 1 --seed S --json F` and `needle-steering run SCENE
--seed S --record BAG`, alternated for a few rounds so both see the same machine. Each round
gives both walls and their ratio, the run's start-up (to its first clock step), its lockstep
loop and its end (the nodes stopped, the bag closed, the report), from the run's own lines and
`BAG/logs/startup.json`; and whether the run's report (from its bag) is the in-process one
(`agrees`: every target reached at the same time, its error within 1e-9 m, the insertion
length within 1e-9 m, the same duration). Issue 11's bar: the whole run within 2.5x the whole
simulate, start-up within 3 s.
"""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys
import tempfile
import time

from .soak import DEFAULT_SCENE, one_run

DEFAULT_ROUNDS = 3
ERROR_TOLERANCE_M = 1e-9       # issue 11: the reports' errors
# A bag's insertion length is its encoders' forward travel (bag_run), the simulation's exact
# cut up to the commands' durations in whole ns (conversions.command_to_msg): pm in a run.
LENGTH_TOLERANCE_M = 1e-9


def agrees(ros: dict, simulated: dict) -> bool:
    """Whether a run's report is the in-process one: targets, errors, length, duration."""
    pairs = list(zip(ros['targets'], simulated['targets']))
    return (len(ros['targets']) == len(simulated['targets'])
            and all(a['name'] == b['name'] and a['reached'] == b['reached']
                    and a['reach_time_s'] == b['reach_time_s'] for a, b in pairs)
            and all(abs(a['error_m'] - b['error_m']) <= ERROR_TOLERANCE_M
                    for a, b in pairs if a['reached'])
            and abs(ros['insertion_length_m'] - simulated['insertion_length_m'])
            <= LENGTH_TOLERANCE_M
            and ros['duration_s'] == simulated['duration_s'])


def _simulate(scene: str, seed: int, json_path: Path) -> dict:
    t0 = time.monotonic()
    result = subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'simulate', scene,
                             '--runs', '1', '--seed', str(seed), '--json', str(json_path)],
                            capture_output=True, text=True)
    wall = time.monotonic() - t0
    report = None
    if result.returncode == 0 and json_path.exists():
        report = json.loads(json_path.read_text())['runs'][0]
    return {'exit': result.returncode, 'wall_s': wall, 'report': report}


def speed(scene: str = DEFAULT_SCENE, seed: int = 0, rounds: int = DEFAULT_ROUNDS,
          progress=None) -> dict:
    """Alternate `simulate` and `run` of one scene and seed `rounds` times; return each."""
    out = []
    with tempfile.TemporaryDirectory(prefix='needle-steering-speed-') as work:
        for k in range(rounds):
            sim = _simulate(scene, seed, Path(work) / f'sim{k}.json')
            bag = Path(work) / f'bag{k}'
            run = one_run(scene, seed, bag)
            phases = {}
            if (bag / 'logs' / 'startup.json').exists():
                phases = json.loads((bag / 'logs' / 'startup.json').read_text())
            row = {'simulate_s': sim['wall_s'], 'run_s': run['wall_s'],
                   'ratio': run['wall_s'] / sim['wall_s'] if sim['wall_s'] > 0 else None,
                   'startup_s': phases.get('endpoints_matched'),
                   # From the command's start: its imports and input checks as well.
                   'command_startup_s': (phases['endpoints_matched'] - phases['command_start']
                                         if {'endpoints_matched', 'command_start'}
                                         <= phases.keys() else None),
                   'loop_s': run['loop_wall_s'], 'phases': phases,
                   'exits': [sim['exit'], run['exit']], 'stalls': run['stalls'],
                   'warnings': run['warnings'], 'kept': run.get('kept'),
                   'same_report': (sim['report'] is not None and run['report'] is not None
                                   and agrees(run['report'], sim['report']))}
            out.append(row)
            if progress is not None:
                print(f'speed: round {k + 1}/{rounds}: simulate {row["simulate_s"]:.2f} s, '
                      f'run {row["run_s"]:.2f} s ({row["ratio"]:.2f}x), start-up '
                      f'{row["command_startup_s"]} s ({row["startup_s"]} s in the orchestrator), '
                      f'loop {row["loop_s"]} s, same report '
                      f'{row["same_report"]}'
                      + (f'; {"; ".join(row["warnings"])}; bag and stderr kept in {row["kept"]}'
                         if row['kept'] else ''), file=progress, flush=True)
    return {'scene': scene, 'seed': seed, 'rounds': out}


def section(runner, config) -> dict:
    """Compare run and simulate for `bench --suite speed` (the soak's scene and seed)."""
    return speed(config.soak_scene, config.seed, progress=sys.stderr)


def markdown(s: dict) -> list[str]:
    """Return the speed section as Markdown."""
    lines = [f'### Speed: whole `run` against whole `simulate --runs 1`, {s["scene"]}, '
             f'seed {s["seed"]}', '',
             '| round | simulate [s] | run [s] | ratio | first clock step [s] '
             '| of it, in the orchestrator [s] | loop [s] | after the loop [s] | same report |',
             '|---|---|---|---|---|---|---|---|---|']
    for k, r in enumerate(s['rounds'], 1):
        phases = r['phases']
        after = (phases['bag_closed'] - phases['run_ended']
                 if {'bag_closed', 'run_ended'} <= phases.keys() else None)
        cells = [f'{r["simulate_s"]:.2f}', f'{r["run_s"]:.2f}', f'{r["ratio"]:.2f}x',
                 '' if r.get('command_startup_s') is None else f'{r["command_startup_s"]:.2f}',
                 '' if r['startup_s'] is None else f'{r["startup_s"]:.2f}',
                 '' if r['loop_s'] is None else f'{r["loop_s"]:.2f}',
                 '' if after is None else f'{after:.2f}', 'yes' if r['same_report'] else 'NO']
        lines.append(f'| {k} | ' + ' | '.join(cells) + ' |')
    ratios = sorted(r['ratio'] for r in s['rounds'] if r['ratio'] is not None)
    if ratios:
        lines += ['', f'Median ratio {ratios[len(ratios) // 2]:.2f}x (issue 11: <= 2.5x); '
                  'the first clock step is counted from the command\'s start (the kernel\'s '
                  'start time of its process), and of that the part from the orchestrator\'s '
                  'start (after the command\'s imports and input checks); "after the loop" is '
                  'stopping the nodes and closing the bag, the report comes after it.']
    return lines


def main(argv=None) -> int:
    """Run it from the command line: `python -m needle_steering.speed [SCENE] [ROUNDS]`."""
    argv = sys.argv[1:] if argv is None else argv
    result = speed(argv[0] if argv else DEFAULT_SCENE,
                   rounds=int(argv[1]) if len(argv) > 1 else DEFAULT_ROUNDS, progress=sys.stderr)
    print('\n'.join(markdown(result)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
