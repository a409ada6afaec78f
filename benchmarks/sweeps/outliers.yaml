# outliers: RODE with outlier_rule=grow_k against the paper's rule (the benchmark's run) on
# 5m_vs_6m and 3s5z_vs_3s6z: one role vs three, attack types merged vs split.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/outliers.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: outliers
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [5m_vs_6m, 3s5z_vs_3s6z]
trials:
  - {algo: rode, run: "benchmark/benchmark-rode-{map}-s{seed}"}
  - {algo: rode, outlier_rule: grow_k, run: "outliers/outliers-rode-{map}-s{seed}"}
