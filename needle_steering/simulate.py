"""
`needle-steering simulate`: seeded closed-loop runs in one process, no ROS transport.

Each run is core.closed_loop.run_closed_loop on the scene with seed s (seeds seed..seed+N-1),
reported as docs/topics.md says (core.report). Runs go to worker processes (spawned, so
no state leaks between runs) and come back in seed order, so the numbers repeat for a seed
whatever the number of jobs; only wall times and latencies vary. The figures are the
thesis' section 5.5: Fig. 5.3 (one run: the executed tree, targets where they started and
where they were reached, retraction states, reach order), Fig. 5.5 (many runs: targeting
error per target, estimated and true natural curvature along the paths) and, with
`--compare`, Fig. 5.6 (targeting error of both strategies, insertion length ratio of MT-RRT
to sequential insertions per seed).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
import functools
import math
import multiprocessing
import os
import sys
import time

import numpy as np
import yaml

from .cmdline import BadInput, check_output, resolve_scene
from .core.plan import write_json_atomic
from .core.report import nearest_indices, report_from_record
from .core.scene import Scene
from .core.scene_yaml import load_scene
from .run_figure import plot_run

STRATEGIES = ('multi', 'sequential')
THESIS_COST_RATIO = 0.64  # Fig. 5.6: MT-RRT cuts 36 % less tissue than sequential insertions


@dataclass(frozen=True)
class RunResult:
    """
    One seeded run, reduced to its report and what the figures need.

    :ivar report: the run's report (docs/topics.md)
    :ivar latencies: every replanning latency [s], shape (K,)
    :ivar kappa: per interval [stamp [s], tip depth z [m], kappa_max estimate [1/m], true
        natural curvature [1/m], index of the target being steered to (-1: none)], (K, 5)
    :ivar initial_targets: true target positions at the start, shape (n, 3) [m]
    :ivar final_targets: where each target was when reached, else at the end, (n, 3) [m]
    :ivar path_points: the executed needle path (kept for single runs only), (P, 3) [m]
    :ivar retraction_states: (R, 3) [m]
    :ivar wall_s: wall time of the run [s]
    :ivar error: why the run failed ('' when it did not)
    """

    strategy: str
    seed: int
    report: dict
    latencies: np.ndarray
    kappa: np.ndarray
    initial_targets: np.ndarray
    final_targets: np.ndarray
    path_points: np.ndarray
    retraction_states: np.ndarray
    wall_s: float
    error: str = ''


@functools.lru_cache(maxsize=None)
def _scene(path: str, world: str | None = None, world_keys: tuple = ()) -> Scene:
    return load_scene(path, world, world_keys)


def _run_closed_loop(scene: Scene, strategy: str, seed: int, delta: float):
    """Run one closed loop (a seam: tests replace it by a fast fake)."""
    from .core.closed_loop import run_closed_loop
    return run_closed_loop(scene, strategy=strategy, seed=seed, delta=delta)


def _steered_target(stamps: np.ndarray, events: list, names: list[str]) -> np.ndarray:
    """Return per stamp the index of the target the needle is steered to: the next reached."""
    reached = sorted((e.stamp, names.index(e.target)) for e in events
                     if e.event == 'target_reached' and e.target in names)
    if not reached:
        return np.full(len(stamps), -1)
    times = np.array([t for t, _ in reached])
    order = np.array([k for _, k in reached] + [-1])
    return order[np.searchsorted(times, stamps, side='left')]


def reduce_record(record, wall_s: float, keep_path: bool) -> RunResult:
    """Return the RunResult of a core.closed_loop.RunRecord."""
    report = report_from_record(record)
    stamps = np.asarray(record.stamps, dtype=float)
    true_targets = np.asarray(record.true_targets, dtype=float)
    final = true_targets[-1].copy()
    for k, target in enumerate(report['targets']):
        if target['reached']:
            final[k] = true_targets[nearest_indices(stamps, target['reach_time_s']), k]
    estimate = np.asarray(record.kappa_estimate, dtype=float).reshape(-1, 2)
    truth = np.asarray(record.kappa_true, dtype=float).reshape(-1, 2)
    count = min(len(estimate), len(truth))
    at = estimate[:count, 0]
    depth = np.interp(at, stamps, np.asarray(record.true_tip)[:, 2, 3]) if len(stamps) else at
    steered = _steered_target(at, list(record.events), list(record.target_names))
    kappa = np.column_stack([at, depth, estimate[:count, 1], truth[:count, 1], steered])
    path = np.asarray(record.path_points, dtype=float).reshape(-1, 3)
    return RunResult(
        strategy=record.strategy, seed=int(record.seed), report=report,
        latencies=np.asarray(record.replan_latency_s, dtype=float).reshape(-1),
        kappa=kappa, initial_targets=true_targets[0].copy(), final_targets=final,
        path_points=path if keep_path else np.zeros((0, 3)),
        retraction_states=np.asarray(record.retraction_states, dtype=float).reshape(-1, 3),
        wall_s=wall_s)


def _failed(strategy: str, seed: int, wall_s: float, error: str) -> RunResult:
    empty = np.zeros((0, 3))
    return RunResult(strategy, seed, {}, np.zeros(0), np.zeros((0, 5)), empty, empty, empty,
                     empty, wall_s, error)


def simulate_one(task: tuple) -> RunResult:
    """
    Run one seeded closed loop: task (scene, strategy, seed, delta, keep_path[, world[, keys]]).

    delta is in seconds, world a preset name or None (the scene's), keys (key path, value)
    pairs set over the scene's world keys. A run that raises comes back as a RunResult with
    `error` set, so one bad seed does not hide the others.
    """
    scene_file, strategy, seed, delta, keep_path, *rest = task
    world = rest[0] if rest else None
    keys = tuple(rest[1]) if len(rest) > 1 else ()
    t0 = time.perf_counter()
    try:
        record = _run_closed_loop(_scene(scene_file, world, keys), strategy, seed, delta)
        return reduce_record(record, time.perf_counter() - t0, keep_path)
    except Exception as exc:  # noqa: BLE001 - reported per seed, the run exits 1
        return _failed(strategy, seed, time.perf_counter() - t0,
                       f'{type(exc).__name__}: {exc}')


def simulate_runs(scene_file: str, strategies: Sequence[str], seeds: Sequence[int],
                  delta: float = 1.0, jobs: int | None = None, keep_paths: bool = False,
                  progress=None, world: str | None = None,
                  world_keys: Sequence[tuple[str, object]] = ()) -> dict[str, list[RunResult]]:
    """
    Run every strategy with every seed; return the results per strategy, in seed order.

    :param scene_file: the scene YAML file (workers load it themselves)
    :param strategies: e.g. ('multi',) or ('multi', 'sequential')
    :param seeds: one run per seed
    :param delta: replanning interval Delta [s]
    :param jobs: worker processes; None: min(2, runs); 1 runs in this process
    :param keep_paths: keep every run's executed path (memory: about 1 MB per run)
    :param progress: a text stream for one line per finished run, or None
    :param world: a world preset overriding the scene's (docs/world.md); None: the scene's
    :param world_keys: (key path, value) pairs set over the scene's world keys (--world-key)
    """
    keys = tuple((str(path), value) for path, value in world_keys)
    tasks = [(scene_file, strategy, int(seed), float(delta), keep_paths, world, keys)
             for strategy in strategies for seed in seeds]
    jobs = min(2, len(tasks)) if jobs is None else min(jobs, len(tasks))
    results = []
    if jobs <= 1:
        outputs = map(simulate_one, tasks)
        pool = None
    else:
        pool = multiprocessing.get_context('spawn').Pool(jobs)
        outputs = pool.imap(simulate_one, tasks, chunksize=1)
    try:
        for result in outputs:
            results.append(result)
            if progress is not None:
                status = f'failed: {result.error}' if result.error else 'done'
                print(f'simulate: {result.strategy} seed {result.seed} {status} '
                      f'({len(results)}/{len(tasks)}, {result.wall_s:.1f} s)', file=progress,
                      flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {s: [r for r in results if r.strategy == s] for s in strategies}


# --- Summary -------------------------------------------------------------------------------------

def _percentiles(values: np.ndarray) -> tuple[float, float, float] | None:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    p50, p95 = np.percentile(values, [50.0, 95.0])
    return float(p50), float(p95), float(values.max())


def summarize(results: Sequence[RunResult]) -> dict:
    """
    Return the statistics over runs of one strategy.

    Per target: reached count, targeting error mean and max over the runs that reached it;
    over every reached target of every run: the error's mean, p95 and max;
    insertion length mean/min/max [m]; the worst obstacle clearance [m] and its seed;
    replanning latency p50/p95/max over every replanning of every run [s]; wall times [s].
    """
    reports = [r.report for r in results]
    names = [t['name'] for t in reports[0]['targets']] if reports else []
    targets = []
    for k, name in enumerate(names):
        errors = [rep['targets'][k]['error_m'] for rep in reports
                  if rep['targets'][k]['reached']]
        targets.append({'name': name, 'reached': len(errors), 'runs': len(reports),
                        'error_mean_m': float(np.mean(errors)) if errors else None,
                        'error_max_m': float(np.max(errors)) if errors else None})
    lengths = np.array([rep['insertion_length_m'] for rep in reports])
    clearances = [(rep['min_obstacle_clearance_m'], r.seed) for rep, r in zip(reports, results)
                  if rep['min_obstacle_clearance_m'] is not None]
    latencies = np.concatenate([r.latencies for r in results]) if results else np.zeros(0)
    all_errors = [t['error_m'] for rep in reports for t in rep['targets'] if t['reached']]
    retries = [int(rep.get('retries') or 0) for rep in reports]
    return {
        'retries': int(sum(retries)),
        'runs': len(reports), 'targets': targets,
        'reached': sum(t['reached'] for t in targets),
        'attempted': sum(t['runs'] for t in targets),
        'error_mean_m': float(np.mean(all_errors)) if all_errors else None,
        'error_p95_m': float(np.percentile(all_errors, 95.0)) if all_errors else None,
        'error_max_m': float(np.max(all_errors)) if all_errors else None,
        'insertion_length_m': ((float(lengths.mean()), float(lengths.min()),
                                float(lengths.max())) if len(lengths) else None),
        'worst_clearance': min(clearances) if clearances else None,
        'latency_s': _percentiles(latencies), 'latency_count': int(latencies.size),
        'wall_s': [r.wall_s for r in results],
    }


def cost_ratios(multi: Sequence[RunResult], sequential: Sequence[RunResult]) -> np.ndarray:
    """Return insertion length multi / sequential per seed both strategies ran, shape (n,)."""
    by_seed = {r.seed: r.report['insertion_length_m'] for r in sequential}
    return np.array([r.report['insertion_length_m'] / by_seed[r.seed] for r in multi
                     if by_seed.get(r.seed)], dtype=float)


def _mm(value: float | None) -> str:
    return 'n/a' if value is None else f'{value * 1e3:.3f}'


def format_summary(summary: dict, strategy: str) -> str:
    """Return the printed block of one strategy's runs."""
    width = max([len(t['name']) for t in summary['targets']] + [6])
    lines = [f'strategy {strategy}: {summary["runs"]} run(s)',
             f'  {"target":<{width}}  reached  error mean [mm]  error max [mm]']
    for t in summary['targets']:
        lines.append(f'  {t["name"]:<{width}}  {t["reached"]:>3}/{t["runs"]:<3}  '
                     f'{_mm(t["error_mean_m"]):>15}  {_mm(t["error_max_m"]):>14}')
    rate = summary['reached'] / summary['attempted'] if summary['attempted'] else 0.0
    lines.append(f'  reach rate {summary["reached"]}/{summary["attempted"]} '
                 f'({rate * 100:.1f} %), targeting error mean {_mm(summary["error_mean_m"])} '
                 f'mm, p95 {_mm(summary.get("error_p95_m"))} mm, max '
                 f'{_mm(summary["error_max_m"])} mm')
    if summary['insertion_length_m'] is not None:
        mean, low, high = summary['insertion_length_m']
        lines.append(f'  insertion length mean {mean * 100:.2f} cm '
                     f'(min {low * 100:.2f}, max {high * 100:.2f})')
    if summary['worst_clearance'] is not None:
        clearance, seed = summary['worst_clearance']
        lines.append(f'  min obstacle clearance {clearance * 1e3:.3f} mm (worst run, seed {seed})')
    else:
        lines.append('  min obstacle clearance n/a (no obstacles)')
    lines.append(f'  retries {summary.get("retries", 0)} (target_missed events over the runs)')
    if summary['latency_s'] is not None:
        p50, p95, high = summary['latency_s']
        lines.append(f'  replanning latency p50 {p50 * 1e3:.1f} ms, p95 {p95 * 1e3:.1f} ms, '
                     f'max {high * 1e3:.1f} ms ({summary["latency_count"]} replannings)')
    else:
        lines.append('  replanning latency n/a (no replanning)')
    return '\n'.join(lines)


# --- Figures -------------------------------------------------------------------------------------

def _error_boxes(ax, results: Sequence[RunResult], names: Sequence[str], title: str) -> None:
    """Box plots of the targeting error per target [mm] over runs (Figs. 5.5a, 5.6a)."""
    from .figure_style import PALETTE

    data = [[r.report['targets'][k]['error_m'] * 1e3 for r in results
             if r.report['targets'][k]['reached']] for k in range(len(names))]
    positions = [k + 1 for k, d in enumerate(data) if d]
    if positions:
        ax.boxplot([d for d in data if d], positions=positions, widths=0.55,
                   medianprops={'color': PALETTE[1]}, flierprops={'markersize': 3})
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_xlim(0.4, len(names) + 0.6)
    ax.set_xlabel('target')
    ax.set_ylabel('targeting error [mm]')
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)


