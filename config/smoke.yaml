# A tiny grid that runs every stage in a few minutes (tests/test_workflow.py runs it):
#   .venv/bin/snakemake -j2 all --configfile config/smoke.yaml --directory /tmp/ccac-smoke
# Self-contained: every key is set here, so it does not depend on config/config.yaml.

tasks: [BallRun, HopperVelocity]   # a Run task and a Velocity task
seeds: [0]
fractions: [1.0, 0.5]       # 0.5 for Table 4 / Fig. 2 (CCAC and BC-safe only, see below)
filters: [full, partial]

methods:
  ccac:                       # the reference recipe: every setting at its default, the
    algo: ccac                # generator fine-tuned beside the policy
    steps: 50
    overrides: {}
  ccac_tuned:                 # compare.yaml's nine departures, generator frozen
    algo: ccac_tuned
    tasks: [BallRun]          # the variants run on one task: every algorithm runs on both
    filters: [full]
    fractions: [1.0]
    steps: 50
    overrides: {}
  bc_safe:
    algo: bc_safe
    filters: [full]           # the partial filter leaves no trajectory within its budget
    steps: 200
    overrides: {}
  # The other baselines, a few steps each: enough to run every algorithm through the DAG.
  # On BallRun only: CCAC and BC-safe take the Velocity task through every stage (CCAC its
  # budget-adaptive figures too); every job starts a Python, and CI time is short.
  cql_saute: {algo: cql_saute, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
              overrides: {batch_size: 64}}
  bcq_lag: {algo: bcq_lag, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
            overrides: {batch_size: 64}}
  bear_lag: {algo: bear_lag, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
             overrides: {batch_size: 64}}
  cpq: {algo: cpq, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
        overrides: {batch_size: 64}}
  coptidice: {algo: coptidice, tasks: [BallRun], filters: [full], fractions: [1.0],
              steps: 20, overrides: {batch_size: 64}}
  cdt: {algo: cdt, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
        overrides: {batch_size: 64}}
  # The paper's other three baselines on BallRun only (enough to run each through the DAG;
  # CI time is short), TREBI's planner at toy sizes: its reference plans cost seconds per step.
  fisor: {algo: fisor, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
          overrides: {batch_size: 64, critic_batch: 32}}
  voce: {algo: voce, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 20,
         overrides: {batch_size: 64, action_samples: 8, cql_samples: 4}}
  trebi: {algo: trebi, tasks: [BallRun], filters: [full], fractions: [1.0], steps: 10,
          overrides: {batch_size: 16, horizon: 4, width: 16, levels: 2, diffusion_steps: 3,
                      plan_samples: 2, guide_steps: 1}}
  # An ablation is one more entry (config/README.md): CCAC without its OOD term (Fig. 5). It
  # needs no generator, and the workflow test checks that it gets its own row in Table 1.
  ccac_no_ood:
    algo: ccac
    tasks: [BallRun]
    filters: [full]
    fractions: [1.0]
    steps: 50
    overrides: {ood_source: none}
  ccac_iql:                   # Table 6: CCAC with an IQL reward critic
    algo: ccac
    tasks: [BallRun]
    filters: [full]
    fractions: [1.0]
    steps: 50
    overrides: {reward_critic: iql}

data:
  seed: 0
  filter_seed: 0
  closest_fraction: true      # the tiny data cannot hold an exact half on the grid
  partial_threshold:         # drop only cost-free trajectories, so the tiny data keeps some
    BallRun: 1
    HopperVelocity: 1
  collect:
    default_steps: 3000
    steps:
      BallRun: 3000
      HopperVelocity: 3000    # the untrained Hopper falls within ~20 steps: ~150 episodes
    runs: 2                   # two learner runs, joined: the merge stage runs too
    max_per_cell: 0
    threads: 1
    overrides: {}

generator:                  # CCAC's CVAE + OOD classifier, one per task, dataset and seed
  steps: 50
  overrides: {}

train:
  device: cpu
  log_every: 50
  checkpoint_every: null     # null = no checkpoints
  eval_every: 10             # Fig. 9's training curves (never used to choose a model)
  eval_episodes: 1

rollout:
  budgets: [5]
  task_budgets:
    HopperVelocity: [5]       # and its evaluation budget 10 (the task table's: 3, 6, ..., 18)
  episodes: 2
  seed_offset: 1000

report:
  scatter_budget: 5
