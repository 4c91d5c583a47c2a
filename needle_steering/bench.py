"""
The benchmark suite (`needle-steering bench`): the thesis' planning results, measured again.

2D (chapter 4, bench_2d): Tables 4.1-4.3 (single ST-RRT trees on the scene of Fig. 4.4),
Table 4.4 and Fig. 4.8 (MT-RRT against the sequential planner), the unreachable target of
Fig. 4.9, and Figs. 4.11/4.12 (a lower bound kappa_min on the curvature, section 4.4). 3D
(chapter 5, bench_3d): MT-RRT_3D against the sequential planner, and ST-IRRT replanning from
poses along a plan, the workload of the closed loop. Whole plans (bench_plans): quality, cost
against a budget, entry choice. What they share is bench_cells; this module holds the
registry of sections, the run of a suite, its Markdown page, figures and command line.

Every cell is a list of independent runs. Single-tree runs draw from
np.random.default_rng([seed, cell, i]) (cell: a CRC of the cell's name); whole plans use the
seeds seed..seed+n-1, as `needle-steering plan --seed` does. So every number but the times
repeats for a seed, whatever the number of worker processes. results.json holds SI units
(m, s) and every run; the Markdown shows the thesis' units next to the thesis' values.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
import os
from pathlib import Path
import platform
import subprocess
import sys
import time

import numpy as np

from . import bench_2d, bench_3d, bench_plans
from .bench_cells import _Runner
from .cmdline import int_arg, positive_float
from .core.plan import write_json_atomic

FORMAT = 'needle-bench/1'

SECTIONS_2D = ('table4_1', 'table4_2', 'table4_3', 'best_of_n', 'table4_4', 'unreachable',
               'kappa_min')
SECTIONS_3D = ('mt_rrt_3d', 'replanning_3d')
SECTIONS_PLANS = ('plan_quality', 'plan_budget', 'entry_choice')  # bench_plans (issue 12)
SECTIONS = SECTIONS_2D + SECTIONS_3D + SECTIONS_PLANS
# ROS runs of the node suite, not in 'all': `--suite soak` (soak.py), `--suite speed` (speed.py)
SECTIONS_ROS = ('soak', 'speed')
KNOWN_SECTIONS = SECTIONS + SECTIONS_ROS


@dataclass(frozen=True)
class BenchConfig:
    """
    What the suite runs.

    :param sections: the sections to run, names from SECTIONS
    :param seed: base seed (non-negative)
    :param quick: divide the run counts by 10 (a smoke run)
    :param runs: run count of every cell instead of the thesis' counts
    :param jobs: worker processes; 1 runs everything in this process
    :param table41_iterations: K of Table 4.1; None: the thesis' 10000 (1000 with `quick`)
    :param iterations: K of the single trees of Tables 4.2 and 4.3
    :param kappa18_runs: runs of the kappa_min = 18 1/m cells; None: as the other cells
    :param replan_poses: replanning poses per 3D scene
    :param replan_plans: plans (seeds seed..) the replanning poses are taken from, per scene
    :param replan_budget_s: time budget of each replanning call [s]; None: no budget
    :param reference_trees: trees of the unhurried reference replan
    :param reference_iterations: iterations of the unhurried reference replan
    :param budget_runs: seeds of every budget of `plan_budget` (budgets up to 10 s)
    :param soak_runs: consecutive `needle-steering run`s of the soak section
    :param soak_scene: the scene they run
    """

    sections: tuple[str, ...] = SECTIONS
    seed: int = 0
    quick: bool = False
    runs: int | None = None
    jobs: int = 2
    table41_iterations: int | None = None
    iterations: int = 1000
    kappa18_runs: int | None = None
    replan_poses: int = 100
    replan_plans: int = 10
    replan_budget_s: float | None = None
    reference_trees: int = 256
    reference_iterations: int = 1000
    budget_runs: int = 10
    soak_runs: int = 20
    soak_scene: str = 'biopsy-3d-7-moving'

    def count(self, thesis_runs: int) -> int:
        """Return the run count of a cell the thesis ran `thesis_runs` times."""
        if self.runs is not None:
            return self.runs
        return max(1, thesis_runs // 10 if self.quick else thesis_runs)

    @property
    def k41(self) -> int:
        """K of Table 4.1."""
        if self.table41_iterations is not None:
            return self.table41_iterations
        return 1000 if self.quick else 10000


# --- Sections ----------------------------------------------------------------------------------

SECTION_FUNCTIONS = {
    'table4_1': bench_2d.table4_1, 'table4_2': bench_2d.table4_2,
    'table4_3': bench_2d.table4_3, 'best_of_n': bench_2d.best_of_n,
    'table4_4': bench_2d.table4_4, 'unreachable': bench_2d.unreachable,
    'kappa_min': bench_2d.kappa_min,
    'mt_rrt_3d': bench_3d.mt_rrt_3d, 'replanning_3d': bench_3d.replanning_3d,
    'plan_quality': bench_plans.plan_quality, 'plan_budget': bench_plans.plan_budget,
    'entry_choice': bench_plans.entry_choice,
}


def _soak(runner, config) -> dict:
    from .soak import section
    return section(runner, config)


def _md_soak(s: dict) -> list[str]:
    from .soak import markdown
    return markdown(s)


SECTION_FUNCTIONS['soak'] = _soak


def _speed(runner, config) -> dict:
    from .speed import section
    return section(runner, config)


def _md_speed(s: dict) -> list[str]:
    from .speed import markdown
    return markdown(s)


SECTION_FUNCTIONS['speed'] = _speed


def machine_info() -> dict:
    """Return the platform, CPU model, core count and library versions."""
    import matplotlib
    import scipy
    cpu = platform.processor() or 'unknown'
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else None
    load = list(os.getloadavg()) if hasattr(os, 'getloadavg') else None
    return {'platform': platform.platform(), 'cpu': cpu, 'cores': os.cpu_count(),
            'cores_usable': usable, 'load_average': load, 'python': platform.python_version(),
            'numpy': np.__version__, 'scipy': scipy.__version__,
            'matplotlib': matplotlib.__version__}


def code_version() -> dict | None:
    """Return the git commit of the source tree and whether the package differs from it."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'],
                                capture_output=True, text=True, timeout=10, check=True)
        status = subprocess.run(['git', '-C', str(root), 'status', '--porcelain', '--',
                                 'needle_steering'], capture_output=True, text=True,
                                timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None  # an installed package, or no git
    return {'commit': commit.stdout.strip(), 'modified': bool(status.stdout.strip())}


def run_bench(config: BenchConfig, progress=None) -> dict:
    """
    Run the sections of `config` and return the results (the content of results.json).

    A section that raises is recorded as {'error': message}; the others still run.

    :param progress: a text stream for one line per section, or None
    """
    unknown = set(config.sections) - set(KNOWN_SECTIONS)
    if unknown:
        raise ValueError(f'unknown sections: {", ".join(sorted(unknown))}')
    t0 = time.perf_counter()
    results = {'format': FORMAT, 'machine': machine_info(), 'code': code_version(),
               'config': dict(asdict(config), sections=list(config.sections),
                              table41_iterations=config.k41),
               'started': time.strftime('%Y-%m-%dT%H:%M:%S%z'), 'sections': {}}
    runner = _Runner(config.jobs)
    try:
        for name in KNOWN_SECTIONS:
            if name not in config.sections:
                continue
            if progress is not None:
                print(f'bench: {name} ...', file=progress, flush=True)
            t = time.perf_counter()
            try:
                section = SECTION_FUNCTIONS[name](runner, config)
            except Exception as exc:  # one broken section must not cost the others
                section = {'error': f'{type(exc).__name__}: {exc}'}
            section['wall_s'] = time.perf_counter() - t
            results['sections'][name] = section
            if progress is not None:
                status = 'FAILED ' + section['error'] if 'error' in section else 'done'
                print(f'bench: {name} {status} in {section["wall_s"]:.1f} s', file=progress,
                      flush=True)
    finally:
        runner.close()
    results['wall_s'] = time.perf_counter() - t0
    # Other processes on the machine inflate the times; the load shows whether there were any.
    results['load_average_end'] = list(os.getloadavg()) if hasattr(os, 'getloadavg') else None
    return results


def _json_safe(value):
    """Replace non-finite floats (not valid JSON) by None, recursively."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# --- Markdown ----------------------------------------------------------------------------------

def _code(code) -> str:
    if code is None:
        return 'unknown (no git checkout)'
    return code['commit'][:12] + (' with uncommitted changes' if code['modified'] else '')


def _load(load) -> str:
    return '-' if load is None else ' / '.join(f'{v:.2f}' for v in load)


MARKDOWN = {
    'table4_1': bench_2d.md_table4_1, 'table4_2': bench_2d.md_table4_2,
    'table4_3': bench_2d.md_table4_3, 'best_of_n': bench_2d.md_best_of_n,
    'table4_4': bench_2d.md_table4_4, 'unreachable': bench_2d.md_unreachable,
    'kappa_min': bench_2d.md_kappa_min,
    'mt_rrt_3d': bench_3d.md_mt_rrt_3d, 'replanning_3d': bench_3d.md_replanning_3d,
    'plan_quality': bench_plans.md_plan_quality, 'plan_budget': bench_plans.md_plan_budget,
    'entry_choice': bench_plans.md_entry_choice,
    'soak': _md_soak,
    'speed': _md_speed,
}


def render_markdown(results: dict) -> str:
    """Return the results as Markdown: the machine, then one table per section."""
    m, c = results['machine'], results['config']
    lines = ['# needle-steering bench', '',
             f'- machine: {m["platform"]}; CPU {m["cpu"]}; {m["cores"]} cores '
             f'({m["cores_usable"]} usable)',
             f'- python {m["python"]}, numpy {m["numpy"]}, scipy {m["scipy"]}, '
             f'matplotlib {m["matplotlib"]}',
             f'- seed {c["seed"]}, {c["jobs"]} worker processes' +
             (', quick (run counts / 10)' if c['quick'] else '') +
             (f', {c["runs"]} runs per cell' if c['runs'] is not None else ''),
             f'- started {results["started"]}, wall time {results.get("wall_s", 0.0):.1f} s; '
             f'load average (1, 5, 15 min) {_load(m["load_average"])} at the start, '
             f'{_load(results.get("load_average_end"))} at the end',
             f'- code: {_code(results.get("code"))}',
             '- thesis: Matlab R2018a on a 3.6 GHz Core i7; its times are for comparison of '
             'trends only']
    for name, section in results['sections'].items():
        lines += ['']
        if 'error' in section:
            lines += [f'### {name}: FAILED', '', f'`{section["error"]}`']
        else:
            lines += MARKDOWN[name](section)
        lines += ['', f'({name}: {section["wall_s"]:.1f} s wall)']
    return '\n'.join(lines) + '\n'


# --- Figures -----------------------------------------------------------------------------------

def write_figures(results: dict, out_dir: Path) -> list[Path]:
    """Write the PNG figures of the sections present; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    sections = {k: v for k, v in results['sections'].items() if 'error' not in v}
    written = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    if 'table4_4' in sections:
        entries = sections['table4_4']['scenes']
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, key, title in ((axes[0], 'cost_m', 'cost'), (axes[1], 'time_s', 'time')):
            for k, (strategy, color) in enumerate((('multi', 'tab:blue'),
                                                   ('sequential', 'tab:orange'))):
                data = [[v / e['sequential'][key]['mean'] for v in e[strategy]['runs'][key]
                         if v is not None] for e in entries]
                box = ax.boxplot(data, positions=np.arange(len(entries)) * 3 + k, widths=0.8,
                                 patch_artist=True)
                for patch in box['boxes']:
                    patch.set_facecolor(color)
                box['boxes'][0].set_label('MT-RRT' if strategy == 'multi' else 'sequential')
            ax.set_xticks(np.arange(len(entries)) * 3 + 0.5, [e['scene'] for e in entries])
            ax.axhline(1.0, color='grey', lw=0.8, ls='--')
            ax.set_ylabel(f'{title} / sequential mean')
            ax.set_title(f'Fig. 4.8: {title}, normalized by the sequential mean', fontsize=10)
            ax.legend(fontsize=8)
        save(fig, 'fig4_8.png')
    if 'kappa_min' in sections:
        for name, key, title, log in (('fig4_11.png', 'cost_ratio', 'cost', False),
                                      ('fig4_12.png', 'time_ratio', 'planning time', True)):
            fig, ax = plt.subplots(figsize=(6, 4))
            for e in sections['kappa_min']['scenes']:
                k = [c['kappa_min'] for c in e['cells']]
                ax.plot(k, [c[key] for c in e['cells']], 'o-', label=e['scene'])
                if key == 'time_ratio':
                    ax.plot([bench_2d.KAPPA_MIN[-1]], [e['thesis_time_ratio_18']], 'x', ms=8,
                            label=f'{e["scene"]} (thesis)')
            if log:
                ax.set_yscale('log')
            ax.set_xlabel('kappa_min [1/m]')
            ax.set_ylabel(f'{title} / mean at kappa_min = 0')
            ax.set_title(f'Fig. {name[3:7].replace("_", ".")}: {title} ratio')
            ax.legend(fontsize=8)
            save(fig, name)
    if 'replanning_3d' in sections:
        fig, ax = plt.subplots(figsize=(6, 4))
        cells = sections['replanning_3d']['cells'][:-1]
        times = np.concatenate([np.array(c['runs']['time_s']) * 1e3 for c in cells])
        bins = np.geomspace(times.min() * 0.9, times.max() * 1.1, 40)  # a long tail
        for c in cells:
            ax.hist(np.array(c['runs']['time_s']) * 1e3, bins=bins, histtype='step', lw=1.5,
                    label=c['scene'])
        ax.set_xscale('log')
        ax.set_xlabel('replanning time [ms]')
        ax.set_ylabel('poses')
        ax.set_title('ST-IRRT replanning, target 3-6 cm ahead')
        ax.legend(fontsize=8)
        save(fig, 'replan_3d.png')
    if 'plan_budget' in sections:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        bench_plans.figure_plan_budget(sections['plan_budget'], ax)
        save(fig, 'plan_budget.png')
    return written


def write_outputs(results: dict, out_dir: str | os.PathLike) -> list[Path]:
    """Write results.json, results.md and the figures to `out_dir`; return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / 'results.json', _json_safe(results))
    (out / 'results.md').write_text(render_markdown(results))
    return [out / 'results.json', out / 'results.md'] + write_figures(results, out)


# --- Command line ------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering bench` to `parser`."""
    parser.add_argument('--suite', choices=('2d', '3d', 'all', 'soak', 'speed'), default='all',
                        help='which sections to run (default: all, the planning sections; '
                        'soak: --soak-runs consecutive ROS runs of --soak-scene; speed: '
                        'whole `run` against whole `simulate` of --soak-scene, 3 rounds)')
    parser.add_argument('--only', action='append', choices=KNOWN_SECTIONS, metavar='SECTION',
                        help='run just this section (repeatable; overrides --suite): '
                        + ', '.join(KNOWN_SECTIONS))
    parser.add_argument('--soak-runs', type=int_arg(1), default=20, metavar='N',
                        help='consecutive `needle-steering run`s of the soak (default: 20)')
    parser.add_argument('--soak-scene', default='biopsy-3d-7-moving', metavar='SCENE',
                        help='the scene of the soak (default: biopsy-3d-7-moving)')
    parser.add_argument('--quick', action='store_true',
                        help='divide the run counts by 10 (a smoke run, under a minute)')
    parser.add_argument('--out', default='out/bench', metavar='DIR',
                        help='directory of results.json, results.md and the figures')
    parser.add_argument('--seed', type=int_arg(0), default=0, help='base seed')
    parser.add_argument('--jobs', type=int_arg(1), default=min(2, os.cpu_count() or 1),
                        help='worker processes (default: 2)')
    parser.add_argument('--runs', type=int_arg(1),
                        help="runs of every cell instead of the thesis' counts")
    parser.add_argument('--table41-iterations', type=int_arg(1), metavar='K',
                        help='K of Table 4.1 (default: 10000 as the thesis; 1000 with --quick)')
    parser.add_argument('--iterations', type=int_arg(1), default=1000, metavar='K',
                        help='K of the single trees of Tables 4.2 and 4.3 (default: 1000)')
    parser.add_argument('--kappa18-runs', type=int_arg(1), metavar='N',
                        help='runs of the kappa_min = 18 1/m cells (default: as the others)')
    parser.add_argument('--replan-poses', type=int_arg(1), default=100, metavar='N',
                        help='replanning poses per 3D scene (default: 100)')
    parser.add_argument('--replan-budget', type=positive_float, metavar='S',
                        help='time budget of each replanning call [s] (default: none)')
    parser.add_argument('--budget-runs', type=int_arg(1), default=10, metavar='N',
                        help='seeds per budget of plan_budget (default: 10; budgets up to 10 s)')


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """Return the BenchConfig of parsed `bench` options."""
    if args.only:
        sections = tuple(s for s in KNOWN_SECTIONS if s in args.only)
    else:
        sections = {'2d': SECTIONS_2D, '3d': SECTIONS_3D, 'all': SECTIONS,
                    'soak': ('soak',), 'speed': ('speed',)}[args.suite]
    return BenchConfig(sections=sections, seed=args.seed, quick=args.quick, runs=args.runs,
                       jobs=args.jobs, table41_iterations=args.table41_iterations,
                       iterations=args.iterations, kappa18_runs=args.kappa18_runs,
                       replan_poses=args.replan_poses, replan_budget_s=args.replan_budget,
                       budget_runs=args.budget_runs,
                       soak_runs=args.soak_runs, soak_scene=args.soak_scene)


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering bench`; print the Markdown; return the exit code."""
    config = config_from_args(args)
    results = run_bench(config, progress=sys.stderr)
    print(render_markdown(results), end='', flush=True)
    try:
        paths = write_outputs(results, args.out)
    except OSError as exc:
        print(f'needle-steering bench: cannot write {args.out}: {exc}', file=sys.stderr)
        return 1
    print(f'bench: wrote {", ".join(map(str, paths))}', file=sys.stderr)
    failed = [name for name, s in results['sections'].items() if 'error' in s]
    if failed:
        print(f'needle-steering bench: failed sections: {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark suite as `python -m needle_steering.bench`."""
    parser = argparse.ArgumentParser(prog='needle-steering bench', description=__doc__.split(
        '\n')[1])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