def _curvature_per_target(ax, results: Sequence[RunResult], names: Sequence[str]) -> None:
    """Draw the true and estimated curvature of the intervals steered to each target (5.5b)."""
    from matplotlib.patches import Patch

    from .figure_style import PALETTE

    kappa = np.vstack([r.kappa for r in results]) if results else np.zeros((0, 5))
    style = {'widths': 0.32, 'flierprops': {'markersize': 2}, 'patch_artist': True}
    for column, offset, color in ((3, -0.18, '0.8'), (2, 0.18, PALETTE[4])):
        data = [kappa[kappa[:, 4] == k, column] for k in range(len(names))]
        positions = [k + 1 + offset for k, d in enumerate(data) if len(d)]
        if positions:
            ax.boxplot([d for d in data if len(d)], positions=positions,
                       medianprops={'color': 'black'}, boxprops={'facecolor': color}, **style)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_xlim(0.4, len(names) + 0.6)
    ax.set_xlabel('target steered to')
    ax.set_ylabel(r'natural curvature $\kappa$ [1/m]')
    ax.set_title('b) curvature along the path to each target')
    ax.legend(handles=[Patch(fc='0.8', ec='black', label='true (tissue)'),
                       Patch(fc=PALETTE[4], ec='black', label=r'estimate $\kappa_{max}$')],
              fontsize=6.5, frameon=False, loc='best')


