# roma_diagnostics (issue 57): ROMA as its official runner runs it (the baselines grid's runs:
# 8 envs in lockstep, so each step's batch norms see one step of every env as the learner's
# do, one update per 8 episodes, the target every 200 episodes, off MMM2 the README's entropy
# weight and variance floor) beside our first port (free envs, whose batch norms mixed steps of
# different episodes, an update per episode, the target every 200 updates, MMM2's weights).
# The first port's 1M runs on 3s5z_vs_3s6z and corridor (sessions 41-44) kept away from the
# fight and won nothing; on 3s5z_vs_3s6z its values ran away (REPORT.md, issue 57). Two
# diagnostics of that runaway planned in session 43 (the two-layer mixer, TD(0.3) targets) are
# not run: they diagnosed the first port.
# benchmarks/README.md: run from the repo root with `rode sweep
# benchmarks/sweeps/roma_diagnostics.yaml --hours H --parallel 2`; each run lives in
# benchmarks/queue/<run>, kept in git, and the same command continues the grid there.
name: roma_diagnostics
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
grid:
  seed: [0]
  map: [3s5z_vs_3s6z, corridor]
trials:
  - {algo: roma, run: "baselines/baselines-roma-{map}-s{seed}"}
  - algo: roma
    lockstep_envs: false
    samples_per_insert: 32
    target_update_interval: 200
    roma_h_loss_weight: 0.0001
    roma_var_floor: 0.002
    run: "roma_diagnostics/roma_diagnostics-roma-first_port-{map}-s{seed}"
