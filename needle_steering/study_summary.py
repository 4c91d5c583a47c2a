"""
The summary and figures of a study (contracts/study.md), from the rows of its results.csv.

Per scene x world x strategy (a cell): runs, reach rate, targeting error mean / p95 / max,
insertion length mean, multi/sequential insertion ratio where both strategies ran, failures.
The targeting error of a run is the report's (topics.md) over the targets it reached; the
cell's mean is over every reached target of its runs, its p95 and max over the runs' largest
errors (95 % of the runs put every target they reached within the p95). The figures are the
realism ladder: the targeting error and the reach rate of each scene and strategy, world by
world in the order of the study file.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .core.plan import write_file_atomic

FIGURES = ('targeting-error.png', 'reach-rate.png')


def _completed(rows: list[dict]) -> list[dict]:
    return [r for r in rows if not r['error']]


def cell_stats(rows: list[dict], sequential: list[dict] | None = None) -> dict:
    """
    Return the statistics of one cell's rows.

    :param rows: the cell's rows (failed ones included)
    :param sequential: the rows of the same scene and world run with 'sequential', when this
        cell is 'multi': the insertion ratio is taken per seed both completed
    """
    done = _completed(rows)
    targets = sum(r['targets'] for r in done)
    reached = sum(r['reached'] for r in done)
    hit = [r for r in done if r['reached']]
    run_max = np.array([r['error_max_m'] for r in hit], dtype=float)
    ratio = None
    if sequential is not None:
        by_seed = {r['seed']: r['insertion_length_m'] for r in _completed(sequential)}
        ratios = [r['insertion_length_m'] / by_seed[r['seed']] for r in done
                  if by_seed.get(r['seed'])]
        ratio = (float(np.mean(ratios)), len(ratios)) if ratios else None
    return {
        'runs': len(rows), 'completed': len(done), 'failures': len(rows) - len(done),
        'targets': targets, 'reached': reached,
        'reach_rate': reached / targets if targets else None,
        'error_mean_m': (sum(r['error_mean_m'] * r['reached'] for r in hit) / reached
                         if reached else None),
        'error_p95_m': float(np.percentile(run_max, 95.0)) if len(run_max) else None,
        'error_max_m': float(run_max.max()) if len(run_max) else None,
        'insertion_mean_m': (float(np.mean([r['insertion_length_m'] for r in done]))
                             if done else None),
        'retries': sum(r['retries'] or 0 for r in done),
        'ratio': ratio,
    }


def cells(study, rows: Mapping[tuple, dict]) -> list[tuple[str, str, str, dict]]:
    """Return (scene, world, strategy, stats) per cell, in the study file's order."""
    out = []
    for scene in study.scenes:
        for world in study.worlds:
            for strategy in study.strategies:
                def pick(s: str) -> list[dict]:
                    return [rows[k] for k in ((scene.name, world, s, seed)
                                              for seed in study.seeds) if k in rows]
                sequential = (pick('sequential') if strategy == 'multi'
                              and 'sequential' in study.strategies else None)
                out.append((scene.name, world, strategy, cell_stats(pick(strategy), sequential)))
    return out


def _mm(value: float | None) -> str:
    return '–' if value is None else f'{value * 1e3:.3f}'


def format_summary(study, rows: Mapping[tuple, dict]) -> str:
    """Return summary.md."""
    seeds = study.seeds
    lines = [
        f'# Study {study.name}', '',
        f'{len(study.scenes)} scene(s) x {len(study.worlds)} world(s) x '
        f'{len(study.strategies)} strategies x {len(seeds)} seeds (seeds {seeds[0]}..'
        f'{seeds[-1]}), delta {study.delta:g} s; {len(rows)} of '
        f'{len(study.scenes) * len(study.worlds) * len(study.strategies) * len(seeds)} '
        f'runs in results.csv.', '',
        'Reach rate: targets reached over targets, completed runs. Targeting error (mm, '
        'topics.md): mean over every reached target; p95 and max over each run\'s largest '
        'error. Ratio: insertion length multi / sequential, mean over the seeds where both '
        'completed. Retries: `target_missed` events.', '',
        '| scene | world | strategy | runs | reach rate | error mean [mm] | error p95 [mm] | '
        'error max [mm] | insertion mean [cm] | multi/seq. ratio | retries | failures |',
        '|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|',
    ]
    for scene, world, strategy, s in cells(study, rows):
        rate = ('–' if s['reach_rate'] is None else
                f'{s["reach_rate"] * 100:.1f} % ({s["reached"]}/{s["targets"]})')
        ratio = '–' if s['ratio'] is None else f'{s["ratio"][0]:.3f} ({s["ratio"][1]})'
        length = '–' if s['insertion_mean_m'] is None else f'{s["insertion_mean_m"] * 100:.2f}'
        lines.append(f'| {scene} | {world} | {strategy} | {s["runs"]} | {rate} | '
                     f'{_mm(s["error_mean_m"])} | {_mm(s["error_p95_m"])} | '
                     f'{_mm(s["error_max_m"])} | {length} | {ratio} | {s["retries"]} | '
                     f'{s["failures"]} |')
    failed = [r for r in rows.values() if r['error']]
    if failed:
        lines += ['', f'## Failed runs ({len(failed)})', '']
        lines += [f'- {r["scene"]} / {r["world"]} / {r["strategy"]} / seed {r["seed"]}: '
                  f'{r["error"]}' for r in failed[:50]]
        if len(failed) > 50:
            lines.append(f'- ... and {len(failed) - 50} more (results.csv)')
    return '\n'.join(lines) + '\n'


