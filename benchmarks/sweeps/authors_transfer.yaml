# authors_transfer: the transfer run again with the released code's choices (issue 51).
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/authors_transfer.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: authors_transfer
steps: 2000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
max_failures: 2  # a trial whose actor Ray gives up on continues from its resume/ at once
keep_resume: true  # evaluated by reproduce.py report
trials:
  - {map: corridor, algo: rode, seed: 0, obs_allies: 5, obs_enemies: 24, agent_id_input: false, last_action_input: false, outlier_rule: authors, epsilon_reset_at_fit: true, run: authors_transfer/authors_transfer-rode-corridor-s0}
