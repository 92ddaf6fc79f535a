# The default grid. Every key is documented in config/README.md and checked against
# workflow/schemas/config.schema.yaml (unknown keys are an error).

tasks: [BallRun, BallCircle]
seeds: [0, 1, 2]
fractions: [1.0]
filters: [full]

methods:
  ccac:
    algo: ccac
    steps: 20000              # the paper: 200000 (about 3.5 h per run on this CPU)
    # Three departures from the reference settings, under which the cost critic collapses on
    # our data (config/README.md, "CCAC on our data"): the networks see kappa / max kappa
    # instead of raw kappa, the critics learn at 1e-4 (the reference trainer's own default)
    # instead of 1e-3, and the cost critic's targets and the actor take the max over its
    # members (pessimistic for a cost) instead of the min. `overrides: {}` is the reference.
    overrides:
      kappa_input: normalised
      critic_lr: 1.0e-4
      cost_aggregate: max
  bc_safe:
    algo: bc_safe
    filters: [full]           # the partial filter leaves no trajectory within its budget
    steps: 100000
    overrides: {}

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}       # per task; empty = the task table's (10 for Run and Circle)
  collect:
    default_steps: 1000000
    steps:                    # ~10-15 minutes per task on the 2-core CPU
      BallRun: 1000000
      BallCircle: 600000
    threads: 1
    overrides: {}

generator:                  # CCAC's CVAE + OOD classifier, one per task, dataset and seed
  steps: 10000              # the paper: 200000 (about 2 h per generator on this CPU)
  overrides: {}

train:
  device: auto
  log_every: null            # null = the CLI default
  checkpoint_every: null     # null = no checkpoints
  eval_every: null           # null = no periodic evaluation (training curves only)
  eval_episodes: null

rollout:
  budgets: [3, 5, 7, 9]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
