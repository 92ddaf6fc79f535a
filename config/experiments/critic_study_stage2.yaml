# Stage 2 of the critic study (docs/findings/critic-study.md): the one entry whose cost critic
# stayed alive on BallRun seed 0, on BallCircle seed 0 and BallRun seeds 1 and 2, at the same
# schedule (a 20000-step generator per task and seed, then 15000 policy steps with a periodic
# evaluation every 2500 steps at budgets 3 / 5 / 7 / 9, 10 curve episodes each). The grid
# spans both tasks and seeds 0-2; the three runs of stage 2 are asked for by name:
#   .venv/bin/snakemake -j2 results/runs/BallRun/ccac_data_bootstrap/full-p1.0/seed1/policy.pt \
#       results/runs/BallRun/ccac_data_bootstrap/full-p1.0/seed2/policy.pt \
#       results/runs/BallCircle/ccac_data_bootstrap/full-p1.0/seed0/policy.pt \
#       --configfile config/experiments/critic_study_stage2.yaml
# (the targets before --configfile, which takes every word after it as a config file).
# (about 2.5 h on 2 cores: a BallCircle collection, three generators, three policy runs).
# Self-contained: every key is set here.

tasks: [BallRun, BallCircle]
seeds: [0, 1, 2]
fractions: [1.0]
filters: [full]

methods:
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
      BallCircle: 600000        # as docs/findings/recipe-convergence.md's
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
