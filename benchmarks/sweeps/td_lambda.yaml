# td_lambda: TD(lambda) where RODE's and QMIX's values ran away at 1-step targets (0.3 is
# pymarl2's lambda for QMIX on this map), beside the benchmark's 1-step runs.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/td_lambda.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: td_lambda
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [6h_vs_8z]
trials:
  - {algo: rode, run: "benchmark/benchmark-rode-{map}-s{seed}"}
  - {algo: qmix, run: "benchmark/benchmark-qmix-{map}-s{seed}"}
  - {algo: rode, td_lambda: 0.3, run: "td_lambda/td_lambda-rode-{map}-s{seed}"}
  - {algo: qmix, td_lambda: 0.3, run: "td_lambda/td_lambda-qmix-{map}-s{seed}"}