def write_summary(path: Path, study, rows: Mapping[tuple, dict]) -> None:
    """Write summary.md whole or not at all."""
    write_file_atomic(path, lambda stream: stream.write(format_summary(study, rows)))


# --- Figures: the realism ladder -----------------------------------------------------------------

def _panels(fig, study):
    count = len(study.scenes)
    axes = fig.subplots(1, count, squeeze=False)[0]
    return axes


def _offsets(count: int, width: float = 0.8) -> np.ndarray:
    step = width / count
    return (np.arange(count) - (count - 1) / 2.0) * step


def write_figures(out: Path, study, rows: Mapping[tuple, dict]) -> list[Path]:
    """
    Draw the targeting error and the reach rate per world (the realism ladder); return files.

    One panel per scene, the worlds along x in the study's order, one colour per strategy.
    Nothing is drawn while no run of the study has completed.
    """
    if not any(not r['error'] for r in rows.values()):
        return []
    from matplotlib import rc_context
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from .figure_style import DPI, PALETTE, save_png_atomic, STYLE

    worlds, strategies = study.worlds, study.strategies
    offsets = _offsets(len(strategies))
    box_width = 0.7 / len(strategies)
    legend = [Patch(facecolor=PALETTE[k], label=s) for k, s in enumerate(strategies)]
    size = (max(4.0, 2.2 + 1.6 * len(worlds)) * len(study.scenes), 3.4)
    paths = [out / name for name in FIGURES]
    with rc_context(STYLE):
        error_fig = Figure(figsize=size, dpi=DPI, layout='constrained')
        rate_fig = Figure(figsize=size, dpi=DPI, layout='constrained')
        for ax_e, ax_r, scene in zip(_panels(error_fig, study), _panels(rate_fig, study),
                                     study.scenes):
            for k, strategy in enumerate(strategies):
                color = PALETTE[k % len(PALETTE)]
                for w, world in enumerate(worlds):
                    cell = [rows[key] for key in ((scene.name, world, strategy, seed)
                                                  for seed in study.seeds) if key in rows]
                    done = _completed(cell)
                    errors = [r['error_mean_m'] * 1e3 for r in done if r['reached']]
                    x = w + offsets[k]
                    if errors:
                        ax_e.boxplot([errors], positions=[x], widths=box_width,
                                     patch_artist=True, manage_ticks=False,
                                     boxprops={'facecolor': color, 'alpha': 0.55},
                                     medianprops={'color': 'black'},
                                     flierprops={'markersize': 2.5})
                    stats = cell_stats(cell)
                    if stats['reach_rate'] is not None:
                        ax_r.bar(x, stats['reach_rate'] * 100.0, width=box_width, color=color)
                        ax_r.text(x, stats['reach_rate'] * 100.0 + 1.0,
                                  f'{stats["reach_rate"] * 100:.0f}', ha='center',
                                  va='bottom', fontsize=6)
            ax_e.axhline(scene.target_radius * 1e3, color='0.4', lw=0.8, ls='--')
            ax_e.text(len(worlds) - 0.5, scene.target_radius * 1e3, 'target radius',
                      ha='right', va='bottom', fontsize=6.5, color='0.35')
            for ax in (ax_e, ax_r):
                ax.set_xticks(range(len(worlds)), worlds)
                ax.set_xlim(-0.5, len(worlds) - 0.5)
                ax.set_xlabel('world')
                ax.set_title(scene.name)
            ax_e.set_ylim(bottom=0.0)
            ax_e.set_ylabel('targeting error per run, mean [mm]')
            ax_r.set_ylim(0.0, 108.0)
            ax_r.set_ylabel('targets reached [%]')
        for fig, what in ((error_fig, 'targeting error'), (rate_fig, 'reach rate')):
            fig.legend(handles=legend, loc='outside lower center', fontsize=7, frameon=False,
                       ncols=len(strategies))
            fig.suptitle(f'{study.name}: {what} per world, {len(study.seeds)} seeds',
                         fontsize=9)
        save_png_atomic(error_fig, [], paths[0])
        save_png_atomic(rate_fig, [], paths[1])
    return paths
