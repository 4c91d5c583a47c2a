"""The `world` key: presets, overrides, validation, and the preoperative part of a scene."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from needle_steering.cli import main
from needle_steering.core.scene import SceneError
from needle_steering.core.scene_yaml import load_scene, parse_scene
from needle_steering.core.world import PRESET_NAMES, PRESETS

SCENES = Path(__file__).resolve().parent.parent / 'config' / 'scenes'


def _doc(name='biopsy-3d-7-moving'):
    return yaml.safe_load((SCENES / f'{name}.yaml').read_text())


def test_scene_without_world_is_ideal():
    scene = load_scene(SCENES / 'biopsy-3d-7-moving.yaml')
    world = scene.world
    assert world.preset == 'ideal' and world.is_ideal and world.given == ()
    assert world.kappa0 == scene.kappa0
    assert world.tracker.position_noise == scene.tracking.position_noise
    assert world.tissue is scene.tissue
    assert [t.motion for t in world.targets] == [t.motion for t in scene.targets]


@pytest.mark.parametrize('preset', PRESET_NAMES)
def test_presets_resolve_every_key(preset):
    doc = _doc()
    doc['world'] = {'preset': preset}
    world = parse_scene(doc).world
    values = PRESETS[preset]
    assert world.kappa0 == pytest.approx(20.0 * (1.0 + values['kappa0_error']))
    assert world.torsion_backlash_deg_per_cm == values['torsion_backlash_deg_per_cm']
    assert world.duty_cycle_power == values['duty_cycle_power']
    assert world.tracker.dof == values['tracker.dof']
    assert world.tracker.latency_s == values['tracker.latency_s']
    assert world.tracker.dropout_rate == values['tracker.dropout_rate']
    # Relative to the datasheet value of the scene (0.2 mm).
    assert world.tracker.position_noise == pytest.approx(
        0.0002 * values['tracker.position_noise'])
    assert world.deformation.target_push == values['deformation.target_push']
    assert world.deformation.push_radius == values['deformation.push_radius']
    assert world.breathing.period_jitter == values['breathing.period_jitter']
    assert world.breathing.amplitude_jitter == values['breathing.amplitude_jitter']
    assert world.is_ideal == (preset == 'ideal')


def test_keys_override_the_preset_and_the_cli_overrides_the_preset_only():
    doc = _doc()
    doc['world'] = {'preset': 'hard', 'duty_cycle_power': 1.1,
                    'tracker': {'latency_s': 0.05, 'position_noise': 0.0001}}
    world = parse_scene(doc).world
    assert (world.preset, world.duty_cycle_power, world.tracker.latency_s) == ('hard', 1.1, 0.05)
    assert world.tracker.position_noise == 0.0001
    assert world.tracker.dof == 5 and world.torsion_backlash_deg_per_cm == 4.0
    assert world.given == ('duty_cycle_power', 'tracker.latency_s', 'tracker.position_noise')
    ideal = parse_scene(doc, world='ideal').world
    assert ideal.preset == 'ideal' and ideal.torsion_backlash_deg_per_cm == 0.0
    assert ideal.duty_cycle_power == 1.1 and ideal.tracker.latency_s == 0.05


def test_the_cli_preset_applies_to_a_scene_without_world():
    clinical = load_scene(SCENES / 'biopsy-3d-7-moving.yaml', world='clinical').world
    assert clinical.preset == 'clinical' and clinical.tracker.dof == 5
    shipped = load_scene(SCENES / 'biopsy-3d-7-clinical.yaml').world
    assert shipped.to_dict() == clinical.to_dict()
    assert load_scene(SCENES / 'biopsy-3d-7-hard.yaml', world='ideal').world.is_ideal


@pytest.mark.parametrize('bad', ['realistic', '', 'Clinical'])
def test_a_bad_cli_preset_names_world(bad):
    with pytest.raises(SceneError) as info:
        load_scene(SCENES / 'biopsy-3d-7-moving.yaml', world=bad)
    assert info.value.key_path == 'world'


def test_preoperative_scene_carries_no_truth():
    scene = load_scene(SCENES / 'biopsy-3d-7-clinical.yaml')
    pre = scene.preoperative()
    assert pre.world is None and pre.is_preoperative and pre.preoperative() is pre
    assert not pre.has_tissue and pre.tissue.kappa_layers == ()
    assert pre.tissue.kappa_noise == 0.0 and pre.tissue.phi_noise == 0.0
    assert all(t.motion is None for t in pre.targets)
    assert all(o.motion is None for o in pre.obstacles)
    # The anatomy as segmented at t = 0.
    assert np.array_equal(pre.target_positions(5.0), scene.target_positions(0.0))
    assert np.array_equal(pre.obstacles_at(7.0).distances(np.zeros(3)),
                          scene.obstacles_at(0.0).distances(np.zeros(3)))
    # The datasheet, not the actual noise (1.5 x in clinical).
    assert pre.tracking.position_noise == 0.0002
    assert scene.world.tracker.position_noise == pytest.approx(0.0003)
    # The geometry is the scene's.
    assert pre.kappa0 == scene.kappa0 and pre.safety_margin == scene.safety_margin
    assert np.array_equal(pre.entry_position, scene.entry_position)
    assert pre.target_names() == scene.target_names()


def test_planar_preoperative_scene_keeps_its_polygons():
    scene = load_scene(SCENES / 'prostate-10.yaml')
    pre = scene.preoperative()
    assert pre.planar and len(pre.obstacles) == len(scene.obstacles)
    assert math.isinf(pre.workspace.min[0])


@pytest.mark.parametrize('command', ['simulate', 'run'])
def test_cli_refuses_a_bad_world_preset_before_writing(command, tmp_path, capsys):
    out = tmp_path / 'out.json'
    argv = [command, str(SCENES / 'short-3d-2.yaml'), '--world', 'realistic']
    argv += ['--json', str(out)] if command == 'simulate' else ['--record', str(tmp_path / 'b')]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'error: world: unknown world preset' in err
    assert list(tmp_path.iterdir()) == []


def test_simulate_runs_the_world_given_and_reports_retries(tmp_path, capsys):
    out = tmp_path / 'runs.json'
    assert main(['simulate', str(SCENES / 'short-3d-2.yaml'), '--world', 'clinical',
                 '--jobs', '1', '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'world clinical' in text and 'retries' in text
    doc = json.loads(out.read_text())
    assert doc['world'] == 'clinical' and doc['runs'][0]['world'] == 'clinical'
    assert doc['retries'] == doc['runs'][0]['retries'] >= 0


def test_world_keys_set_one_key_over_the_preset():
    doc = _doc('biopsy-3d-7-clinical')
    world = parse_scene(doc, world='ideal', world_keys=(('tracker.dof', 5),)).world
    assert world.preset == 'ideal' and world.tracker.dof == 5 and world.given == ('tracker.dof',)
    rest = world.to_dict()
    ideal = parse_scene(doc, world='ideal').world.to_dict()
    assert rest.pop('tracker').pop('dof') == 5 and ideal.pop('tracker').pop('dof') == 6
    assert rest == ideal
    # Over the file's own keys, top-level and nested alike; the file's others stay.
    doc['world'] = {'preset': 'hard', 'duty_cycle_power': 1.1, 'tracker': {'latency_s': 0.05}}
    world = parse_scene(doc, world_keys=(('duty_cycle_power', 1.3),
                                         ('tracker.dropout_rate', 0.02))).world
    assert (world.duty_cycle_power, world.tracker.latency_s, world.tracker.dropout_rate) == (
        1.3, 0.05, 0.02)
    assert doc['world'] == {'preset': 'hard', 'duty_cycle_power': 1.1,
                            'tracker': {'latency_s': 0.05}}   # the document is not changed


@pytest.mark.parametrize('keys, path', [((('tracker.dfo', 5),), 'world.tracker.dfo'),
                                        ((('preset', 'hard'),), 'world.preset'),
                                        ((('tracker.dof', 4),), 'world.tracker.dof'),
                                        ((('kappa0_error', 'a'),), 'world.kappa0_error')])
def test_a_bad_world_key_names_its_path(keys, path):
    with pytest.raises(SceneError) as info:
        load_scene(SCENES / 'biopsy-3d-7-moving.yaml', world_keys=keys)
    assert info.value.key_path == path


def test_simulate_world_key_runs_one_key_alone(tmp_path, capsys):
    out = tmp_path / 'runs.json'
    assert main(['simulate', str(SCENES / 'short-3d-2.yaml'), '--world', 'ideal',
                 '--world-key', 'tracker.latency_s=0.08', '--jobs', '1',
                 '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'world ideal, tracker.latency_s=0.08' in text and ', p95 ' in text
    doc = json.loads(out.read_text())
    assert doc['world'] == 'ideal' and doc['world_keys'] == {'tracker.latency_s': 0.08}


@pytest.mark.parametrize('bad, message', [('dof', '--world-key: expected KEY=VALUE'),
                                          ('tracker.dof=4', 'world.tracker.dof: expected 5 or 6'),
                                          ('kappa0=0.1', 'world.kappa0: unknown key')])
def test_simulate_refuses_a_bad_world_key_before_writing(bad, message, tmp_path, capsys):
    out = tmp_path / 'runs.json'
    assert main(['simulate', str(SCENES / 'short-3d-2.yaml'), '--world-key', bad,
                 '--json', str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and message in err
    assert list(tmp_path.iterdir()) == []
