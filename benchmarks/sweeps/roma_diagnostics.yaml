# roma_diagnostics (issue 57): why ROMA's values ran away on 3s5z_vs_3s6z seed 0 (its greedy
# Q_tot 15-31 above the return that followed from 250K on, test return falling). At
# initialisation its Q_i spread is 9x QMIX's and pymarl's one-layer mixer, ROMA's official one,
# makes a Q_tot spread 3x that of RODE's two-layer hypernetworks (REPORT.md, issue 57). Each
# run changes one thing, 500K steps (the runaway is plain by 330K), beside the baselines run:
# the two-layer mixer, and TD(lambda) targets (0.3, what stopped QMIX's and RODE's runaway on
# 6h_vs_8z). To run after baselines.yaml, before baselines_seeds.yaml.
# benchmarks/README.md: run from the repo root with `rode sweep
# benchmarks/sweeps/roma_diagnostics.yaml --hours H --parallel 2`; each run lives in
# benchmarks/queue/<run>, kept in git, and the same command continues the grid there.
name: roma_diagnostics
steps: 500000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0]
  map: [3s5z_vs_3s6z]
trials:
  - {algo: roma, steps: 1000000, run: "baselines/baselines-roma-{map}-s{seed}"}
  - {algo: roma, roma_hypernet_layers: 2, run: "roma_diagnostics/roma_diagnostics-roma-mixer2-{map}-s{seed}"}
  - {algo: roma, td_lambda: 0.3, run: "roma_diagnostics/roma_diagnostics-roma-td_lambda-{map}-s{seed}"}
