- name: T1
  position: [0.0, 0.05]
