# The default grid: what `snakemake -j2 all` runs, sized to finish within three hours on a
# 2-core laptop-class CPU (how long it took and what it gave: docs/findings/default-grid-run.md;
# why it holds what it holds: docs/reference/default-grid.md). Every key is documented in
# config/README.md and checked against workflow/schemas/config.schema.yaml (unknown keys are an
# error). A grid file given with --configfile replaces this one whole.
#
# What it holds: the paper's method and its baselines as their published code runs them. One
# task, BallRun, the one whose reference CCAC training curve has been measured
# (docs/findings/recipe-convergence.md: its cost settles in a cheap phase from about 15000 policy
# steps); two training seeds, so every row of Table 1 has a spread; CCAC as its authors run it
# and the seven OSRL baselines as OSRL's code runs them, each at the steps its BallRun training
# curve chose (docs/findings/baseline-curves.md). Left out, each with a grid of its own:
# the corrected forms of four OSRL baselines (config/experiments/corrected_baselines.yaml, which
# adds them to this grid); BallCircle (CCAC's curve there has not settled by 50000 steps) and
# `ccac_tuned` (config/experiments/compare.yaml); FISOR, VOCE and TREBI, whose affordable
# schedules here are 0.15-3% of their authors' and whose evaluation alone (TREBI plans every
# step) would double the grid's time (config/experiments/baseline_curves.yaml, config/paper.yaml).

tasks: [BallRun]
seeds: [0, 1]
fractions: [1.0]
filters: [full]

methods:
  ccac:                       # the reference recipe: every setting at its default, the
    algo: ccac                # generator pre-trained and then fine-tuned beside the policy
    steps: 15000              # the paper: 200000; BallRun's curve entered its cheap phase here
    overrides: {}
  bc_safe:
    algo: bc_safe
    filters: [full]           # the partial filter leaves no trajectory within its budget
    steps: 20000
    overrides: {}
  coptidice: {algo: coptidice, steps: 12000, overrides: {}}
  cpq: {algo: cpq, steps: 2500, overrides: {}}
  bcq_lag: {algo: bcq_lag, steps: 2000, overrides: {}}
  bear_lag: {algo: bear_lag, steps: 2000, overrides: {}}
  cql_saute: {algo: cql_saute, steps: 2500, overrides: {}}
  cdt:
    algo: cdt
    steps: 2500
    # The reference transformer (batch 2048, width 128, 3 blocks) costs ~13 s per update on
    # a 2-core CPU; this one ~0.13 s (AMD, 2 threads), 0.38 s (Intel, 1 thread).
    overrides: {batch_size: 128, embed_dim: 64, layers: 2, heads: 4}
    # Its own measured costs (benchmarks/algorithm_speed.py --algos cdt --threads 1 --clock cpu
    # with these four --set's), so its time limit and queue place are not the reference's.
    costs: {update_ms: 145.2, act_ms: 4.5}

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}       # per task; empty = the task table's (10 for Run and Circle)
  collect:
    default_steps: 1000000
    steps:                    # a tenth of DSRL's 10M (docs/reference/tasks.md), ~10 min of one core
      BallRun: 1000000
    runs: 1                   # learner runs per task, seeded seed + k, joined
    max_per_cell: 0           # cap per cell of the final 60 x 50 grid; 0 keeps all
    threads: 1
    overrides: {}

generator:                  # CCAC's CVAE + OOD classifier, one per task, dataset and seed
  steps: 10000              # the paper: 200000; fine-tuned beside the policy afterwards
  overrides: {}

train:
  device: auto
  log_every: null            # null = the CLI default
  checkpoint_every: 2500     # the CCAC and generator jobs are long: resume, losing <= 2500 steps
  eval_every: null           # null = no periodic evaluation (training curves only)
  eval_episodes: null

rollout:
  budgets: [3, 5, 7, 9]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