def _curvature_by_depth(ax, results: Sequence[RunResult], scene: Scene) -> None:
    """Estimate against tip depth over the tissue's depth bands (Fig. 5.4, all runs)."""
    from .figure_style import CM, PALETTE

    kappa = np.vstack([r.kappa for r in results]) if results else np.zeros((0, 5))
    lo, hi = scene.workspace.min[2], scene.workspace.max[2]
    z = np.linspace(lo, hi, 400)
    ax.plot(z * CM, scene.kappa0 * np.asarray(scene.tissue.scale_at(z)), color='0.3', lw=1.0,
            ls='--', label=r'tissue model $\kappa_0 \cdot$ band', zorder=4)
    ax.scatter(kappa[:, 1] * CM, kappa[:, 3], s=2, color='0.65', lw=0, zorder=2,
               label='true, per interval')
    edges = np.linspace(lo, hi, 41)
    bins = np.digitize(kappa[:, 1], edges) - 1
    stats = [(0.5 * (edges[b] + edges[b + 1]), *np.percentile(kappa[bins == b, 2], [25, 50, 75]))
             for b in range(len(edges) - 1) if np.sum(bins == b) >= 3]
    if stats:
        mid, q1, median, q3 = np.array(stats).T
        ax.fill_between(mid * CM, q1, q3, color=PALETTE[4], alpha=0.35, lw=0, zorder=3,
                        label='estimate, interquartile')
        ax.plot(mid * CM, median, color=PALETTE[0], lw=1.2, zorder=5, label='estimate, median')
    ax.set_xlim(lo * CM, hi * CM)
    ax.set_xlabel('tip depth z [cm]')
    ax.set_ylabel(r'natural curvature $\kappa$ [1/m]')
    ax.set_title('c) curvature against depth')
    ax.legend(fontsize=6.5, frameon=False, loc='best')


