# Training curves of the baselines on BallRun (docs/findings/baseline-curves.md: how far each
# must train before its Table 1 entry means something), seed 0, each at its reference
# settings, evaluated every 500 steps at the evaluation budget (10 episodes on environment
# seeds no final rollout uses):
#   .venv/bin/snakemake -j1 results/figures/fig9-training-curves.png \
#       --configfile config/experiments/baseline_curves.yaml
# Steps: what one core of the 2-core Intel Xeon (2.0 GHz) machine of 2026-12-18 trains in
# about 15 minutes per method (benchmarks/algorithm_speed.py at one thread: bc_safe 10.5 ms,
# coptidice 71, cpq 322, cql_saute 405, bcq_lag 518, bear_lag 537, the small CDT 376, fisor
# 733, voce 1839; VOCE and the small TREBI, with its planning evaluations, about 30 minutes
# each), about 3 h in all. Raise the steps where more time is at hand. The periodic evaluations draw
# the curves only; nothing is chosen from them. Self-contained: every key is set here.

tasks: [BallRun]
seeds: [0]
fractions: [1.0]
filters: [full]

methods:                      # under their own names: longer runs than the grids' entries
  bc_safe_curves: {algo: bc_safe, filters: [full], steps: 30000, overrides: {}}
  coptidice_curves: {algo: coptidice, steps: 12000, overrides: {}}
  cpq_curves: {algo: cpq, steps: 3000, overrides: {}}
  bcq_lag_curves: {algo: bcq_lag, steps: 2000, overrides: {}}
  bear_lag_curves: {algo: bear_lag, steps: 2000, overrides: {}}
  cql_saute_curves: {algo: cql_saute, steps: 2500, overrides: {}}
  fisor_curves: {algo: fisor, steps: 1200, overrides: {}}   # 733 ms per update: ~15 minutes
  voce_curves: {algo: voce, steps: 1000, overrides: {}}     # 1.84 s per update: ~31 minutes
  # A variant beside it: the cost critic's CQL term on -Q_c (docs/reference/baselines-authors.md)
  voce_negated_cost_curves: {algo: voce, steps: 1000, overrides: {cost_cql: negated}}
  # TREBI plans each step with 64 windows of a 4-million-weight U-Net: 14 s per state on one
  # core, so its evaluations here plan with a smaller model (docs/reference/baselines-authors.md).
  trebi_curves: {algo: trebi, steps: 1500, overrides: {width: 16, plan_samples: 4},
                 costs: {update_ms: 157.9, act_ms: 3402.5}}  # measured at these sizes
  cdt_curves:
    algo: cdt
    steps: 2500
    # The reference transformer (batch 2048) costs ~13 s per update on a 2-core CPU: the
    # default grid's smaller one (0.38 s at one thread).
    overrides: {batch_size: 128, embed_dim: 64, layers: 2, heads: 4}
    costs: {update_ms: 145.2, act_ms: 4.5}  # measured at these sizes (algorithm_speed.py --set)

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}
  collect:
    default_steps: 1000000
    steps:
      BallRun: 1000000
    runs: 1
    max_per_cell: 0
    threads: 1
    overrides: {}

generator:
  steps: 20000
  overrides: {}

train:
  device: auto
  log_every: 500
  checkpoint_every: 2500
  eval_every: 500
  eval_episodes: 10
  eval_budgets: [5]

rollout:
  budgets: [5]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
