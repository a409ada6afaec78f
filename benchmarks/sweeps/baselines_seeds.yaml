# baselines_seeds (issue 57): ROMA and HSD on seeds 1 and 2 of the baselines grid's maps, 1M
# steps, to run once baselines.yaml is done (that grid has their seed 0, and QPLEX's and RODE
# with QPLEX's three seeds). Same run dirs and keys as there, so `reproduce.py report
# baselines_seeds` and `report baselines` together cover every seed.
name: baselines_seeds
steps: 1000000
base:
  checkpoint_interval: 50000  # often enough that a killed run loses little
run_dirs: benchmarks/queue
registry: file://runs/reproduce/registry
cpus_per_trial: 1
max_failures: 2  # a trial whose actor Ray gives up on continues from its resume/ at once
grid:
  seed: [1, 2]
  map: [3s5z_vs_3s6z, corridor, 5m_vs_6m]
trials:
  - {algo: roma, run: "baselines/baselines-roma-{map}-s{seed}"}
  - {algo: hsd, run: "baselines/baselines-hsd-{map}-s{seed}"}
