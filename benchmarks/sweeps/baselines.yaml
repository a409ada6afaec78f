# baselines (issue 57): the paper's other baselines on three of its maps, 3 seeds, 1M steps:
# QPLEX, RODE with QPLEX as both its mixers, ROMA and HSD, beside our RODE (as its authors ran
# it: the authors grid's runs), QMIX and VDN (the benchmark's and the vdn grid's runs) on the
# same maps and seeds. Seed-major, so every method has seed 0 on every map before any has seed 1.
# ROMA and HSD run seed 0 here (the issue: "seed 0 first, the other seeds as compute allows");
# their seeds 1 and 2 are baselines_seeds.yaml, to run once this grid is done.
# The choices each method runs with are its preset's (the official code's, baselines.md);
# RODE's are written out as in the authors grid, whose runs these are.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/baselines.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: baselines
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
max_failures: 2  # a trial whose actor Ray gives up on continues from its resume/ at once
grid:
  seed: [0, 1, 2]
  map: [3s5z_vs_3s6z, corridor, 5m_vs_6m]
trials:
  - {algo: qplex, run: "baselines/baselines-qplex-{map}-s{seed}"}
  - {algo: rode, mixer: qplex, outlier_rule: authors, epsilon_reset_at_fit: true, run: "baselines/baselines-rode_qplex-{map}-s{seed}"}
  - {algo: roma, seed: [0], run: "baselines/baselines-roma-{map}-s{seed}"}
  - {algo: hsd, seed: [0], run: "baselines/baselines-hsd-{map}-s{seed}"}
  - {algo: rode, outlier_rule: authors, epsilon_reset_at_fit: true, run: "authors/authors-rode-{map}-s{seed}"}
  - {algo: qmix, run: "benchmark/benchmark-qmix-{map}-s{seed}"}
  - {algo: vdn, run: "vdn/vdn-vdn-{map}-s{seed}"}
