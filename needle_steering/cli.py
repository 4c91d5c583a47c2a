"""
The `needle-steering` command line (docs/cli.md).

Exit codes: 0 success, 2 bad input (one line naming what is wrong, nothing written),
1 a failure of the run itself.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import sys

from .cmdline import (BadInput, check_output, EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK,
                      positive_float, resolve_scene, RunFailure)


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line (no usage dump) and exit 2."""

    def error(self, message: str) -> None:  # noqa: D102 (argparse API)
        self.exit(EXIT_BAD_INPUT, f'{self.prog}: error: {message}\n')


def _load_scene(path: str):
    from .core.scene_yaml import load_scene
    return load_scene(resolve_scene(path))


def cmd_plan(args: argparse.Namespace) -> int:
    """Plan a scene preoperatively and write the plan (and its figure)."""
    from .core.multi_target import default_config, plan_scene
    from .core.plan import write_plan
    check_output(args.output, '-o')
    check_output(args.plot, '--plot')
    scene = _load_scene(args.scene)
    strategy = 'multi' if args.strategy == 'multi' else 'sequential'
    config = default_config(scene)
    if args.kappa_min:
        if not 0.0 <= args.kappa_min <= scene.kappa0:
            raise BadInput(f'--kappa-min {args.kappa_min}: expected 0 <= kappa_min <= kappa0 '
                           f'({scene.kappa0} 1/m)')
        config = replace(config, kappa_min=args.kappa_min)
    if args.budget is not None:
        config = config.with_budget(args.budget)
    plan = plan_scene(scene, strategy, config, seed=args.seed)
    reached = plan.reached
    print(f'scene {scene.name} ({scene.dimension}D), strategy {plan.strategy}, seed {args.seed}')
    print(f'reached {len(reached)}/{len(scene.targets)} targets in order: {" ".join(reached)}')
    if plan.unreached:
        print(f'unreachable (set aside): {" ".join(plan.unreached)}')
    print(f'insertion length {plan.insertion_length * 100:.2f} cm '
          f'({plan.insertion_length:.5f} m), {len(plan.segments)} segments')
    print(f'planning time {plan.planning_time_s * 1e3:.1f} ms')
    if args.output:
        write_plan(plan, args.output)
        print(f'plan written to {args.output}')
    if args.plot:
        from .plotting import plot_plan
        plot_plan(plan, scene, args.plot)
        print(f'figure written to {args.plot}')
    return EXIT_OK


# The subcommands after `plan`: (name, help, module). Only the chosen one's module is imported
# (build_parser): `run` starts its node processes ~0.5 s sooner without bench, study, ...
_COMMANDS = (
    ('bench', 'the benchmark suite (thesis tables and figures)', 'bench'),
    ('simulate', 'closed-loop runs in one process (Monte Carlo)', 'simulate'),
    ('report', 'state what happened in a recorded bag (docs/topics.md)', 'report_cli'),
    ('run', 'the closed loop as ROS 2 node processes, recorded to a bag', 'run_cli'),
    ('replay', 'publish a recorded bag again, on its own clock', 'replay'),
    ('study', 'many closed-loop runs on a (local or remote) Dask cluster', 'study'),
    ('compare', 'compare two bags topic by topic (integration tests)', 'compare'),
)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """
    Return the argument parser of every subcommand.

    :param command: the subcommand given; only its options are built (every command is
        still listed). None: all of them.
    """
    import importlib
    parser = _Parser(prog='needle-steering',
                     description='Bevel-tip needle steering: planning, closed loop, bags.')
    sub = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)
    p = sub.add_parser('plan', help='preoperative plan of a scene (2D or 3D), as docs/plan.md')
    p.add_argument('scene', help='scene YAML file (docs/scene.md)')
    p.add_argument('--strategy', choices=['multi', 'sequential'], default='multi',
                   help='multi-target tree (MT-RRT) or one insertion per target')
    p.add_argument('--seed', type=int, default=0, help='random seed (same seed, same plan)')
    p.add_argument('-o', '--output', metavar='PLAN.json', help='write the plan as JSON')
    p.add_argument('--plot', metavar='FILE.png', help='draw the plan')
    p.add_argument('--kappa-min', type=float, default=0.0, metavar='K',
                   help='lower bound on path curvature [1/m] (thesis 4.4); 0 = duty cycling')
    p.add_argument('--budget', type=positive_float, metavar='SECONDS',
                   help='anytime multi-target search: keep improving the plan for this long '
                   'and write the shortest found (wall time: not repeatable); default: one '
                   'round, the same plan for a seed')
    p.set_defaults(func=cmd_plan)
    for name, text, module_name in _COMMANDS:
        r = sub.add_parser(name, help=text)
        if command is None or command == name:
            module = importlib.import_module(f'.{module_name}', __package__)
            module.add_arguments(r)
            r.set_defaults(func=module.run)
    return parser


def _command(argv: list[str]) -> str | None:
    """Return the subcommand named in argv if it is one, else None (e.g. --help first)."""
    first = next((a for a in argv if not a.startswith('-')), None)
    return first if first in {name for name, _, _ in _COMMANDS} | {'plan'} else None


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    from .core.scene import SceneError
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, BadInput) as exc:
        print(f'needle-steering {args.command}: error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunFailure as exc:
        print(f'needle-steering {args.command}: {exc}', file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print(f'needle-steering {args.command}: interrupted', file=sys.stderr)
        return EXIT_FAILURE


if __name__ == '__main__':
    # Run as `python -m needle_steering.cli`, this file is __main__ while the subcommands
    # raise the BadInput and RunFailure of needle_steering.cli: use that module's main.
    from needle_steering.cli import main as package_main
    sys.exit(package_main())
