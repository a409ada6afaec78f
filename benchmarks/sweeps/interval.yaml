# interval (appendix D): the role interval c in {3, 5, 7} on 3s_vs_5z; c=5 is the benchmark's run.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/interval.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: interval
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [3s_vs_5z]
trials:
  - {algo: rode, role_interval: 3, run: "interval/interval-rode-c3-{map}-s{seed}"}
  - {algo: rode, run: "benchmark/benchmark-rode-{map}-s{seed}"}
  - {algo: rode, role_interval: 7, run: "interval/interval-rode-c7-{map}-s{seed}"}
