"""Tests of the parked final approach (core/intercept.py): the pass and the decisions."""

import numpy as np

from needle_steering.core.final_approach import HorizonError, Verdict
from needle_steering.core.intercept import intercepts, next_pass, Parking, Pass
from needle_steering.core.kinematics import make_pose
from needle_steering.core.target_motion import MotionPredictor

CENTRE = np.array([0.005, 0.0, 0.05])
AXIS = np.array([0.0, 0.003, 0.0])      # +-3 mm across a needle along +z


def _breathing(offset=(0.0, 0.0, 0.0), axis=AXIS, until=30.0):
    """Return a predictor of a target breathing along `axis` (5 s), centre `offset` off."""
    rng = np.random.default_rng(5)
    predictor = MotionPredictor()
    for t in np.arange(0.0, until, 0.04):
        point = CENTRE + np.array(offset) + np.array(axis) * np.sin(2.0 * np.pi * t / 5.0)
        predictor.add(float(t), point[None] + rng.normal(0.0, 2e-4, (1, 3)))
    return predictor


def test_the_pass_of_the_centre_is_found_inside_its_interval_only():
    tip = make_pose(np.eye(3), CENTRE)
    predictor = _breathing()
    # The target crosses its centre at 32.5 s (and 35 s).
    coming = next_pass(predictor, 0, tip, 32.0, 1.0)
    assert abs(coming.stamp - 32.5) <= 0.05 and coming.distance < 2.5e-4
    assert next_pass(predictor, 0, tip, 33.2, 1.0) is None      # at the far end of a breath
    # A tip 1 mm short along the needle sees the pass 1 mm ahead of it.
    short = make_pose(np.eye(3), CENTRE - [0.0, 0.0, 0.001])
    coming = next_pass(predictor, 0, short, 32.0, 1.0)
    assert abs(coming.along - 1e-3) < 2.5e-4 and coming.lateral < 2.5e-4
    # A tip 1.5 mm beyond a path at 45 degrees to the needle: closest at 1.1 mm, but the path
    # crosses the needle's line 1.5 mm behind the tip, which a retraction reaches.
    oblique = make_pose(np.eye(3), CENTRE)
    tilted = _breathing(axis=(0.0, 0.003, 0.003), offset=(0.0, 0.0, -0.0015))
    coming = next_pass(tilted, 0, oblique, 32.0, 1.0)
    assert coming.distance > 0.9e-3
    assert abs(coming.along + 1.5e-3) < 2.5e-4 and coming.lateral < 2.5e-4


def test_a_parked_approach_fires_at_a_close_pass_and_nudges_a_far_one():
    accept, nudge_min = 7.5e-4, 3e-4
    parking = Parking(still_from=10.0, lead=0.0)
    assert parking.step(9.0, False, None, accept, nudge_min, 3) == ('hold', 0.0)  # moving
    close = Pass(10.4, 2e-4, 1e-4, 1.7e-4)
    assert parking.step(10.0, False, close, accept, nudge_min, 3) == ('fire', 10.4)
    assert parking.step(11.0, True, None, accept, nudge_min, 3) == ('hold', 0.0)  # verifying
    # Verified 1.2 mm short along the needle: the tip moves on by that.
    parking.missed(Verdict(0, 10.4, False, 1.25e-3, False, 1.2e-3, 3e-4), accept, nudge_min)
    assert parking.passes == 1
    assert parking.step(12.0, False, None, accept, nudge_min, 3) == ('nudge', 1.2e-3)
    # Predicted to go by 1 mm sideways: no nudge, a pass counted; three are a miss.
    far = Pass(13.5, 1e-3, 0.0, 1e-3)
    assert parking.step(13.0, False, far, accept, nudge_min, 3) == ('hold', 0.0)
    assert parking.step(14.0, False, far, accept, nudge_min, 3) == ('hold', 0.0)
    assert parking.passes == 3 and parking.nudge == 0.0
    assert parking.step(15.0, False, None, accept, nudge_min, 3) == ('missed', 0.0)
    parking.reached = True
    assert parking.step(16.0, False, None, accept, nudge_min, 3) == ('reached', 0.0)


def test_a_target_that_stops_passing_ends_the_wait():
    parking = Parking(still_from=0.0, lead=0.0)
    steps = [parking.step(float(t), False, None, 7.5e-4, 3e-4, 3)[0] for t in range(14)]
    assert steps[:12] == ['hold'] * 12 and steps[-1] == 'missed'
    # The same 12 s at four updates a second (breaths pass every 2.5 s, whatever Delta).
    parking = Parking(still_from=0.0, lead=0.0)
    steps = [parking.step(0.25 * k, False, None, 7.5e-4, 3e-4, 3, 0.25)[0] for k in range(50)]
    assert steps[:48] == ['hold'] * 48 and steps[-1] == 'missed'


def _horizon(predictor, error):
    """Return the errors of predictions `error` [m] off the target's path, as measured."""
    horizon = HorizonError(0.2)
    for t in np.arange(5.0, 25.0, 0.5):
        seen = predictor.around(float(t), 0.2)
        horizon.predicted(float(t), seen + [error, 0.0, 0.0])
    horizon.resolve(predictor)
    return horizon


def test_only_breathing_targets_whose_predictions_err_are_intercepted():
    predictor = _breathing()
    assert not intercepts(3e-4, HorizonError(0.2), predictor, 0)    # nothing measured yet
    erring = _horizon(predictor, 1e-3)
    assert erring.count >= 20 and intercepts(3e-4, erring, predictor, 0)
    assert not intercepts(0.0, erring, predictor, 0)                # switched off
    assert not intercepts(3e-4, _horizon(predictor, 1e-4), predictor, 0)   # predicted well
    still, rng = MotionPredictor(), np.random.default_rng(6)
    for t in np.arange(0.0, 30.0, 0.04):
        still.add(float(t), CENTRE[None] + rng.normal(0.0, 2e-4, (1, 3)))
    assert not intercepts(3e-4, erring, still, 0)                   # not breathing
