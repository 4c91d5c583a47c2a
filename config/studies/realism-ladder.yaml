# The realism ladder (BENCHMARKS.md): both moving 3D scenes in the three worlds of world.md,
# MT-RRT against sequential insertions, 50 seeds each: 2 x 3 x 2 x 50 = 600 runs of about
# 1 s of CPU each (some 6 minutes on 2 free cores, or spread over a Dask cluster: README).
#   needle-steering study config/studies/realism-ladder.yaml --out out/realism-ladder
name: realism-ladder
scenes: [../scenes/biopsy-3d-7-moving.yaml, ../scenes/homogeneous-3d-5-moving.yaml]
worlds: [ideal, clinical, hard]
strategies: [multi, sequential]
seeds: {start: 0, count: 50}
delta: 1.0
