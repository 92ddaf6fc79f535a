# The corrected forms of the four OSRL baselines whose code departs from its method's paper
# (docs/reference/baselines-osrl.md), at the default grid's steps. Not a grid on its own: it adds
# four entries to the grid given before it, so the default grid's runs are reused and Table 1
# puts each corrected form beside the entry the paper ran:
#   .venv/bin/snakemake -j2 all --configfile config/config.yaml config/experiments/corrected_baselines.yaml
# About 35 minutes of 2 cores on top of the default grid (benchmarks/grid_cost.py prices it).

methods:
  coptidice_fixed: {algo: coptidice_fixed, steps: 12000, overrides: {}}
  cpq_fixed: {algo: cpq_fixed, steps: 2500, overrides: {}}
  bcq_lag_fixed: {algo: bcq_lag_fixed, steps: 2000, overrides: {}}
  bear_lag_fixed: {algo: bear_lag_fixed, steps: 2000, overrides: {}}
