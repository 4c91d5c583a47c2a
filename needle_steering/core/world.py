"""
The world: the simulated truth of a closed-loop run, which the controllers never see.

A scene has two parts (docs/world.md). The preoperative part (`Scene.preoperative()`) is what
the clinical team knows: geometry, the needle's nominal kappa0, the anatomy as segmented at
t = 0 and the tracker's datasheet. The world is how the tissue, the needle, the anatomy and the
sensors really behave: the scene's `tissue`, the targets' and obstacles' `motion`, and the
optional `world` key of this module (thesis 6.2: torsion, the nonlinear duty-cycle relation;
Reed, Okamura and Cowan on torsional friction). Only the truth modules read it: needle_sim,
anatomy, tracker, and the device and tracker nodes.

`World` holds every `world` key resolved against its preset (ideal | clinical | hard), plus
what the rest of the scene gives the truth. `parse_world` validates the key like the rest of a
scene: one SceneError naming the key path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import numbers

from .scene import Obstacle, SceneError, Target, Tissue
from .scene_checks import describe, _mapping, _non_negative, _number, _positive

PRESET_NAMES = ('ideal', 'clinical', 'hard')
DEFAULT_PRESET = 'ideal'
# Each key's value per preset, by key path. `tracker.position_noise` is a factor of the
# scene's datasheet `tracking.position_noise` (the other values are the key's own).
PRESETS: dict[str, dict[str, float]] = {
    'ideal': {
        'kappa0_error': 0.0, 'torsion_backlash_deg_per_cm': 0.0, 'duty_cycle_power': 1.0,
        'tracker.dof': 6, 'tracker.latency_s': 0.0, 'tracker.dropout_rate': 0.0,
        'tracker.position_noise': 1.0,
        'deformation.target_push': 0.0, 'deformation.push_radius': 0.01,
        'breathing.period_jitter': 0.0, 'breathing.amplitude_jitter': 0.0},
    'clinical': {
        'kappa0_error': -0.10, 'torsion_backlash_deg_per_cm': 1.5, 'duty_cycle_power': 1.2,
        'tracker.dof': 5, 'tracker.latency_s': 0.08, 'tracker.dropout_rate': 0.02,
        'tracker.position_noise': 1.5,
        'deformation.target_push': 0.001, 'deformation.push_radius': 0.01,
        'breathing.period_jitter': 0.10, 'breathing.amplitude_jitter': 0.10},
    'hard': {
        'kappa0_error': -0.20, 'torsion_backlash_deg_per_cm': 4.0, 'duty_cycle_power': 1.5,
        'tracker.dof': 5, 'tracker.latency_s': 0.15, 'tracker.dropout_rate': 0.05,
        'tracker.position_noise': 2.5,
        'deformation.target_push': 0.002, 'deformation.push_radius': 0.015,
        'breathing.period_jitter': 0.20, 'breathing.amplitude_jitter': 0.25},
}
_TOP_KEYS = ('preset', 'kappa0_error', 'torsion_backlash_deg_per_cm', 'duty_cycle_power',
             'tracker', 'deformation', 'breathing')
_TRACKER_KEYS = ('dof', 'latency_s', 'dropout_rate', 'position_noise')
_DEFORMATION_KEYS = ('target_push', 'push_radius')
_BREATHING_KEYS = ('period_jitter', 'amplitude_jitter')

# Random streams of a run: np.random.default_rng([seed, stream]). 0-2 are today's (tissue,
# tracker noise, planners), 3 the tracker node's injected faults.
TISSUE_STREAM = 0
TRACKER_STREAM = 1
PLANNER_STREAM = 2
FAULT_STREAM = 3
BREATHING_STREAM = 4
DROPOUT_STREAM = 5


@dataclass(frozen=True)
class TrackerTruth:
    """
    How the tracker really behaves.

    :ivar rate_hz: sample rate [Hz] (the scene's tracking.rate_hz)
    :ivar dof: 6 (full tip pose) or 5 (position and needle axis, no roll)
    :ivar latency_s: a sample taken at t (stamped t) is delivered at t + latency_s [s]
    :ivar dropout_rate: fraction of samples that never arrive
    :ivar position_noise: actual std per axis of tip, target and obstacle positions [m]
    :ivar orientation_noise: actual std per rotation-vector axis [rad]; 0: the closed loop's
        default (tracker.DEFAULT_ORIENTATION_NOISE)
    """

    rate_hz: float = 25.0
    dof: int = 6
    latency_s: float = 0.0
    dropout_rate: float = 0.0
    position_noise: float = 0.0
    orientation_noise: float = 0.0


@dataclass(frozen=True)
class Deformation:
    """The needle pushing targets ahead of it: largest push [m] within push_radius [m]."""

    target_push: float = 0.0
    push_radius: float = 0.01


@dataclass(frozen=True)
class Breathing:
    """Relative std of each sinusoid cycle's period and amplitude (log-normal factors)."""

    period_jitter: float = 0.0
    amplitude_jitter: float = 0.0


@dataclass(frozen=True, eq=False)
class World:
    """
    The simulated truth of a scene, every key resolved (docs/world.md).

    :ivar preset: the preset the keys not given in the scene come from
    :ivar kappa0: the real needle's natural curvature [1/m], needle.kappa0 (1 + kappa0_error)
    :ivar kappa0_error: relative error of the nominal kappa0
    :ivar torsion_backlash_deg_per_cm: tip-roll backlash per cm of inserted depth [deg/cm]
    :ivar duty_cycle_power: true curvature at duty cycle alpha: kappa0 (1 - alpha)^power
    :ivar tracker: the tracker's truth
    :ivar deformation: the push of targets by the needle
    :ivar breathing: cycle-to-cycle variation of sinusoid motions
    :ivar tissue: the scene's tissue (layers, per-interval noise)
    :ivar targets: the targets with their true motion
    :ivar obstacles: the obstacles with their true motion
    :ivar given: key paths the scene set explicitly (the rest come from the preset)
    """

    preset: str
    kappa0: float
    kappa0_error: float = 0.0
    torsion_backlash_deg_per_cm: float = 0.0
    duty_cycle_power: float = 1.0
    tracker: TrackerTruth = field(default_factory=TrackerTruth)
    deformation: Deformation = field(default_factory=Deformation)
    breathing: Breathing = field(default_factory=Breathing)
    tissue: Tissue = field(default_factory=Tissue)
    targets: tuple[Target, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    given: tuple[str, ...] = ()

    @property
    def backlash_per_m(self) -> float:
        """Return the tip-roll backlash per metre of inserted depth [rad/m]."""
        return math.radians(self.torsion_backlash_deg_per_cm) * 100.0

    @property
    def is_ideal(self) -> bool:
        """Whether every world key has its ideal value (the thesis' simulation, 5.3)."""
        return (self.kappa0_error == 0.0 and self.torsion_backlash_deg_per_cm == 0.0
                and self.duty_cycle_power == 1.0 and self.tracker.dof == 6
                and self.tracker.latency_s == 0.0 and self.tracker.dropout_rate == 0.0
                and self.deformation.target_push == 0.0
                and self.breathing.period_jitter == 0.0
                and self.breathing.amplitude_jitter == 0.0)

    def to_dict(self) -> dict:
        """Return the resolved `world` keys as a scene would write them (reports)."""
        return {
            'preset': self.preset, 'kappa0_error': self.kappa0_error,
            'torsion_backlash_deg_per_cm': self.torsion_backlash_deg_per_cm,
            'duty_cycle_power': self.duty_cycle_power,
            'tracker': {'dof': self.tracker.dof, 'latency_s': self.tracker.latency_s,
                        'dropout_rate': self.tracker.dropout_rate,
                        'position_noise': self.tracker.position_noise},
            'deformation': {'target_push': self.deformation.target_push,
                            'push_radius': self.deformation.push_radius},
            'breathing': {'period_jitter': self.breathing.period_jitter,
                          'amplitude_jitter': self.breathing.amplitude_jitter}}


def check_preset(name: object, path: str = 'world') -> str:
    """
    Return a preset name, or raise SceneError(path, ...) for anything else.

    :param path: the key path to name (`world` for the CLI's --world, `world.preset` in a file)
    """
    if not isinstance(name, str) or name not in PRESETS:
        shown = repr(name) if isinstance(name, str) else describe(name)
        raise SceneError(path, f'unknown world preset {shown} (allowed: '
                               f'{", ".join(PRESET_NAMES)})')
    return name


def _dof(value: object, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value not in (5, 6):
        raise SceneError(path, f'expected 5 or 6, got {describe(value)}')
    return int(value)


def _fraction(value: object, path: str) -> float:
    number = _number(value, path)
    if not 0.0 <= number < 1.0:
        raise SceneError(path, f'must be in [0, 1), got {number:g}')
    return number


def _greater_than_minus_one(value: object, path: str) -> float:
    number = _number(value, path)
    if number <= -1.0:
        raise SceneError(path, f'must be greater than -1 (the true kappa0 is positive), got '
                               f'{number:g}')
    return number


_CHECKS = {
    'kappa0_error': _greater_than_minus_one,
    'torsion_backlash_deg_per_cm': _non_negative,
    'duty_cycle_power': _positive,
    'tracker.dof': _dof,
    'tracker.latency_s': _non_negative,
    'tracker.dropout_rate': _fraction,
    'tracker.position_noise': _non_negative,
    'deformation.target_push': _non_negative,
    'deformation.push_radius': _positive,
    'breathing.period_jitter': _non_negative,
    'breathing.amplitude_jitter': _non_negative,
}


def with_keys(value: object, keys) -> object:
    """
    Return a scene's `world` value with some keys set (the CLI's --world-key).

    :param value: the scene's `world` value (None when it has none); left as it is for
        parse_world to refuse when it is not a mapping
    :param keys: (key path, value) pairs, e.g. ('tracker.dof', 5), set over the file's keys
    :raises SceneError: for a key path that names no key of world.md
    """
    if not keys or (value is not None and not isinstance(value, dict)):
        return value
    merged = {k: dict(v) if isinstance(v, dict) else v for k, v in (value or {}).items()}
    for path, item in keys:
        if path not in _CHECKS:
            raise SceneError(f'world.{path}', f'unknown key (allowed: {", ".join(_CHECKS)})')
        section, _, key = path.rpartition('.')
        if not section:
            merged[key] = item
        elif isinstance(merged.get(section, {}), dict):
            merged[section] = {**merged.get(section, {}), key: item}
    return merged


def parse_world(value: object, *, kappa0: float, tissue: Tissue, tracking,
                targets: tuple[Target, ...], obstacles: tuple[Obstacle, ...],
                preset: str | None = None) -> World:
    """
    Validate a scene's `world` key and resolve it against its preset.

    :param value: the key's value; None when the scene has none (all from the preset)
    :param kappa0: the scene's nominal needle.kappa0 [1/m]
    :param tissue: the scene's tissue
    :param tracking: the scene's tracking (a core.scene.Tracking: the datasheet values)
    :param targets: the scene's targets, with their motions
    :param obstacles: the scene's obstacles, with their motions
    :param preset: a preset that overrides `world.preset` (the CLI's --world); None: the file's
    :raises SceneError: naming the key path of the first broken rule
    """
    given: dict[str, object] = {}
    file_preset: object = DEFAULT_PRESET
    if value is not None:
        spec = _mapping(value, 'world', (), _TOP_KEYS)
        file_preset = check_preset(spec.get('preset', DEFAULT_PRESET), 'world.preset')
        for key in _TOP_KEYS[1:4]:
            if key in spec:
                given[key] = spec[key]
        for section, keys in (('tracker', _TRACKER_KEYS), ('deformation', _DEFORMATION_KEYS),
                              ('breathing', _BREATHING_KEYS)):
            if section in spec:
                sub = _mapping(spec[section], f'world.{section}', (), keys)
                given.update({f'{section}.{key}': sub[key] for key in sub})
    name = file_preset if preset is None else check_preset(preset)
    values = dict(PRESETS[name])
    values['tracker.position_noise'] *= tracking.position_noise
    for path, item in given.items():
        values[path] = _CHECKS[path](item, f'world.{path}')
    for path in ('kappa0_error', 'tracker.dof'):   # preset values, checked alike
        values[path] = _CHECKS[path](values[path], f'world.{path}')
    return World(
        preset=name, kappa0=kappa0 * (1.0 + values['kappa0_error']),
        kappa0_error=float(values['kappa0_error']),
        torsion_backlash_deg_per_cm=float(values['torsion_backlash_deg_per_cm']),
        duty_cycle_power=float(values['duty_cycle_power']),
        tracker=TrackerTruth(rate_hz=tracking.rate_hz, dof=int(values['tracker.dof']),
                             latency_s=float(values['tracker.latency_s']),
                             dropout_rate=float(values['tracker.dropout_rate']),
                             position_noise=float(values['tracker.position_noise']),
                             orientation_noise=tracking.orientation_noise),
        deformation=Deformation(float(values['deformation.target_push']),
                                float(values['deformation.push_radius'])),
        breathing=Breathing(float(values['breathing.period_jitter']),
                            float(values['breathing.amplitude_jitter'])),
        tissue=tissue, targets=tuple(targets), obstacles=tuple(obstacles),
        given=tuple(sorted(given)))
