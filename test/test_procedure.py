"""Tests of the replanning procedure (core/procedure.py), driven through its messages."""

import math

import numpy as np
import pytest

from needle_steering.core.datatypes import AnatomyMeasurement, IntervalCommand, TipMeasurement
from needle_steering.core.kinematics import arc_transform, make_pose, rot_x
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.procedure import MotionPredictor, ProcedureConfig, ReplanningProcedure
from needle_steering.core.scene_yaml import parse_scene
from needle_steering.core.steering_law import turn_then_straight


def _scene(targets=((0.004, -0.003, 0.03),), entry_direction=None, obstacles=()):
    doc = {
        'name': 'procedure-test', 'dimension': 3,
        'workspace': {'min': [-0.03, -0.03, 0.0], 'max': [0.03, 0.03, 0.06]},
        'entry': {'position': [0.0, 0.0, 0.0]},
        'needle': {'kappa0': 20.0},
        'safety_margin': 0.0005,
        'targets': [{'name': f'T{i + 1}', 'position': list(p)} for i, p in enumerate(targets)],
        'obstacles': list(obstacles),
        'tracking': {'rate_hz': 25, 'position_noise': 0.0002},
    }
    if entry_direction is not None:
        doc['entry']['direction'] = list(entry_direction)
    return parse_scene(doc)


def _anatomy(scene, stamp):
    return AnatomyMeasurement(stamp, scene.target_positions(stamp),
                              tuple(o.at(stamp) for o in scene.obstacles))


def _start(scene, **kwargs):
    # Static targets: no need to watch them move first.
    procedure = ReplanningProcedure(scene, rng=np.random.default_rng(3),
                                    config=ProcedureConfig(warmup_s=0.0), **kwargs)
    tip = TipMeasurement(0.0, make_pose(np.eye(3), scene.entry_position))
    command, events = procedure.update(0.0, tip, _anatomy(scene, 0.0), scene.kappa0, None)
    return procedure, command, events


def test_first_command_inserts_from_the_entry_after_aiming():
    scene = _scene()
    procedure, command, events = _start(scene)
    assert command.kind == 'insert' and command.seq == 1
    assert command.stamp == 1.0 and command.duration == 1.0     # for the interval after this
    assert 0.8 * 0.005 <= command.length <= 1.5 * 0.005
    assert 0.0 <= command.alpha <= 1.0
    aims = [e for e in events if e.event == 'entry_aim']
    assert len(aims) == 1 and aims[0].stamp == 1.0
    rotation = np.array(aims[0].extra['rotation'])
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    # The needle is pointed roughly at the target (the planner's R0, thesis 5.2).
    direction = scene.targets[0].position / np.linalg.norm(scene.targets[0].position)
    assert rotation[:, 2] @ direction > math.cos(math.radians(45.0))
    assert procedure.planned_path().shape[1] == 3
    assert np.linalg.norm(procedure.planned_path()[-1] - scene.targets[0].position) < 1e-3


def test_fixed_entry_direction_needs_no_aim():
    scene = _scene(entry_direction=(0.0, 0.0, 1.0))
    _, command, events = _start(scene)
    assert command.kind == 'insert'
    assert not [e for e in events if e.event == 'entry_aim']


