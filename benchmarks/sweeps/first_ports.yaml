# first_ports (issue 57): QPLEX, ROMA and HSD as their official code runs them (the baselines
# grid's runs) beside our first ports of them, whose 1M runs on 3s5z_vs_3s6z and corridor seed
# 0 came before audits against the official code (sessions 41-45; REPORT.md, issue 57):
# - QPLEX's first port updated once per episode; the official online command's num_circle=2
#   updates twice (the target every 200 updates in both).
# - ROMA's first port ran free envs, whose batch norms mixed steps of different episodes, an
#   update per episode, the target every 200 updates and MMM2's entropy weight and variance
#   floor; the official runner steps 8 envs in lockstep, updates once per 8 episodes, copies
#   the target every 200 episodes, and its README gives other maps their own two weights.
# - HSD's first port picked skills every 5 steps (RODE's c); the official config.json's
#   steps_per_assign is 10, so its decoder reads 4 differenced frames of a segment, not 2.
# Each first-port trial writes its old values out, so the same runs continue from resume/.
# benchmarks/README.md: run from the repo root with `rode sweep benchmarks/sweeps/first_ports.yaml
# --hours H --parallel 2`; each run lives in benchmarks/queue/<run>, kept in git, and the same
# command continues the grid there.
name: first_ports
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
  - {algo: qplex, run: "baselines/baselines-qplex-{map}-s{seed}"}
  - {algo: qplex, samples_per_insert: 32, run: "first_ports/first_ports-qplex-{map}-s{seed}"}
  - {algo: roma, run: "baselines/baselines-roma-{map}-s{seed}"}
  - algo: roma
    lockstep_envs: false
    samples_per_insert: 32
    target_update_interval: 200
    roma_h_loss_weight: 0.0001
    roma_var_floor: 0.002
    run: "first_ports/first_ports-roma-{map}-s{seed}"
  - {algo: hsd, run: "baselines/baselines-hsd-{map}-s{seed}"}
  - {algo: hsd, role_interval: 5, run: "first_ports/first_ports-hsd-{map}-s{seed}"}
