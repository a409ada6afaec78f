# benchmark (paper 4.2): RODE vs QMIX, 1M steps, the five hard and super-hard maps, 3 seeds.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/benchmark.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: benchmark
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [5m_vs_6m, 3s_vs_5z, corridor, 3s5z_vs_3s6z, 6h_vs_8z]
trials:
  - {algo: rode, run: "benchmark/benchmark-rode-{map}-s{seed}"}
  - {algo: qmix, run: "benchmark/benchmark-qmix-{map}-s{seed}"}