def plot_monte_carlo(path: str | os.PathLike, results: Sequence[RunResult], scene: Scene,
                     title: str) -> None:
    """
    Draw Fig. 5.5 over many runs and write it as a PNG atomically.

    a) targeting error per target, b) true and estimated curvature on the way to each target,
    c) the estimate against depth over the tissue's depth bands (Fig. 5.4).
    """
    from matplotlib import rc_context
    from matplotlib.figure import Figure

    from .figure_style import DPI, save_png_atomic, STYLE

    names = scene.target_names()
    with rc_context(STYLE):
        fig = Figure(figsize=(13.0, 3.9), dpi=DPI, layout='constrained')
        axes = fig.subplots(1, 3)
        _error_boxes(axes[0], results, names, f'a) targeting error, {len(results)} runs')
        _curvature_per_target(axes[1], results, names)
        _curvature_by_depth(axes[2], results, scene)
        fig.suptitle(title, fontsize=10)
        save_png_atomic(fig, [], path)


def plot_comparison(path: str | os.PathLike, multi: Sequence[RunResult],
                    sequential: Sequence[RunResult], names: Sequence[str], title: str) -> None:
    """Draw Fig. 5.6 (targeting error of both strategies, insertion length ratio per seed)."""
    from matplotlib import rc_context
    from matplotlib.figure import Figure

    from .figure_style import DPI, PALETTE, save_png_atomic, STYLE

    ratios = cost_ratios(multi, sequential)
    with rc_context(STYLE):
        fig = Figure(figsize=(10.0, 3.6), dpi=DPI, layout='constrained')
        axes = fig.subplots(1, 3, gridspec_kw={'width_ratios': [3, 3, 1.3]})
        _error_boxes(axes[0], multi, names, 'a) MT-RRT (multi-target)')
        _error_boxes(axes[1], sequential, names, 'a) sequential insertions')
        top = max(axes[0].get_ylim()[1], axes[1].get_ylim()[1])
        for ax in axes[:2]:
            ax.set_ylim(0.0, top)
        ax = axes[2]
        if len(ratios):
            ax.boxplot([ratios], positions=[1], widths=0.5, medianprops={'color': PALETTE[1]},
                       flierprops={'markersize': 3})
            jitter = np.random.default_rng(0).uniform(-0.12, 0.12, len(ratios))
            ax.scatter(1 + jitter, ratios, s=5, color=PALETTE[0], alpha=0.7, lw=0, zorder=3)
        ax.axhline(THESIS_COST_RATIO, color='0.4', lw=0.8, ls='--',
                   label=f'thesis {THESIS_COST_RATIO:g}')
        ax.axhline(1.0, color='0.75', lw=0.6)
        ax.set_xticks([1], ['multi / seq.'])
        ax.set_xlim(0.5, 1.5)
        ax.set_ylim(0.0, 1.1 * max(1.0, float(ratios.max()) if len(ratios) else 1.0))
        ax.set_ylabel('insertion length ratio')
        ax.set_title('b) cost ratio per seed')
        ax.legend(fontsize=6.5, frameon=False, loc='lower center')
        fig.suptitle(title, fontsize=10)
        save_png_atomic(fig, [], path)


