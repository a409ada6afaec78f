# repr (paper 4.1): action representations at t_e=50K on 4 maps, 3 seeds (the ARI of the attack clusters).
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/repr.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: repr
steps: 50000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0, 1, 2]
  map: [corridor, 3s5z_vs_3s6z, MMM2, 2c_vs_64zg]
trials:
  - {algo: rode, run: "repr/repr-rode-{map}-s{seed}"}
