name: bad-2d
dimension: 2
workspace:
  min: [-0.05, 0.0]
  max: [0.05, 0.1]
entry:
  region: {min: [0.01, 0.0], max: [-0.01, 0.0]}
needle: {kappa0: 20.0, max_turn_deg: 90}
target_radius: 0.001
safety_margin: 0.0005
targets:
- name: T1
  position: [0.01, 0.085]
- name: T2
  position: [-0.01, 0.07]
obstacles:
- name: O1
  box: {min: [0.015, 0.045], max: [0.03, 0.065]}
- name: O2
  sphere: {center: [-0.02, 0.05], radius: 0.004}
