# easy: RODE, QMIX and VDN on the easy maps 2s3z and 3s5z, 1M steps, 3 seeds.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/easy.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: easy
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [2s3z, 3s5z]
trials:
  - {algo: rode, run: "easy/easy-rode-{map}-s{seed}"}
  - {algo: qmix, run: "easy/easy-qmix-{map}-s{seed}"}
  - {algo: vdn, run: "easy/easy-vdn-{map}-s{seed}"}
