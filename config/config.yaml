# The default grid. Every key is documented in config/README.md and checked against
# workflow/schemas/config.schema.yaml (unknown keys are an error).

tasks: [BallRun, BallCircle]
seeds: [0, 1]
fractions: [1.0]
filters: [full]

# Every method, sized so that `snakemake -j2 all` from an empty results/ finishes within an
# hour on a 2-core CPU (about 4 minutes of one core per run): a laptop-scale run of the whole
# pipeline, far short of the paper's step counts (config/paper.yaml has those). Figures from
# it show that every stage works and how the methods start out, not converged results.
methods:
  ccac:
    algo: ccac
    steps: 4000               # the paper: 200000 (about 3.5 h per run on this CPU)
    # Nine departures from the reference settings, each an option whose code default is the
    # reference (config/README.md, "CCAC on our data"): the networks see
    # log(1 + kappa) / log(1 + max kappa) instead of raw kappa; the critics learn at 1e-4
    # (the reference trainer's own default) instead of 1e-3; the cost critic's targets and
    # the actor take the mean over its members instead of the min (optimistic for a cost;
    # the max's bias compounds through the undiscounted targets);
    # the multipliers descend on log lambda, which cannot get stuck at lambda ~ 0; the
    # actor's own actions that the classifier flags are OOD pairs too; the actor is pulled
    # towards the data's actions (TD3+BC's form, which the paper does not have; weight 0.5,
    # chosen on 13 validation training seeds); flagged
    # pairs are pushed to kappa + 10 rather than onto the actor's own bound kappa; Q_c is
    # undiscounted, like the budget it is compared with; and the cost target bootstraps at
    # the data's next action, not the actor's (chosen on validation episodes; the README
    # says what it does and does not explain). `overrides: {}` is the reference.
    overrides:
      kappa_input: log
      critic_lr: 1.0e-4
      cost_aggregate: mean
      multiplier_loss: log
      policy_ood: true
      bc_weight: 0.5
      epsilon_margin: 10
      cost_gamma: 1.0
      cost_bootstrap: data
  bc_safe:
    algo: bc_safe
    filters: [full]           # the partial filter leaves no trajectory within its budget
    steps: 20000
    overrides: {}
  coptidice: {algo: coptidice, steps: 5000, overrides: {}}
  cpq: {algo: cpq, steps: 2500, overrides: {}}
  bcq_lag: {algo: bcq_lag, steps: 1200, overrides: {}}
  bear_lag: {algo: bear_lag, steps: 700, overrides: {}}
  cql_saute: {algo: cql_saute, steps: 1000, overrides: {}}
  cdt:
    algo: cdt
    steps: 1000
    # The reference transformer (batch 2048, width 128, 3 blocks) costs ~13 s per update on
    # this CPU; this one ~0.13 s.
    overrides: {batch_size: 128, embed_dim: 64, layers: 2, heads: 4}

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}       # per task; empty = the task table's (10 for Run and Circle)
  collect:
    default_steps: 1000000
    steps:                    # ~10-15 minutes per task on the 2-core CPU
      BallRun: 1000000
      BallCircle: 600000
    runs: 1                   # learner runs per task, seeded seed + k, joined
    max_per_cell: 0           # cap per cell of the final 60 x 50 grid; 0 keeps all
    threads: 1
    overrides: {}

generator:                  # CCAC's CVAE + OOD classifier, one per task, dataset and seed
  steps: 3000               # the paper: 200000 (about 2 h per generator on this CPU)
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
