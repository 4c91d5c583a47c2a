"""
Parameters of the replanning procedure (core.procedure.ReplanningProcedure, thesis 5.3).

One frozen record: speeds and budgets, how far kappa_max is trusted, the forests, the tip
smoother, the attempts and reach criterion, the targets' motion model, clearances and the
final approach. Each parameter's docstring gives the runs that chose its value.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from .rrt import RRTConfig


@dataclass(frozen=True)
class ProcedureConfig:
    """
    Parameters of the replanning procedure.

    :param speed: insertion speed v [m/s]; an interval inserts v Delta
    :param retract_speed: retraction speed [m/s]; None: `speed`
    :param budget_s: ST-IRRT time budget per interval [s]; None: 0.25 Delta
    :param kappa_memory_s: kappa_max estimates of this last time span [s] give kappa_low
        and the spread
    :param kappa_quantile: kappa_low is the lower of the estimate and this quantile of the
        kept ones
    :param reserve_bounds: bounds of the fraction of kappa_low plans keep in reserve
    :param reserve_gain: the reserve is this many relative standard deviations of the kept
        estimates
    :param kappa_reserve: corrections and final approaches may use up to this fraction of
        the estimate
    :param final_stretch: the last interval may insert up to this many v Delta: its single
        arc, planned against the target predicted 2 s ahead, corrects kappa l^2 / 2 sideways
        (kappa 18 /m: 0.35 mm at 1.25 v Delta, 0.9 mm at 2; biopsy-3d-7-clinical seeds 0-49 with
        max_entry_failures 5: reached 323/350 -> 342/350, insertion 80.7 -> 76.6 cm)
    :param stretch_sigmas: the last interval is long enough to correct this many times the
        root mean square error of the targets' predictions 2 s ahead, as measured
        (`ArrivalTiming.final_length`), within v Delta and `final_stretch` v Delta
    :param goal_radius: goal region of the replanning ST-IRRT [m]; its connect-to-goal aims
        at the target's centre
    :param rrt: forest of each interval's ST-IRRT and of a new branch
    :param entry_rrt: forest of an insertion from the entry (its trunk candidates)
    :param rrt_retry_s: an interval's ST-IRRT that found nothing is not run again for this
        long [s]
    :param retry_factor: iteration multiplier of the second try from the entry
    :param trunk_candidates: shortest forest paths scored as the trunk (multi)
    :param retraction_spacing: distance between retraction states along the path [m]
    :param approach_length: a trunk's last arc keeps its shape until this much is left [m]
    :param final_zone: this close (path length) a re-plan that finds no arc keeps the
        previous plan [m]
    :param smoothing_window_s: tracked poses older than this are not averaged [s]
    :param position_noise: the tracker's position noise per axis [m]; None: the scene's
    :param orientation_noise: the tracker's orientation noise per axis [rad]
    :param prior_position_std: weight of the carried previous estimate, as a std [m]
    :param prior_orientation_std: the same for its orientation [rad]
    :param max_age_s: the newest tracked data must be this recent [s]; None: 3 samples
    :param jump: a tracked position this far from the robust fit is an outlier [m]
    :param max_rotation_jump: a tracked orientation this far from the robust mean is an
        outlier [rad]
    :param max_attempts: a target missed or aborted this often is left to a trunk of its own;
        until then it is tried again from the retraction states of the branch that missed
        it, a few millimetres back rather than a trunk from the entry (biopsy-3d-7-hard
        seeds 0-9, 3 -> 10: 38 -> 46 of 70 reached)
    :param max_entry_failures: a target is given up when this many insertions of it from
        the entry missed or were aborted (with a final approach hitting about half the time
        in the clinical world, 3 gave up 27 of 350 targets, biopsy-3d-7-clinical seeds 0-49)
    :param reach_fraction: a target is declared reached when the estimated tip ends within
        this fraction of the scene's target radius of the estimated target (the estimates
        err by about 0.1 mm: this keeps the true error within the radius); else it is
        missed and tried again (0.75 and 3 entry failures: biopsy-3d-7-clinical seeds 0-19
        reached 137/140 at 0.44 mm mean, 0.96 mm max; 0.6 and 2, seeds 0-9: 56/70 at 0.39 /
        0.76 mm)
    :param motion_model: 'auto' (sinusoid + line when it pays), 'linear' or 'constant'
    :param warmup_s: the anatomy is watched this long before the first insertion [s]: two
        periods of a 5 s breathing, the least from which it is predicted (held positions of
        targets breathing by +-3 mm miss by 3.7 mm on average)
    :param history_s: anatomy history used by the motion fits [s]
    :param phase_cycles: breathing is tracked breath by breath over this many latest
        cycles (`MotionPredictor._phase_refit`; 0: `local_cycles` instead)
    :param local_cycles: breathing is also refitted over this many latest cycles, for
        motions that vary cycle by cycle (`MotionPredictor`; 0: never)
    :param collision_step: spacing of the fine obstacle check [m]
    :param plan_clearance: new paths keep this much more than the safety margin from
        obstacles [m] (paths being followed, the margin)
    :param lead_noise: the least spread assumed of the shortfalls along the needle that set
        the lead of final approaches [m] (`ReplanningProcedure._lead`)
    :param max_lead: the largest lead [m]
    :param lead_after: the near misses measured before final approaches take a lead
    :param intercept_above: when the targets' predictions a final approach's horizon ahead
        err by more than this (root mean square, `HorizonError`) [m], the final approach of
        a breathing target stops the tip at the target's centre and waits there for the
        target to pass (`core.intercept`); 0: never. Seeds 0-49: biopsy-3d-7-hard reached
        293/350 -> 347/350, insertion 132.9 -> 58.1 cm; biopsy-3d-7-clinical mean error
        0.485 -> 0.421 mm, insertion 55.1 -> 38.1 cm; the ideal world's predictions err by
        about 0.1 mm, so its runs do not change
    :param intercept_passes: the passes a parked tip waits for (missed, or predicted to go
        by beyond the accepted error) before the approach counts as missed
    :param nudge_min: a pass gone by beyond the accepted error, whose target crosses the
        needle's axis line within it and more than this [m] ahead or behind, moves the
        parked tip along its axis to that crossing (`intercept.Parking`)
    :param verify_window_s: a final approach is verified against the target samples within
        this of its end [s]
    :param gate_speed: a moving target is approached when it is predicted this slow at the
        arrival [m/s] (respiratory gating, `ArrivalTiming.commit`)
    :param gate_max_wait: the most intervals an arrival is put off for that (0, the
        default: no gating; with 3 the ideal biopsy runs' mean error fell from 0.12 to
        0.09 mm on seeds 0-3, but on seeds 4 and 31 an approach re-aimed at the later
        arrival missed by millimetres and a target was lost)
    """

    speed: float = 0.005
    retract_speed: float | None = None
    budget_s: float | None = None
    kappa_memory_s: float = 30.0
    kappa_quantile: float = 0.1
    reserve_bounds: tuple[float, float] = (0.03, 0.2)
    reserve_gain: float = 2.0
    kappa_reserve: float = 0.95
    final_stretch: float = 2.0
    stretch_sigmas: float = 2.0
    goal_radius: float = 2e-4
    rrt: RRTConfig = RRTConfig(trees=16, max_iterations=100, quorum=0.5, goal_fraction=0.0)
    entry_rrt: RRTConfig = RRTConfig(trees=64, max_iterations=200, quorum=0.75,
                                     goal_fraction=0.0)
    rrt_retry_s: float = 1.0
    retry_factor: int = 3
    trunk_candidates: int = 32
    retraction_spacing: float = 0.005
    approach_length: float = 0.02
    final_zone: float = 0.006
    smoothing_window_s: float = 1.0
    position_noise: float | None = None
    orientation_noise: float = math.radians(1.0)
    prior_position_std: float = 1e-4
    prior_orientation_std: float = math.radians(2.0)
    max_age_s: float | None = None
    jump: float = 0.003
    max_rotation_jump: float = math.radians(20.0)
    max_attempts: int = 10
    max_entry_failures: int = 5
    reach_fraction: float = 0.75
    motion_model: str = 'auto'
    warmup_s: float = 10.0
    history_s: float = 30.0
    local_cycles: float = 1.5
    phase_cycles: float = 0.8
    collision_step: float = 5e-4
    plan_clearance: float = 2.5e-4
    lead_noise: float = 1.5e-4
    gate_speed: float = 1e-3
    gate_max_wait: int = 0
    max_lead: float = 0.004
    verify_window_s: float = 0.2
    intercept_above: float = 3e-4
    intercept_passes: int = 3
    nudge_min: float = 3e-4
    lead_after: int = 1