@pytest.mark.parametrize('bad', ['nan_pose', 'old_stamp', 'jump', 'nan_targets', 'no_anatomy'])
def test_bad_or_stale_data_gives_a_hold(bad):
    scene = _scene()
    procedure, first, _ = _start(scene)
    sim = NeedleInTissue(scene, np.random.default_rng(0))
    # Interval [1, 2]: nothing to execute yet; the first command runs in [2, 3].
    pose = make_pose(np.eye(3), scene.entry_position)
    tip = TipMeasurement(1.0, pose)
    anatomy = _anatomy(scene, 1.0)
    if bad == 'nan_pose':
        tip = TipMeasurement(1.0, np.full((4, 4), np.nan))
    elif bad == 'old_stamp':
        tip = TipMeasurement(0.5, pose)
    elif bad == 'jump':
        tip = TipMeasurement(1.0, make_pose(np.eye(3), np.array([0.01, 0.0, 0.0])))
    elif bad == 'nan_targets':
        anatomy = AnatomyMeasurement(1.0, np.full((1, 3), np.nan))
    elif bad == 'no_anatomy':
        anatomy = None
    command, _ = procedure.update(1.0, tip, anatomy, scene.kappa0, first)
    assert command.kind == 'hold' and command.seq == 2 and command.stamp == 2.0
    assert sim.execute(first).kind == 'insert'
    # Good data again: the procedure goes on from where the needle is.
    good = TipMeasurement(2.0, sim.tip_pose)
    command, _ = procedure.update(2.0, good, _anatomy(scene, 2.0), scene.kappa0,
                                  IntervalCommand(2.0, 1.0, 'hold', seq=2))
    assert command.kind == 'insert' and command.seq == 3


def _perfect_loop(scene, strategy='multi', delta=1.0, max_time=120.0, refuse_every=0):
    """
    Drive the procedure with exact measurements of a noise-free needle.

    With `refuse_every` n, the device refuses every n-th motion (it came late) and holds;
    the procedure is told before its next update, as the replanner node does from the joint
    state. Returns the refused commands too.
    """
    procedure = ReplanningProcedure(scene, strategy, np.random.default_rng(5), delta,
                                    config=ProcedureConfig(warmup_s=0.0))
    sim = NeedleInTissue(scene, np.random.default_rng(6))
    events, commands, in_flight, aim, refused = [], [], None, None, []
    k = motions = 0
    while k * delta < max_time:
        t = k * delta
        if in_flight is not None and in_flight.kind != 'hold':
            motions += 1
            if refuse_every and motions % refuse_every == 0:
                refused.append(in_flight)
                in_flight = procedure.not_executed(in_flight.stamp)
                assert in_flight.kind == 'hold' and in_flight.stamp == refused[-1].stamp
        tip = TipMeasurement(t, sim.pose_at(t))
        command, step = procedure.update(t, tip, _anatomy(scene, t), scene.kappa0, in_flight)
        events += step
        commands.append(command)
        if procedure.done:
            break
        if aim is not None:
            assert sim.aim(aim)
            aim = None
        if in_flight is not None:
            sim.execute(in_flight)
            # The tracker's 25 Hz stream, here exact.
            for s in np.arange(1, 26) * delta / 25.0 + t:
                procedure.observe_tip(TipMeasurement(float(s), sim.pose_at(float(s))))
        aim = next((np.array(e.extra['rotation']) for e in step if e.event == 'entry_aim'), None)
        in_flight = command
        k += 1
    if refuse_every:
        return procedure, sim, events, commands, refused
    return procedure, sim, events, commands


def test_reaches_a_static_target_in_a_perfect_world_and_retracts():
    scene = _scene()
    procedure, sim, events, commands = _perfect_loop(scene)
    reached = [e for e in events if e.event == 'target_reached']
    assert [e.target for e in reached] == ['T1']
    assert events[-1].event == 'procedure_done' and procedure.done
    assert procedure.unvisited == []
    # The reach moment is the end of the final approach; the tip was stopped at the target.
    end = next(c for c in commands if c.stamp + c.duration == reached[0].stamp)
    assert end.kind == 'insert'
    assert reached[0].extra['estimated_error_m'] < 5e-5
    assert sim.depth == 0.0
    lengths = [c.length for c in commands if c.kind == 'insert']
    assert sum(lengths) == pytest.approx(sim.insertion_length)
    assert sim.insertion_length < 1.1 * np.linalg.norm(scene.targets[0].position)
    # Every command number is new; the stamps follow the intervals.
    assert [c.seq for c in commands] == list(range(1, len(commands) + 1))
    assert [c.stamp for c in commands] == [float(k + 1) for k in range(len(commands))]


