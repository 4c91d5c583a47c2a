"""
The plan of a lockstep run: the nodes' parameters and the steps of its simulated clock.

The clock steps by the largest period that divides the replanning interval and the period
of every gate that does not catch up (ros/graph.py: a gate is the topic a timer-driven node
publishes at each tick, stamped with it); a gate that catches up (the device's truth, the
tracker's samples) is checked at every step for its newest tick. With the shipped nodes that
is one replanning interval at full speed, after a first step of one tracker period; a paced
run (`--speed`) steps at every gate's period. The orchestrator drives the clock by this plan
(orchestrator.ClosedLoopRun._drive); a stand-in node under test reads it too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
import math
from pathlib import Path

import yaml

from .cmdline import BadInput, config_file
from .ros.graph import NodeSpec

NS_PER_S = 10**9


def default_params_file() -> Path:
    """Return config/needle_steering.yaml of the source tree, else of the installed share."""
    return config_file('needle_steering.yaml')


def load_params_file(path: Path | str) -> dict:
    """
    Return a ROS 2 parameters file as a mapping (node pattern -> {'ros__parameters': ...}).

    :raises BadInput: a missing or unreadable file, or one that is not such a mapping
    """
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding='utf8'))
    except OSError as exc:
        raise BadInput(f'--params {path}: {exc.strerror or exc}') from None
    except yaml.YAMLError as exc:
        raise BadInput(f'--params {path}: not YAML ({type(exc).__name__})') from None
    if not isinstance(doc, dict) or not all(
            isinstance(block, dict) and isinstance(block.get('ros__parameters', {}), dict)
            for block in doc.values()):
        raise BadInput(f'--params {path}: expected node blocks with ros__parameters')
    return doc


def node_parameters(params: Mapping, node_name: str) -> dict:
    """
    Return the parameters a parameters file gives one node (wildcard blocks first).

    Matches `/**`, `/**/NAME`, `NAME` and `/NAME`, the forms a node without namespace takes.
    """
    merged: dict = {}
    for pattern in ('/**', f'/**/{node_name}', node_name, f'/{node_name}'):
        merged.update((params.get(pattern) or {}).get('ros__parameters', {}) or {})
    return merged


def seconds_to_ns(seconds: float) -> int:
    """Return [s] as whole [ns] (periods such as 0.04 s are exact in ns)."""
    return round(float(seconds) * NS_PER_S)


def clock_step_ns(periods_s: Sequence[float]) -> int:
    """
    Return the largest clock step [ns] that divides every timer period.

    A step above a period, or one not dividing it, silently lowers that timer's rate
    (ros-from-pypi.md), so the step is the greatest common divisor of the periods in ns.
    """
    step = 0
    for period in periods_s:
        ns = seconds_to_ns(period)
        if ns <= 0:
            raise ValueError(f'timer period {period!r} s is not positive')
        step = math.gcd(step, ns)
    if step == 0:
        raise ValueError('no timer periods')
    return step


@dataclass(frozen=True)
class TimerPlan:
    """The clock step, the replanning interval and each gate's period and stamp offset [ns]."""

    step_ns: int
    gate_periods_ns: dict[str, int]
    delta_s: float
    gate_ahead_ns: dict[str, int] = field(default_factory=dict)
    first_step_ns: int = 0

    def next_ns(self, t_ns: int, fine: bool = False) -> int:
        """
        Return the clock's time after `t_ns` [ns]: one first_step_ns from 0, then steps.

        :param fine: step first_step_ns instead (the finest gate period: a node's fallback
            timer fires at its time, not at the next interval)
        """
        if (fine or t_ns == 0) and 0 < self.first_step_ns < self.step_ns:
            return (t_ns // self.first_step_ns + 1) * self.first_step_ns
        return (t_ns // self.step_ns + 1) * self.step_ns

    def gate_ticks(self, specs: Sequence[NodeSpec]) -> dict[str, int]:
        """Return each gate's tick before its first one [ns] (-period without a tick at 0)."""
        first = {s.gate.topic: s.gate.at_zero for s in specs if s.gate is not None}
        return {topic: -1 if first.get(topic, True) else 0
                for topic in self.gate_periods_ns}


def timer_plan(scene, params: Mapping, delta_s: float | None,
               specs: Sequence[NodeSpec], coarse: bool = True) -> TimerPlan:
    """
    Return the clock step and the gate periods of a run.

    The step divides the replanning interval and the period of every gate that does not catch
    up; a gate that catches up is checked at every step (for its newest tick by then). With
    the shipped nodes every gate but the replanner's and the estimator's catches up, so the
    step is the replanning interval: 25 times fewer steps than one per tracker period, each
    step's samples going out together (exact all the same: every node orders by stamps).
    `coarse=False` (a paced run, watched live) steps at every gate's period instead.

    :param scene: the run's scene (its tracking rate)
    :param params: the parameters file (load_params_file)
    :param delta_s: the replanning interval [s]; None: the replanner's `delta` in `params`
        (default 1 s)
    """
    if delta_s is None:
        delta_s = float(node_parameters(params, 'replanner').get('delta', 1.0))
    periods, strict = {}, [float(delta_s)]
    for spec in specs:
        gate = spec.gate
        if gate is None:
            continue
        if gate.period == 'tracking':
            period = 1.0 / float(scene.tracking.rate_hz)
        elif gate.period == 'delta':
            period = float(delta_s)
        else:
            period = float(node_parameters(params, spec.name).get(gate.period, gate.default_s))
            if period <= 0.0:  # 0: the node's default, the tracking period
                period = 1.0 / float(scene.tracking.rate_hz)
        periods[gate.topic] = period
        if not gate.catches_up:
            strict.append(period)
    fine = clock_step_ns(strict + list(periods.values()))
    step = clock_step_ns(strict) if coarse else fine
    ahead = {s.gate.topic: seconds_to_ns(delta_s) for s in specs
             if s.gate is not None and s.gate.ahead}
    # Time 0 is no jump of a node's clock: the nodes handle their ticks at 0 at the first
    # step, which must come before the first interval begins (its command is due by then).
    return TimerPlan(step, {topic: seconds_to_ns(p) for topic, p in periods.items()},
                     float(delta_s), ahead, fine)
