# The default grid. Every key is documented in config/README.md and checked against
# workflow/schemas/config.schema.yaml (unknown keys are an error).

tasks: [BallRun, BallCircle]
seeds: [0, 1]
fractions: [1.0]
filters: [full]

# Every method. The reference CCAC recipe dominates the cost: its generator pre-training (20000
# steps, about 33 minutes of one core per task and seed) and its 20000 policy steps (about 80
# minutes each), so `snakemake -j2 all` from an empty results/ takes about six hours on a
# 2-core AMD EPYC (each update 2-3x as long on a 2-core 2.0 GHz Intel Xeon). docs/findings.md
# (section 1) says how the schedule was chosen and what it shows; the baselines run at
# laptop-scale step counts (minutes each), far short of the paper's (config/paper.yaml has
# those), chosen from their training curves where measured (docs/baselines-parity.md, the
# last section), so their figures show how they start out, not converged results.
methods:
  ccac:                       # the reference recipe: every setting at its default, the
    algo: ccac                # generator pre-trained and then fine-tuned beside the policy
    steps: 20000              # the paper: 200000
    overrides: {}
  ccac_tuned:
    algo: ccac
    steps: 4000
    # Nine departures from the reference, chosen at 4000 steps with a frozen 3000-step
    # generator (docs/findings.md, section 5), each an option whose code default is the
    # reference: log-scaled kappa input, critic lr 1e-4, the mean of the cost ensemble,
    # multipliers that descend on log lambda, the actor's own flagged actions as OOD pairs,
    # a TD3+BC-style pull towards the data's actions, OOD pairs pushed 10 past the actor's
    # bound, an undiscounted cost critic, and a cost target bootstrapped at the data's next
    # action. Its generator is the grid's (20000 steps), used as it is.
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
      generator_mode: frozen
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
  # FISOR's BallRun curve had not flattened by 1200 steps (docs/new-baselines.md): the most
  # the grid affords, ~30 minutes of one core for its 4 runs on the AMD machine (733 ms per
  # update at one thread on the Intel machine).
  fisor: {algo: fisor, steps: 1500, overrides: {}}
  # VOCE: 1.84 s per update at one thread on the Intel machine (its CQL terms score 31
  # actions per state for each critic); its BallRun curve: docs/new-baselines.md.
  voce: {algo: voce, steps: 1000, overrides: {}}
  # TREBI plans every step with 64 windows of a 4-million-weight U-Net, 14 s per state on one
  # core: the grid's 4 x 20 episodes per run would take days. Here a smaller model plans with
  # 4 windows (9 s per rollout step of 20 episodes; about 80 minutes of one Intel core per
  # run, rollouts included), on BallRun only; docs/new-baselines.md.
  trebi:
    algo: trebi
    tasks: [BallRun]
    steps: 1500
    overrides: {width: 16, plan_samples: 4}
  cdt:
    algo: cdt
    steps: 2500
    # The reference transformer (batch 2048, width 128, 3 blocks) costs ~13 s per update on
    # a 2-core CPU; this one ~0.13 s (AMD, 2 threads), 0.38 s (Intel, 1 thread).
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
  steps: 20000              # the paper: 200000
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
