name: bad-3d
dimension: 3
workspace:
  min: [-0.025, -0.025, 0.0]
  max: [0.025, 0.025, 0.1]
entry:
  position: [0.0, 0.0, 0.0]
needle: {kappa0: 20.0}
targets:
- name: T1
  position: [0.01, 0.0, 0.08]
- name: T2
  position: [0.0, 0.01, 0.07]
- name: T3
  position: [-0.01, 0.0, 0.06]
obstacles:
- name: O1
  sphere: {center: [0.0, 0.0, 0.035], radius: 0.005}
tissue:
  kappa_layers:
  - {z_min: 0.0, z_max: 0.05, scale: 1.0}
  - {z_min: 0.05, z_max: 0.1, scale: 0.9}
  kappa_noise: 0.05
  phi_noise_deg: 3.0
tracking: {rate_hz: 25, position_noise: 0.0002}
world: {tracker: {dof: 4}}
