"""
The two sides of the closed loop: no world reaches a controller (docs/world.md).

The controllers (procedure modules, curvature estimator, their nodes) are built from
`Scene.preoperative()` only and are handed tracker samples at their delivery time; they never
import a truth module.
"""

import ast
import dataclasses
import inspect
from pathlib import Path

import numpy as np
import pytest

from needle_steering.core import closed_loop
from needle_steering.core.anatomy import Anatomy
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.procedure import ProcedureConfig
from needle_steering.core.scene import Motion, Tissue
from needle_steering.core.scene_yaml import load_scene
from needle_steering.core.tracker import UltrasoundTracker
from needle_steering.core.world import World

PACKAGE = Path(__file__).resolve().parent.parent / 'needle_steering'
SCENES = PACKAGE.parent / 'config' / 'scenes'
TRUTH_MODULES = {'needle_sim', 'tracker', 'world', 'anatomy', 'insertion_device_node',
                 'ultrasound_tracker_node'}


def _controller_files():
    core = sorted((PACKAGE / 'core').glob('procedure*.py'))
    core += [PACKAGE / 'core' / f'{name}.py' for name in (
        'curvature_estimator', 'tip_estimation', 'target_motion', 'steering_law', 'torsion',
        'duty_cycle', 'final_approach', 'arc_solving', 'arrival', 'commands', 'intercept',
        'mt_rrt_script')]
    nodes = [PACKAGE / 'ros' / name for name in ('replanner_node.py',
                                                 'curvature_estimator_node.py')]
    return core + nodes


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            module = node.module or ''
            names.update(module.split('.'))
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                names.update(alias.name.split('.'))
    return names


def test_no_controller_module_imports_a_truth_module():
    found = set()
    for path in _controller_files():
        for module in _imported_modules(path) & TRUTH_MODULES:
            found.add((path.name, module))
    assert not found, f'controller modules import the truth: {sorted(found)}'


_TRUTH_TYPES = (World, Motion, Anatomy, NeedleInTissue, UltrasoundTracker)


def _truth_reachable(root, limit: int = 20000) -> list[str]:
    """Return paths to truth objects (or tissue layers) reachable from `root`'s attributes."""
    found, seen, stack = [], set(), [(root, 'procedure')]
    while stack and len(seen) < limit:
        obj, path = stack.pop()
        if id(obj) in seen or isinstance(obj, (str, bytes, int, float, bool, type(None),
                                               np.ndarray, np.random.Generator)):
            continue
        seen.add(id(obj))
        if isinstance(obj, _TRUTH_TYPES):
            found.append(f'{path}: {type(obj).__name__}')
            continue
        if isinstance(obj, Tissue) and (obj.kappa_layers or obj.kappa_noise or obj.phi_noise):
            found.append(f'{path}: tissue')
        if isinstance(obj, dict):
            stack.extend((v, f'{path}[{k!r}]') for k, v in obj.items())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack.extend((v, f'{path}[{i}]') for i, v in enumerate(obj))
        elif dataclasses.is_dataclass(obj):
            stack.extend((getattr(obj, f.name), f'{path}.{f.name}')
                         for f in dataclasses.fields(obj))
        elif inspect.isgenerator(obj):   # the procedure's script: its frame's locals
            if obj.gi_frame is not None:
                stack.extend((v, f'{path}<{k}>') for k, v in obj.gi_frame.f_locals.items())
        elif inspect.ismethod(obj):
            stack.append((obj.__self__, f'{path}.__self__'))
        elif hasattr(obj, '__dict__') and not (inspect.isroutine(obj) or inspect.isclass(obj)
                                               or inspect.ismodule(obj)):
            stack.extend((v, f'{path}.{k}') for k, v in vars(obj).items())
    return found


@pytest.fixture(scope='module')
def spied_run():
    """Run a short clinical loop whose controllers record what they are built with and given."""
    seen = {'procedure': [], 'estimator': [], 'observed': [], 'updates': []}

    class Procedure(closed_loop.ReplanningProcedure):
        def __init__(self, scene, *args, **kwargs):
            seen['procedure'].append((scene, args, kwargs))
            super().__init__(scene, *args, **kwargs)
            seen['object'] = self

        def observe_tip(self, measurement):
            if not seen.get('updating'):   # what the loop hands over (update re-observes)
                seen['observed'].append(measurement.stamp)
            return super().observe_tip(measurement)

        def update(self, t, *args, **kwargs):
            seen['updates'].append((t, len(seen['observed'])))
            seen['updating'] = True
            try:
                return super().update(t, *args, **kwargs)
            finally:
                seen['updating'] = False

    class Estimator(closed_loop.CurvatureEstimator):
        def __init__(self, *args, **kwargs):
            seen['estimator'].append((args, kwargs))
            super().__init__(*args, **kwargs)

    scene = load_scene(SCENES / 'biopsy-3d-7-clinical.yaml')
    patch = pytest.MonkeyPatch()
    patch.setattr(closed_loop, 'ReplanningProcedure', Procedure)
    patch.setattr(closed_loop, 'CurvatureEstimator', Estimator)
    try:
        record = closed_loop.run_closed_loop(scene, seed=3, max_time=14.0)
    finally:
        patch.undo()
    return scene, record, seen


def test_controllers_are_built_from_the_preoperative_scene(spied_run):
    scene, _, seen = spied_run
    (given, args, kwargs), = seen['procedure']
    assert given.is_preoperative and given.world is None
    assert all(t.motion is None for t in given.targets)
    assert all(o.motion is None for o in given.obstacles)
    assert given.tissue == Tissue() and not given.has_tissue
    # The datasheet noise, not the world's actual noise (1.5 x in clinical).
    assert given.tracking.position_noise == 0.0002
    assert scene.world.tracker.position_noise == pytest.approx(0.0003)
    config, = [a for a in (*args, *kwargs.values()) if isinstance(a, ProcedureConfig)]
    assert config.position_noise == 0.0002
    (est_args, est_kwargs), = seen['estimator']
    assert est_args[0] == 20.0 and scene.world.kappa0 == pytest.approx(18.0)  # nominal kappa0
    assert est_kwargs['position_noise'] == 0.0002
    assert _truth_reachable(seen['object']) == []
    assert _truth_reachable(scene)   # the walk finds the world of a whole scene


def test_samples_reach_the_procedure_at_their_delivery_time(spied_run):
    scene, record, seen = spied_run
    latency = scene.world.tracker.latency_s
    observed = np.array(seen['observed'])
    assert observed.size and np.all(np.diff(observed) > 0.0)
    for t, count in seen['updates']:
        assert np.all(observed[:count] + latency <= t + 1e-9)
        # Everything delivered by t was handed over before the update at t.
        due = record.stamps[(record.stamps + latency <= t + 1e-9) & ~record.dropped]
        assert count == due.size
    dropped = record.stamps[record.dropped]
    assert dropped.size > 0 and not np.isin(dropped, observed).any()
    assert record.world == 'clinical'
