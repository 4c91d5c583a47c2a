"""The controller's duty-cycle relation and its online learner (core/duty_cycle.py)."""

import numpy as np
import pytest

from needle_steering.core.duty_cycle import DutyCycleLearner, DutyCycleModel


def test_model_inverts_itself():
    model = DutyCycleModel(1.3)
    alpha = model.alpha_for(7.0, 20.0)
    assert float(20.0 * model.bend(alpha)) == pytest.approx(7.0)
    # The still phases bend harder, so that the interval's mean is kappa_max (1 - alpha)^p.
    assert model.still_curvature(alpha, 20.0) * (1.0 - alpha) == pytest.approx(7.0)
    assert DutyCycleModel().alpha_for(5.0, 20.0) == pytest.approx(0.75)   # eq. 3.16
    assert model.still_curvature(1.0, 20.0) == 0.0


@pytest.mark.parametrize('power', [1.0, 1.2, 1.5])
def test_learner_recovers_the_power_from_noisy_fits(power):
    rng = np.random.default_rng(3)
    learner = DutyCycleLearner()
    kappa0 = 18.0
    for _ in range(40):
        alphas = np.full(6, rng.uniform(0.0, 0.7))
        # A fit under the current model sees kappa0 (1 - a)^p / (1 - a)^p_hat, 5 % noise.
        bend = (1.0 - alphas[0]) ** power
        seen = kappa0 * bend / float(learner.model.bend(alphas[0]))
        seen *= 1.0 + 0.05 * rng.standard_normal()
        learner.add(alphas, np.ones(6), seen, (0.05 * seen) ** 2)
    assert learner.model.power == pytest.approx(power, abs=0.1)
    assert learner.power_std < 0.1


def test_learner_keeps_the_linear_model_without_spread_of_duty_cycles():
    learner = DutyCycleLearner()
    for k in range(30):
        learner.add(np.full(6, 0.4), np.ones(6), 14.0 * (1.0 + 0.01 * (-1) ** k), 0.5)
    assert learner.model.power == 1.0