def test_multi_target_reaches_all_with_one_trunk_and_a_branch():
    scene = _scene(targets=((0.004, -0.003, 0.045), (0.0015, -0.001, 0.03)))
    procedure, sim, events, _ = _perfect_loop(scene)
    assert sorted(e.target for e in events if e.event == 'target_reached') == ['T1', 'T2']
    # Farthest first; the second from a retraction state, not from the entry again.
    assert [e.target for e in events if e.event == 'target_reached'][0] == 'T1'
    assert len([e for e in events if e.event == 'entry_aim']) == 1
    assert sim.insertion_length < 0.045 + 0.03
    assert len(procedure.tree_segments()) == 2


def test_motions_the_device_did_not_execute_are_taken_back():
    scene = _scene(targets=((0.004, -0.003, 0.045), (0.0015, -0.001, 0.03)))
    procedure, sim, events, commands, refused = _perfect_loop(scene, refuse_every=4)
    assert len(refused) >= 3 and {c.kind for c in refused} >= {'insert'}
    # Every target still reached, at the target, and the needle out at the end: the
    # procedure's depth followed the needle's, not the commands'.
    reached = [e for e in events if e.event == 'target_reached']
    assert sorted(e.target for e in reached) == ['T1', 'T2']
    assert all(e.extra['estimated_error_m'] < 1e-4 for e in reached)
    assert procedure.done and sim.depth == 0.0
    # Only a motion among the newest commands can be taken back.
    assert procedure.not_executed(commands[-1].stamp) is None  # the final hold
    assert procedure.not_executed(-5.0) is None


def test_sequential_retracts_fully_between_targets():
    scene = _scene(targets=((0.004, -0.003, 0.045), (0.0015, -0.001, 0.03)))
    _, sim, events, _ = _perfect_loop(scene, 'sequential')
    assert [e.target for e in events if e.event == 'target_reached'] == ['T1', 'T2']
    assert len([e for e in events if e.event == 'entry_aim']) == 2
    assert sim.insertion_length > 0.045 + 0.03


def test_unreachable_target_is_declared():
    # Straight behind a large obstacle, with the entry direction fixed toward it.
    obstacle = {'name': 'O1', 'box': {'min': [-0.02, -0.02, 0.005], 'max': [0.02, 0.02, 0.01]}}
    scene = _scene(targets=((0.0, 0.0, 0.03),), entry_direction=(0.0, 0.0, 1.0),
                   obstacles=(obstacle,))
    procedure, _, events, _ = _perfect_loop(scene, max_time=10.0)
    assert [(e.event, e.target) for e in events][:1] == [('target_unreachable', 'T1')]
    assert events[-1].event == 'procedure_done'


def test_short_intervals():
    scene = _scene()
    procedure, sim, events, _ = _perfect_loop(scene, delta=0.1, max_time=30.0)
    assert [e.target for e in events if e.event == 'target_reached'] == ['T1']
    assert procedure.done and sim.depth == 0.0
    assert len(procedure.replan_latencies) > 100


def test_turn_then_straight_reaches_the_goal_and_is_shortest():
    rng = np.random.default_rng(1)
    start = make_pose(rot_x(0.2), np.array([0.0, 0.0, 0.01]))
    found = 0
    for _ in range(2000):
        goal = start[:3, 3] + rng.uniform([-0.01, -0.01, 0.0], [0.01, 0.01, 0.03])
        arcs = turn_then_straight(start, goal, 16.0)
        if arcs is None:
            continue
        found += 1
        pose = start
        for arc in arcs:
            pose = pose @ arc_transform(*arc)
        np.testing.assert_allclose(pose[:3, 3], goal, atol=1e-9)
        assert arcs[0][1] in (16.0, 0.0) and all(a[1] == 0.0 for a in arcs[1:])
        local = start[:3, :3].T @ (goal - start[:3, 3])
        rho, z = math.hypot(local[0], local[1]), local[2]
        single_kappa = 2.0 * rho / (rho * rho + z * z)
        assert single_kappa <= 16.0 * (1.0 + 1e-9)          # the same reachable set
        single_length = math.atan2(single_kappa * z, 1.0 - single_kappa * rho) / single_kappa \
            if single_kappa > 0.0 else z
        assert sum(a[0] for a in arcs) <= single_length + 1e-12
    assert found > 100
    # Inside the turning circle: nothing.
    assert turn_then_straight(np.eye(4), np.array([0.01, 0.0, 0.001]), 20.0) is None


