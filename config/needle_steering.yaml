# Parameters of the four closed-loop nodes (`--ros-args --params-file config/needle_steering.yaml`).
# `needle-steering run` passes scene_file, seed, strategy, delta and use_sim_time on top (-p);
# a relative scene_file is resolved against the working directory.
/**/insertion_device:
  ros__parameters:
    scene_file: config/scenes/biopsy-3d-7-moving.yaml
    reliable_sensors: false  # tip poses subscribed reliable (run sets it: lockstep)
    world: ''               # world preset overriding the scene's (docs/world.md)
    seed: 0
    delta: 1.0              # interval Delta [s]
    publish_period: 0.0     # /sim/tip_pose and /sim/targets period [s]; 0: the tracking period
    max_depth: 0.0          # [m], 0: no limit beyond the workspace
    max_speed: 0.02         # [m/s]
    watchdog_intervals: 2

/**/ultrasound_tracker:
  ros__parameters:
    scene_file: config/scenes/biopsy-3d-7-moving.yaml
    reliable_sensors: false  # tip poses subscribed reliable (run sets it: lockstep)
    world: ''               # world preset overriding the scene's (docs/world.md)
    seed: 0
    # Fault injection, off here (the fault tests turn it on):
    fault_gap_start: 0.0         # [s] first sample stamp of a silent gap
    fault_gap_duration: 0.0      # [s], 0: no gap
    fault_nan_rate: 0.0          # fraction of tip poses with a NaN position
    fault_outlier_rate: 0.0      # fraction of tip poses moved by fault_outlier_distance
    fault_outlier_distance: 0.01  # [m]
    # Set by the orchestrator when it restarts the tracker (respawn.py):
    resume: false
    resume_subscribers: 0

/**/curvature_estimator:
  ros__parameters:
    scene_file: config/scenes/biopsy-3d-7-moving.yaml
    reliable_sensors: false  # tip poses subscribed reliable (run sets it: lockstep)
    delta: 1.0
    estimation_interval: 1.0  # [s], appendix B: about one second of tracked positions
    window_intervals: 6
    prior_rel_std: 0.25
    process_rel_std: 0.05
    gate_sigma: 3.0
    tissue_rel_std: 0.05
    position_noise: 0.0       # [m], 0: the scene's tracking.position_noise
    fallback_s: 0.08          # [s]
    # Set by the orchestrator when it restarts the estimator (respawn.py); 0: a fresh start
    resume_kappa: 0.0         # [1/m]
    resume_kappa_std: 0.0     # [1/m]
    resume_stamp: 0.0         # [s]

/**/replanner:
  ros__parameters:
    scene_file: config/scenes/biopsy-3d-7-moving.yaml
    reliable_sensors: false  # tip poses subscribed reliable (run sets it: lockstep)
    seed: 0
    delta: 1.0
    strategy: multi
    budget_fraction: 0.25   # ST-IRRT budget per update, fraction of delta
    speed: 0.005            # insertion speed [m/s]
    fallback_s: 0.08        # [s]
    # Fault injection, off here (the fault tests turn it on):
    fault_delay_s: 0.0          # [s] wall, extra planning time per update in the window
    fault_delay_start: 0.0      # [s] first boundary of the window
    fault_delay_duration: 0.0   # [s]
