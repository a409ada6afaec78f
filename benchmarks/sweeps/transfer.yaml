# transfer: RODE on corridor with fixed-size observations, for zero-shot corridor_2x and
# corridor_3x (reproduce.py report evaluates its kept checkpoint there).
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/transfer.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there (finished runs are not trained again). A run named in
# several specs is one run: the grids share the benchmark's runs as their baselines.
name: transfer
steps: 2000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
keep_resume: true  # evaluated by reproduce.py report
trials:
  - {map: corridor, algo: rode, seed: 0, obs_allies: 5, obs_enemies: 24, agent_id_input: false, last_action_input: false, run: transfer/transfer-rode-corridor-s0}