def test_curvature_budget_gives_up_only_beyond_the_spread_of_its_estimates():
    from needle_steering.core.steering_law import CurvatureBudget
    budget = CurvatureBudget(20.0, 30.0, 0.1, (0.03, 0.2), 2.0, 0.95)
    for k, kappa in enumerate([15.0, 15.0, 15.0, 15.0]):
        budget.observe(float(k), kappa)
    # Estimates that agree: the least reserve, little beyond the estimate.
    assert budget.optimistic() == pytest.approx(15.0 * 1.03)
    rng = np.random.default_rng(3)
    for k in range(4, 30):
        budget.observe(float(k), float(rng.normal(15.0, 2.0)))
    # Estimates that scatter by 13 %: up to the largest reserve beyond the estimate.
    assert budget.optimistic() == pytest.approx(budget.kappa * 1.2)
    assert budget.optimistic() > budget.high() > budget.plan()


def test_curvature_kept_back_after_misses_stops_growing_after_three():
    from needle_steering.core.steering_law import CurvatureBudget
    budget = CurvatureBudget(20.0, 30.0, 0.1, (0.03, 0.2), 2.0, 0.95)
    for k in range(4):
        budget.observe(float(k), 15.0)
    plan = budget.plan()
    assert [budget.reach(n) / plan for n in range(5)] == pytest.approx(
        [1.0, 0.9, 0.81, 0.729, 0.729])
    # Ten misses for the target's motion leave a branch as much as three did.
    assert budget.reach(10) == pytest.approx(budget.reach(3))


def test_motion_predictor_identifies_a_breathing_motion():
    rng = np.random.default_rng(2)
    centre = np.array([[0.01, 0.0, 0.05], [0.0, -0.01, 0.07]])
    amplitude = np.array([[0.002, -0.001, 0.0005], [0.0, 0.0015, 0.002]])

    def truth(t):
        return centre + amplitude * np.sin(2.0 * np.pi * t / 5.0 + 0.7) + \
            np.array([[0.0, 0.0, 0.0], [2e-5, 0.0, 0.0]]) * t

    predictor = MotionPredictor()
    for t in np.arange(0.0, 20.0, 0.04):
        predictor.add(float(t), truth(t) + rng.normal(0.0, 2e-4, (2, 3)))
    for horizon in (1.0, 3.0):
        error = np.linalg.norm(predictor.predict(20.0 + horizon) - truth(20.0 + horizon), axis=1)
        assert error.max() < 2.5e-4
    linear = MotionPredictor('linear')
    constant = MotionPredictor('constant')
    for t in np.arange(0.0, 20.0, 0.04):
        linear.add(float(t), truth(t))
        constant.add(float(t), truth(t))
    # A quarter period on, the line (the mean over the cycles) misses by the amplitude.
    assert np.linalg.norm(linear.predict(20.7) - truth(20.7), axis=1).min() > 1e-3
    np.testing.assert_allclose(constant.predict(100.0), constant.predict(20.0))
    with pytest.raises(ValueError):
        MotionPredictor().predict(0.0)


