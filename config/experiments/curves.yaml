# Training curves of the reference CCAC recipe (the paper's Fig. 9 at our scale): is training
# long enough to judge? BallRun and BallCircle, seed 0, the generator pre-trained for 20000
# steps and then fine-tuned beside 50000 policy steps, with a checkpoint, a periodic evaluation
# (budgets 3 / 5 / 7 / 9, 10 episodes each, environment seeds no final rollout uses) and the
# critics' and multipliers' figures at every 2500 steps:
#   .venv/bin/snakemake -j2 convergence --configfile config/experiments/curves.yaml
# (about 3.5 h on 2 cores: the two runs side by side, one thread each). The periodic
# evaluations draw the curves only; nothing is chosen from them.
# Self-contained: every key is set here.

tasks: [BallRun, BallCircle]
seeds: [0]
fractions: [1.0]
filters: [full]

methods:
  ccac_curves:                # the reference recipe under its own name: its runs are longer
    algo: ccac                # than the other grids' `ccac`, so they live beside them
    steps: 50000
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