# --- Command line --------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering simulate` to `parser`."""
    parser.add_argument('scene', help='scene YAML file (docs/scene.md) or packaged name')
    parser.add_argument('--strategy', choices=STRATEGIES, default='multi',
                        help='multi-target tree (MT-RRT) or one insertion per target')
    parser.add_argument('--runs', type=int, default=1, help='number of seeded runs (N)')
    parser.add_argument('--seed', type=int, default=0,
                        help='first seed; runs use seed..seed+N-1 (same seed, same run)')
    parser.add_argument('--delta', type=float, default=1.0, metavar='S',
                        help='replanning interval Delta [s] (default: 1)')
    parser.add_argument('--jobs', type=int, default=None, metavar='J',
                        help='worker processes (default: min(2, runs))')
    parser.add_argument('--json', metavar='FILE',
                        help='write {"scene", "strategy", "runs": [REPORT, ...]} (docs/topics.md)')
    parser.add_argument('--plot', metavar='FILE.png',
                        help='draw Fig. 5.3 (one run), Fig. 5.5 (N > 1), Fig. 5.6 (--compare)')
    parser.add_argument('--world', metavar='PRESET',
                        help='world preset overriding the scene\'s: ideal, clinical or hard '
                        '(docs/world.md; the controllers never see it)')
    parser.add_argument('--world-key', action='append', default=[], metavar='KEY=VALUE',
                        help='set one world key over the scene\'s and the preset\'s, e.g. '
                        'tracker.dof=5 (repeatable; docs/world.md)')
    parser.add_argument('--compare', action='store_true',
                        help='run both strategies with the same seeds (ignores --strategy)')