def test_motion_predictor_finds_the_centre_a_varying_breath_passes():
    """Breaths of their own depth and rate pass one centre, which the fit finds."""
    rng = np.random.default_rng(4)
    centre = np.array([0.01, 0.0, 0.05])
    axis = np.array([0.6, -0.8, 0.0]) * 3e-3
    # Cycle by cycle: period 5 s x (0.8 .. 1.2), depth x (0.75 .. 1.25), as world.breathing.
    starts, depths = [0.0], []
    while starts[-1] < 40.0:
        starts.append(starts[-1] + 5.0 * rng.uniform(0.8, 1.2))
        depths.append(rng.uniform(0.75, 1.25))

    def truth(t):
        k = int(np.searchsorted(starts, t, side='right')) - 1
        phase = 2.0 * np.pi * (t - starts[k]) / (starts[k + 1] - starts[k])
        return np.array([centre + depths[k] * axis * np.sin(phase), [0.0, 0.01, 0.06]])

    predictor = MotionPredictor()
    for t in np.arange(0.0, 30.0, 0.04):
        predictor.add(float(t), truth(t) + rng.normal(0.0, 2e-4, (2, 3)))
    assert predictor.breathing().tolist() == [True, False]
    found = predictor.centre(31.0)
    assert np.linalg.norm(found[0] - centre) < 2e-4
    # The still point's centre is its prediction; many instants at once as one by one.
    np.testing.assert_allclose(found[1], predictor.predict(31.0)[1])
    stamps = np.array([30.5, 31.0, 32.25])
    np.testing.assert_allclose(predictor.predict_many(stamps),
                               [predictor.predict(t) for t in stamps])
    assert MotionPredictor().breathing().size == 0


def test_a_pushed_target_is_seen_at_the_end_of_its_push_from_both_sides():
    """A push up to an instant: the samples around it show all of it, those before lag."""
    rng = np.random.default_rng(3)
    end, push = 20.0, 1e-3

    def truth(t):    # still, then pushed along z over the last second before `end`, then held
        return np.array([[0.0, 0.0, 0.05 + push * float(np.clip(t - (end - 1.0), 0.0, 1.0))]])

    predictor = MotionPredictor()
    for t in np.arange(0.0, end - 0.08 + 1e-9, 0.04):     # delivered a latency late
        predictor.add(float(t), truth(t) + rng.normal(0.0, 2e-4, (1, 3)))
    lag = truth(end)[0, 2] - predictor.predict(end)[0, 2]
    for t in np.arange(end - 0.04, end + 0.5, 0.04):
        predictor.add(float(t), truth(t) + rng.normal(0.0, 2e-4, (1, 3)))
    assert lag > 0.2e-3
    assert abs(predictor.around(end, 0.2)[0, 2] - truth(end)[0, 2]) < 0.12e-3
    assert predictor.around(-5.0, 0.2) is None


def test_motion_predictor_holds_the_latest_position_at_first():
    predictor = MotionPredictor()
    predictor.add(0.0, np.array([[0.0, 0.0, 0.05]]))
    predictor.add(0.04, np.array([[0.0, 0.001, 0.05]]))
    np.testing.assert_allclose(predictor.predict(5.0), [[0.0, 0.0005, 0.05]])
    predictor.add(0.02, np.array([[1.0, 1.0, 1.0]]))           # older: ignored
    predictor.add(0.08, np.array([[np.nan, 0.0, 0.0]]))        # not finite: ignored
    assert predictor.count == 2 and predictor.latest_stamp == 0.04


def test_config_rejects_unknown_strategy_and_delta():
    scene = _scene()
    with pytest.raises(ValueError):
        ReplanningProcedure(scene, 'greedy')
    with pytest.raises(ValueError):
        ReplanningProcedure(scene, delta=0.0)
    assert ProcedureConfig().speed == 0.005


def test_planarize_keeps_the_bevel_side():
    """A tip turned by pi about its tangent stays turned when projected on the plane x = 0."""
    from needle_steering.core.kinematics import make_pose, planar_rotation, rot_z
    from needle_steering.core.tip_estimation import planarize

    flipped = make_pose(planar_rotation(0.3) @ rot_z(np.pi), np.array([1e-5, 0.01, 0.02]))
    out = planarize(flipped)
    np.testing.assert_allclose(out[:3, :3], flipped[:3, :3], atol=1e-12)
    assert out[0, 3] == 0.0
    upright = make_pose(planar_rotation(-0.2), np.zeros(3))
    np.testing.assert_allclose(planarize(upright)[:3, :3], upright[:3, :3], atol=1e-12)
