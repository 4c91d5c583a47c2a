"""The final approach's parts: the error of the predictions it aims at, the reach verdicts."""

import math

import numpy as np
import pytest

from needle_steering.core.final_approach import HorizonError, ReachVerifier
from needle_steering.core.procedure import ProcedureConfig
from needle_steering.core.target_motion import MotionPredictor


def _breathing(t, jitter=0.0, rng=None):
    """Return a point breathing +-3 mm along y every 5 s (its phase wandering by `jitter`)."""
    drift = 0.0 if rng is None else np.cumsum(rng.normal(0.0, jitter, t.size))
    return np.stack([np.zeros_like(t), 0.003 * np.sin(2.0 * np.pi * t / 5.0 + drift),
                     0.05 + np.zeros_like(t)], axis=1)


def _horizon_rms(points, stamps, noise, rng):
    predictor = MotionPredictor(phase_cycles=0.8)
    horizon = HorizonError(0.2)
    for t, p in zip(stamps, points):
        predictor.add(float(t), (p + rng.normal(0.0, noise, 3))[None])
        if abs(t - round(t)) < 1e-9 and t >= 15.0:     # once per interval, as the procedure
            horizon.resolve(predictor)
            horizon.predicted(t + 2.0, predictor.predict(t + 2.0))
    return horizon


def test_horizon_error_is_small_for_periodic_motion_and_large_when_it_varies():
    rng = np.random.default_rng(3)
    stamps = np.arange(0, 60 * 25 + 1) / 25.0
    periodic = _horizon_rms(_breathing(stamps), stamps, 2e-4, rng)
    assert periodic.count > 30
    assert periodic.rms() < 2e-4
    # The phase wanders by some 0.4 rad per breath: 2 s ahead is off by about a millimetre.
    varying = _horizon_rms(_breathing(stamps, 0.02, rng), stamps, 2e-4, rng)
    assert varying.count > 30
    assert varying.rms() > 3.0 * periodic.rms()


def test_horizon_error_is_zero_before_anything_was_seen():
    horizon = HorizonError(0.2)
    horizon.predicted(5.0, np.zeros((1, 3)))
    horizon.resolve(MotionPredictor())
    assert horizon.count == 0 and horizon.rms() == 0.0


def _still_target() -> tuple:
    """Return a verifier (default reach fraction) and a target seen still at 5 cm for 2.4 s."""
    verifier = ReachVerifier(0.001, ProcedureConfig().reach_fraction, 0.2, 1.0, 1, 1.5e-4, 0.004)
    predictor = MotionPredictor('constant')
    target = np.array([0.0, 0.0, 0.05])
    for k in range(60):
        predictor.add(k / 25.0, target[None])
    return verifier, predictor, target


def test_reach_verifier_declares_reached_within_the_fraction_and_learns_the_lead():
    verifier, predictor, target = _still_target()
    tip = np.eye(4)
    tip[:3, 3] = target - [0.0, 0.0, 0.0005]          # 0.5 mm short along the needle
    verifier.expect(0, 1.0, True, 0.0)
    assert verifier.verify(0.9, tip, predictor) == []  # not at its end yet
    verdict, = verifier.verify(1.0, tip, predictor)
    assert verdict.reached and verdict.error == pytest.approx(5e-4)
    # The shortfall along the needle is the lead the next approaches take.
    assert verifier.lead() == pytest.approx(5e-4)
    tip[:3, 3] = target - [0.0015, 0.0, 0.0]           # 1.5 mm aside: missed
    verifier.expect(0, 2.0, False, verifier.lead())
    verdict, = verifier.verify(2.0, tip, predictor)
    assert not verdict.reached and verdict.error == pytest.approx(1.5e-3)
    assert verifier.take_back(2.0) is None and not verifier.pending
    assert math.isfinite(verifier.lead())


def test_a_miss_far_along_the_needle_but_close_sideways_teaches_the_lead():
    # A target pushed 2.2 mm ahead: the miss is beyond two radii, but all of it is along
    # the needle; a far miss sideways teaches nothing.
    verifier, predictor, target = _still_target()
    tip = np.eye(4)
    tip[:3, 3] = target - [0.003, 0.0, 0.0]            # 3 mm aside
    verifier.expect(0, 1.0, True, 0.0)
    verdict, = verifier.verify(1.0, tip, predictor)
    assert not verdict.reached and verifier.lead() == 0.0
    tip[:3, 3] = target - [0.0003, 0.0, 0.0022]        # 2.2 mm short, 0.3 mm aside
    verifier.expect(0, 2.0, True, 0.0)
    verdict, = verifier.verify(2.0, tip, predictor)
    assert not verdict.reached and verdict.error > 0.002
    assert verifier.lead() == pytest.approx(0.0022)