def _check_args(args: argparse.Namespace) -> None:
    if args.runs < 1:
        raise BadInput(f'--runs must be at least 1, got {args.runs}')
    if not (args.delta > 0.0 and math.isfinite(args.delta)):
        raise BadInput(f'--delta must be a positive number of seconds, got {args.delta:g}')
    if args.jobs is not None and args.jobs < 1:
        raise BadInput(f'--jobs must be at least 1, got {args.jobs}')
    if args.seed < 0:
        raise BadInput(f'--seed must not be negative, got {args.seed}')
    check_output(args.json, '--json')
    check_output(args.plot, '--plot')


def world_keys(texts: Sequence[str]) -> tuple[tuple[str, object], ...]:
    """
    Return the (key path, value) pairs of --world-key KEY=VALUE options, values read as YAML.

    The key paths and values are checked when the scene is loaded (a SceneError naming
    world.KEY); a text without '=' is a BadInput.
    """
    pairs = []
    for text in texts:
        path, sep, value = text.partition('=')
        if not sep or not path.strip():
            raise BadInput(f'--world-key: expected KEY=VALUE (e.g. tracker.dof=5), got {text!r}')
        try:
            pairs.append((path.strip(), yaml.safe_load(value)))
        except yaml.YAMLError:
            raise BadInput(f'--world-key {path.strip()}: cannot read the value {value!r}') \
                from None
    return tuple(pairs)


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering simulate`; print the summary; return the exit code."""
    _check_args(args)
    scene_file = resolve_scene(args.scene)
    world = getattr(args, 'world', None)
    keys = world_keys(getattr(args, 'world_key', None) or [])
    scene = load_scene(scene_file, world, keys)
    strategies = STRATEGIES if args.compare else (args.strategy,)
    seeds = list(range(args.seed, args.seed + args.runs))
    jobs = min(2, args.runs * len(strategies)) if args.jobs is None else args.jobs
    keep = args.plot is not None and args.runs == 1 and not args.compare
    print(f'scene {scene.name} ({scene.dimension}D), {args.runs} run(s) per strategy '
          f'(seeds {seeds[0]}..{seeds[-1]}), delta {args.delta:g} s, {jobs} job(s), '
          f'world {scene.world.preset}'
          + ''.join(f', {path}={value}' for path, value in keys), flush=True)
    t0 = time.perf_counter()
    progress = sys.stderr if sys.stderr.isatty() else None
    results = simulate_runs(scene_file, strategies, seeds, args.delta, jobs, keep, progress,
                            world, keys)
    wall = time.perf_counter() - t0
    failed = [r for rs in results.values() for r in rs if r.error]
    for r in failed:
        print(f'needle-steering simulate: {r.strategy} seed {r.seed} failed: {r.error}',
              file=sys.stderr)
    if failed:
        return 1
    for strategy in strategies:
        print(format_summary(summarize(results[strategy]), strategy))
    if args.compare:
        ratios = cost_ratios(results['multi'], results['sequential'])
        print(f'insertion length multi / sequential: mean {ratios.mean():.3f} '
              f'(min {ratios.min():.3f}, max {ratios.max():.3f}; thesis {THESIS_COST_RATIO:g})')
    runs = sum(len(rs) for rs in results.values())
    print(f'wall time {wall:.1f} s ({wall / runs:.2f} s per run, {jobs} job(s))')
    if args.json:
        doc = {'scene': scene.name, 'strategy': strategies[0], 'world': scene.world.preset,
               'retries': summarize(results[strategies[0]])['retries'],
               'runs': [r.report for r in results[strategies[0]]]}
        if keys:
            doc['world_keys'] = dict(keys)
        if args.compare:
            doc['compare'] = {'strategy': 'sequential',
                              'runs': [r.report for r in results['sequential']],
                              'cost_ratio': cost_ratios(results['multi'],
                                                        results['sequential']).tolist()}
        write_json_atomic(args.json, doc)
        print(f'reports written to {args.json}')
    if args.plot:
        _plot(args, scene, results)
        print(f'figure written to {args.plot}')
    return 0


def _plot(args: argparse.Namespace, scene: Scene, results: dict[str, list[RunResult]]) -> None:
    names = scene.target_names()
    if args.compare:
        plot_comparison(args.plot, results['multi'], results['sequential'], names,
                        f'{scene.name}: MT-RRT against sequential insertions, '
                        f'{args.runs} seed(s)')
        return
    runs = results[args.strategy]
    if len(runs) == 1:
        r = runs[0]
        reached = sorted((t['reach_time_s'], t['name']) for t in r.report['targets']
                         if t['reached'])
        errors = [t['error_m'] for t in r.report['targets'] if t['reached']]
        title = (f'{scene.name}, {args.strategy}, seed {r.seed}\n'
                 f'{len(reached)}/{len(names)} reached, insertion '
                 f'{r.report["insertion_length_m"] * 100:.1f} cm'
                 + (f', error {min(errors) * 1e3:.2f}-{max(errors) * 1e3:.2f} mm'
                    if errors else ''))
        plot_run(args.plot, path_points=r.path_points, initial_targets=r.initial_targets,
                 final_targets=r.final_targets, target_names=names,
                 reach_order=[name for _, name in reached],
                 retraction_states=r.retraction_states, title=title, scene=scene)
    else:
        plot_monte_carlo(args.plot, runs, scene, f'{scene.name}, {args.strategy}, '
                         f'{len(runs)} runs')
