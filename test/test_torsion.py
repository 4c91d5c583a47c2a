"""The controller's torsion model and observer (core/torsion.py) against a shaft with play."""

import math

import numpy as np
import pytest

from needle_steering.core.torsion import bending_roll_error, DEG_PER_CM, TorsionObserver


class _Shaft:
    """A true shaft: the tip follows the base with play beta * depth; spins saturate it."""

    def __init__(self, beta: float) -> None:
        self.beta, self.base, self.tip = beta, 0.0, 0.0

    def rotate(self, x: float, depth: float, spinning: bool) -> None:
        b = self.beta * depth
        self.base += x
        lag = self.base - self.tip
        if spinning or lag > b:
            self.tip = self.base - b
        elif lag < -b:
            self.tip = self.base + b


@pytest.mark.parametrize('beta_deg_per_cm', [0.0, 1.5, 4.0])
def test_observer_learns_the_play_and_its_commands_turn_the_tip_as_asked(beta_deg_per_cm):
    rng = np.random.default_rng(7)
    truth = _Shaft(beta_deg_per_cm * DEG_PER_CM)
    observer = TorsionObserver()
    model_tip = 0.0
    depth = 0.0
    errors = []
    for k in range(60):
        # In and out between 1 and 9 cm, as a multi-target procedure goes.
        depth = 0.01 + 0.08 * abs(math.sin(0.15 * k))
        wanted = rng.normal(0.0, 0.3)
        spinning = bool(rng.random() < 0.7)
        x = observer.base_rotation(wanted, spinning, depth)
        truth.rotate(x, depth, spinning)
        model_tip += wanted
        error = truth.tip - model_tip
        errors.append(error)
        before = observer.offset(depth)
        observer.observe(error + rng.normal(0.0, math.radians(3.0)), math.radians(3.0) ** 2,
                         depth, observer.sigma)
        model_tip += observer.offset(depth) - before
    assert observer.beta == pytest.approx(beta_deg_per_cm * DEG_PER_CM, abs=0.4 * DEG_PER_CM)
    assert np.sqrt(np.mean(np.square(errors[-20:]))) <= math.radians(6.0)


def test_bending_roll_error_reads_the_bevel_direction_from_the_axes():
    # A frame whose roll is off by 20 deg: the axis turns toward -y of the true frame.
    error = math.radians(20.0)
    s = np.linspace(0.0, 0.005, 25)
    kappa = 12.0
    direction = np.array([math.sin(error), -math.cos(error)])
    lateral = np.outer(kappa * s, direction)
    axes = np.column_stack([lateral, np.ones_like(s)])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    e, variance, turn = bending_roll_error(axes, s, np.eye(4), math.radians(1.0))
    assert e == pytest.approx(error, abs=1e-3)
    assert turn == pytest.approx(kappa * 0.005, rel=1e-2)
    # Line-fit slope variance over the squared bend: sigma^2 / sum (s - mean)^2 / kappa^2.
    expected = math.radians(1.0) ** 2 / float(np.sum((s - s.mean()) ** 2)) / kappa ** 2
    assert variance == pytest.approx(expected, rel=0.05)
