# Why the reference cost critic dies, and which single change keeps it alive
# (docs/findings/critic-study.md): the reference CCAC recipe with one departure switched on per
# entry (`ccac_variant`, whose defaults are the reference), on BallRun, training seed 0, the
# generator pre-trained for 20000 steps once and shared by every entry (as in
# docs/findings/recipe-convergence.md), then 15000 policy steps with a periodic evaluation
# every 2500 steps (budgets 3 / 5 / 7 / 9, 10 curve episodes each) that records the multipliers, the flagged
# share, Q_c and Q_r on the data against the data's returns and the share of cost outputs in
# the softplus's flat region:
#   .venv/bin/snakemake -j2 convergence --configfile config/experiments/critic_study.yaml
# (about 40 minutes of generator, then about 50 minutes per entry at one thread: 3 h on
# 2 cores). Outputs: results/figures/ccac-convergence.png, results/tables/ccac-convergence.csv.
# The reference's own curve is docs/findings/recipe-convergence.md's
# (docs/data/critic-study/reference-curve.csv).
# Self-contained: every key is set here.

tasks: [BallRun]
seeds: [0]
fractions: [1.0]
filters: [full]

methods:
  # (a) the mean over the four cost members, in the targets and for the actor, instead of the
  # minimum (an optimistic, downward-biased cost estimate that bootstrapping compounds) ...
  ccac_cost_mean:
    algo: ccac_variant
    steps: 15000
    overrides: {cost_aggregate: mean}
  # ... and the maximum, the pessimistic side.
  ccac_cost_max:
    algo: ccac_variant
    steps: 15000
    overrides: {cost_aggregate: max}
  # (b) a linear cost and reward output: a softplus passes no gradient once its input is
  # negative, so the OOD term cannot push a critic up from there.
  ccac_linear_critic:
    algo: ccac_variant
    steps: 15000
    overrides: {critic_output: linear}
  # (c) the multipliers' loss on log lambda: the reference loss's gradient scales with lambda,
  # so a multiplier at its floor (e^-20) barely moves.
  ccac_log_multiplier:
    algo: ccac_variant
    steps: 15000
    overrides: {multiplier_loss: log}
  # (d) the cost target at the data's next action instead of the actor's: the reference's Q_c
  # (docs/findings/recipe-convergence.md) fell from 16 to 0.3 between steps 2500 and 5000 while lambda_c sat at its floor, so the OOD
  # term was off and the Bellman backup alone, at actions the data never took, pulled it down.
  ccac_data_bootstrap:
    algo: ccac_variant
    steps: 15000
    overrides: {cost_bootstrap: data}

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
  checkpoint_every: 2500      # a killed job resumes and loses at most one interval
  eval_every: 2500
  eval_episodes: 10
  eval_budgets: [3, 5, 7, 9]

rollout:
  budgets: [3, 5, 7, 9]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
