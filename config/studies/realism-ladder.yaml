# The realism ladder (BENCHMARKS.md): both moving 3D scenes in the three worlds of world.md,
# MT-RRT and sequential insertions, 50 seeds each: 2 x 3 x 2 x 50 = 600 runs (about 11 CPU
# minutes per 1000 biopsy runs... see BENCHMARKS.md for the measured time).
# needle-steering study config/studies/realism-ladder.yaml --out out/realism-ladder
name: realism-ladder
scenes: [../scenes/biopsy-3d-7-moving.yaml, ../scenes/homogeneous-3d-5-moving.yaml]
worlds: [ideal, clinical, hard]
strategies: [multi, sequential]
seeds: {start: 0, count: 50}
delta: 1.0
