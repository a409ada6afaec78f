# authors (issue 51): RODE with the released code's cluster rule and epsilon reset at t_e on
# four maps, 3 seeds, beside QMIX (the benchmark's; MMM2 has its own); seed-major with corridor
# first, where each choice alone runs too (noreset, paperrule: which of the two matters there).
# After seed 1 (where corridor trailed QMIX on both seeds), two diagnostics on corridor: neither
# choice with today's code, beside the first reproduction's runs, which had neither; and the
# released code's spaces with plain Q-heads (no_repr), which tells the spaces from the
# dot-product heads (benchmarks/attack_effects.py). Then seed 2.
# The choices are written out, so a later change of default does not change what a run means.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/authors.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: authors
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
max_failures: 2  # a trial whose actor Ray gives up on continues from its resume/ at once
trials:
  - {map: corridor, algo: rode, seed: 0, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-corridor-s0}
  - {map: corridor, algo: rode, seed: 0, outlier_rule: authors, epsilon_reset_at_fit: false, run: authors/authors-rode-noreset-corridor-s0}
  - {map: corridor, algo: rode, seed: 0, outlier_rule: paper, epsilon_reset_at_fit: true, run: authors/authors-rode-paperrule-corridor-s0}
  - {map: corridor, algo: qmix, seed: 0, run: benchmark/benchmark-qmix-corridor-s0}
  - {map: 3s5z_vs_3s6z, algo: rode, seed: 0, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-3s5z_vs_3s6z-s0}
  - {map: 3s5z_vs_3s6z, algo: qmix, seed: 0, run: benchmark/benchmark-qmix-3s5z_vs_3s6z-s0}
  - {map: MMM2, algo: rode, seed: 0, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-MMM2-s0}
  - {map: MMM2, algo: qmix, seed: 0, run: authors/authors-qmix-MMM2-s0}
  - {map: 5m_vs_6m, algo: rode, seed: 0, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-5m_vs_6m-s0}
  - {map: 5m_vs_6m, algo: qmix, seed: 0, run: benchmark/benchmark-qmix-5m_vs_6m-s0}
  - {map: corridor, algo: rode, seed: 1, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-corridor-s1}
  - {map: corridor, algo: qmix, seed: 1, run: benchmark/benchmark-qmix-corridor-s1}
  - {map: 3s5z_vs_3s6z, algo: rode, seed: 1, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-3s5z_vs_3s6z-s1}
  - {map: 3s5z_vs_3s6z, algo: qmix, seed: 1, run: benchmark/benchmark-qmix-3s5z_vs_3s6z-s1}
  - {map: MMM2, algo: rode, seed: 1, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-MMM2-s1}
  - {map: MMM2, algo: qmix, seed: 1, run: authors/authors-qmix-MMM2-s1}
  - {map: 5m_vs_6m, algo: rode, seed: 1, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-5m_vs_6m-s1}
  - {map: 5m_vs_6m, algo: qmix, seed: 1, run: benchmark/benchmark-qmix-5m_vs_6m-s1}
  - {map: corridor, algo: rode, seed: 0, outlier_rule: paper, epsilon_reset_at_fit: false, run: authors/authors-rode-neither-corridor-s0}
  - {map: corridor, algo: rode, seed: 0, ablation: no_repr, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-no_repr-corridor-s0}
  - {map: corridor, algo: rode, seed: 2, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-corridor-s2}
  - {map: corridor, algo: qmix, seed: 2, run: benchmark/benchmark-qmix-corridor-s2}
  - {map: 3s5z_vs_3s6z, algo: rode, seed: 2, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-3s5z_vs_3s6z-s2}
  - {map: 3s5z_vs_3s6z, algo: qmix, seed: 2, run: benchmark/benchmark-qmix-3s5z_vs_3s6z-s2}
  - {map: MMM2, algo: rode, seed: 2, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-MMM2-s2}
  - {map: MMM2, algo: qmix, seed: 2, run: authors/authors-qmix-MMM2-s2}
  - {map: 5m_vs_6m, algo: rode, seed: 2, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors/authors-rode-5m_vs_6m-s2}
  - {map: 5m_vs_6m, algo: qmix, seed: 2, run: benchmark/benchmark-qmix-5m_vs_6m-s2}
