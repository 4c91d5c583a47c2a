"""The device's encoder readings give back what it executed: core.encoders (issue 10)."""

import numpy as np
import pytest

from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.encoders import (encoder_readings, executed_interval,
                                           forward_travel)
from needle_steering.core.kinematics import interval_profile
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.scene_yaml import parse_scene

NS = 10**9
SCENE = parse_scene({
    'name': 'encoders', 'dimension': 3,
    'workspace': {'min': [-0.02, -0.02, 0.0], 'max': [0.02, 0.02, 0.02]},
    'entry': {'position': [0.0, 0.0, 0.0]}, 'needle': {'kappa0': 20.0},
    'target_radius': 0.001, 'targets': [{'name': 'T1', 'position': [0.0, 0.0, 0.01]}],
    'tracking': {'rate_hz': 25, 'position_noise': 0.0}})


def _schedule(cmd):
    """Return the phases of an insertion with their starts in whole ns, as a command has them."""
    phases = interval_profile(cmd.length, cmd.alpha, cmd.phi, cmd.duration)
    starts = np.concatenate([[0], np.cumsum([round(p.duration * NS) for p in phases])])
    return list(zip(starts[:-1].tolist(), phases))


def _run(commands, max_speed=0.02):
    sim = NeedleInTissue(SCENE, np.random.default_rng(1), None, max_speed)
    readings, angle, out = [], 0.0, []
    for cmd in commands:
        depth = sim.depth
        applied = sim.execute(cmd)
        t0 = round(cmd.stamp * NS)
        new, angle = encoder_readings(t0, NS, depth, angle, applied.kind, applied.phi,
                                      sim.motion, _schedule(cmd) if cmd.kind == 'insert' else [])
        readings += new
        out.append(applied)
    return readings, out


def test_the_readings_are_the_executed_motion():
    commands = [IntervalCommand(0.0, 1.0, 'insert', 0.004, 0.7, 0.3, 0),
                IntervalCommand(1.0, 1.0, 'insert', 0.004, -0.2, 0.0, 1),
                IntervalCommand(2.0, 1.0, 'insert', 0.004, 2.0, 1.0, 2),
                IntervalCommand(3.0, 1.0, 'hold', seq=3),
                IntervalCommand(4.0, 1.0, 'retract', 0.003, seq=4),
                IntervalCommand(5.0, 1.0, 'insert', 0.004, 0.1, 0.5, 2),     # old seq: refused
                IntervalCommand(6.0, 1.0, 'insert', 0.009, 0.0, 0.4, 6),     # over the speed
                IntervalCommand(7.0, 1.0, 'insert', 0.008, 0.0, 0.6, 7)]     # leaves the box
    readings, applied = _run(commands, max_speed=0.006)
    assert applied[5].kind == 'hold' and applied[6].length == pytest.approx(0.006)
    assert applied[7].length < 0.0059  # stopped at the workspace's z = 20 mm
    for cmd, truth in zip(commands, applied):
        start = round(cmd.stamp * NS)
        got = executed_interval(readings, start, start + NS)
        assert got.kind == truth.kind, cmd
        # To the stamps' 1 ns (a stop inside an interval): 0.006 m/s * 1 ns.
        assert got.length == pytest.approx(truth.length, abs=1e-11), cmd
        assert got.depth == pytest.approx(truth.depth, abs=1e-11), cmd
        assert got.phi == pytest.approx(truth.phi, abs=1e-9), cmd
        if truth.kind == 'insert' and truth.length == pytest.approx(cmd.length):
            assert got.alpha == pytest.approx(truth.alpha, abs=1e-8), cmd
    # Where the workspace stopped it: a reading there, velocities zero from then on.
    assert readings[-1][3:] == (0.0, 0.0) and 7 * NS < readings[-1][0] < 8 * NS


def test_no_reading_at_the_start_is_no_interval():
    readings, _ = _run([IntervalCommand(0.0, 1.0, 'hold', seq=0)])
    assert executed_interval(readings, NS, 2 * NS) is None


def test_forward_travel_is_the_simulations_cut():
    """Insertions, a retraction and a re-insertion: the encoders' forward travel is the cut."""
    commands = [IntervalCommand(0.0, 1.0, 'insert', 0.004, 0.7, 0.3, 0),
                IntervalCommand(1.0, 1.0, 'retract', 0.003, seq=1),
                IntervalCommand(2.0, 1.0, 'insert', 0.005, -0.2, 0.5, 2),
                IntervalCommand(3.0, 1.0, 'hold', seq=3)]
    readings, _ = _run(commands)
    sim = NeedleInTissue(SCENE, np.random.default_rng(1), None, 0.02)
    for cmd in commands:
        sim.execute(cmd)
    assert forward_travel(readings) == pytest.approx(sim.insertion_length, abs=1e-12)
    assert sim.insertion_length == pytest.approx(0.009)


def test_forward_travel_turns_between_samples_and_runs_to_the_end():
    """A turn between two 1 s samples is counted; the last velocity runs until the end."""
    readings = [(0, 0.0, 0.0, 0.001, 0.0), (1_500_000_000, 0.0015, 0.0, -0.001, 0.0),
                (2_000_000_000, 0.001, 0.0, 0.002, 0.0)]
    assert forward_travel(readings) == pytest.approx(0.0015, abs=1e-15)
    assert forward_travel(readings, 3 * NS) == pytest.approx(0.0035, abs=1e-15)
    assert forward_travel([]) == 0.0
