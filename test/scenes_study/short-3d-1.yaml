# A second short 3D scene for the study tests: one target beside an obstacle, layered tissue.
name: short-3d-1
dimension: 3
workspace:
  min: [-0.025, -0.025, 0.0]
  max: [0.025, 0.025, 0.1]
entry:
  position: [0.0, 0.0, 0.0]
needle: {kappa0: 20.0, max_turn_deg: 90}
target_radius: 0.001
safety_margin: 0.0005
targets:
- name: T1
  position: [-0.003, 0.004, 0.025]
obstacles:
- name: O1
  sphere:
    center: [0.0, 0.0, 0.011]
    radius: 0.002
tissue:
  kappa_layers:
  - {z_min: 0.0, z_max: 0.015, scale: 1.0}
  - {z_min: 0.015, z_max: 0.1, scale: 0.85}
  kappa_noise: 0.05
  phi_noise_deg: 3.0
tracking: {rate_hz: 25, position_noise: 0.0002}
