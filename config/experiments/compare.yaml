# The comparison of docs/findings/recipe-vs-tuned.md: the reference CCAC recipe at the schedule
# of docs/findings/recipe-convergence.md (20000 generator + 20000 policy steps), the nine-departure `ccac_tuned` and BC-safe,
# three seeds on both tasks, budgets 3 / 5 / 7 / 9 with 20 evaluation episodes each:
#   .venv/bin/snakemake -j2 all --configfile config/experiments/compare.yaml
# That schedule is longer than the default grid's (10000 + 15000 steps), so none of the
# default grid's runs is reused. About 6 h on 2 cores from an empty results/.
# Self-contained: every key is set here.

tasks: [BallRun, BallCircle]
seeds: [0, 1, 2]
fractions: [1.0]
filters: [full]

methods:
  ccac:
    algo: ccac
    steps: 20000
    overrides: {}
  ccac_tuned:                 # nine departures and a frozen generator, as the defaults of
    algo: ccac_tuned          # `ccac settings ccac_tuned`: kappa_input log, critic_lr 1e-4,
    steps: 4000               # cost_aggregate mean, multiplier_loss log, policy_ood, bc_weight
    overrides: {}             # 0.5, epsilon_margin 10, cost_gamma 1, cost_bootstrap data
  bc_safe:
    algo: bc_safe
    filters: [full]
    steps: 20000
    overrides: {}

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}
  collect:
    default_steps: 1000000
    steps:
      BallRun: 1000000
      BallCircle: 600000
    runs: 1
    max_per_cell: 0
    threads: 1
    overrides: {}

generator:
  steps: 20000
  overrides: {}

train:
  device: auto
  log_every: null
  checkpoint_every: 2500
  eval_every: null
  eval_episodes: null

rollout:
  budgets: [3, 5, 7, 9]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
