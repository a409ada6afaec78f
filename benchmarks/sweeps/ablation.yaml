# ablation (paper 4.3): full or random role action spaces, no action representations, both;
# on the two super-hard maps where the paper's RODE leads most, beside the benchmark's RODE and QMIX.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/ablation.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: ablation
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [3s5z_vs_3s6z, corridor]
trials:
  - {algo: rode, run: "benchmark/benchmark-rode-{map}-s{seed}"}
  - {algo: rode, ablation: full_spaces, run: "ablation/ablation-rode-full_spaces-{map}-s{seed}"}
  - {algo: rode, ablation: random_spaces, run: "ablation/ablation-rode-random_spaces-{map}-s{seed}"}
  - {algo: rode, ablation: no_repr, run: "ablation/ablation-rode-no_repr-{map}-s{seed}"}
  - {algo: rode, ablation: full_no_repr, run: "ablation/ablation-rode-full_no_repr-{map}-s{seed}"}
  - {algo: qmix, run: "benchmark/benchmark-qmix-{map}-s{seed}"}
