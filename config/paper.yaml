# The paper's full grid: the eight Bullet-Safety-Gym tasks and the two Velocity tasks x 3 seeds x 4 data fractions
# x {whole data, partial data} x every method, at the reference step counts. Far beyond a
# laptop: about 3-4 h per CCAC run on a 2-core CPU, so run it on a cluster or a GPU box.
#   .venv/bin/snakemake -n all --configfile config/paper.yaml   # list the jobs
# Self-contained, like every grid file: every key is set here, and nothing of
# config/config.yaml joins it.
# Not expressible per task yet: the reference trains CCAC for 100k steps on CarRun and 300k on
# DroneCircle, with batch 1024 on CarRun; this grid uses 200k and 512 everywhere.

tasks: [BallRun, CarRun, DroneRun, AntRun, BallCircle, CarCircle, DroneCircle, AntCircle,
        HopperVelocity, HalfCheetahVelocity]
seeds: [0, 1, 2]
fractions: [1.0, 0.75, 0.5, 0.25]
filters: [full, partial]

methods:
  ccac:                       # the reference recipe (every setting at its default; the
    algo: ccac                # generator pre-trained, then fine-tuned beside the policy)
    steps: 200000
    overrides: {}
  bc_safe:
    algo: bc_safe
    filters: [full]           # the partial filter leaves no trajectory within its budget
    steps: 100000
    overrides: {}
  cql_saute: {algo: cql_saute, steps: 200000, overrides: {}}
  fisor: {algo: fisor, steps: 1000001, overrides: {}}   # the authors' iterations
  voce: {algo: voce, steps: 30000, overrides: {}}       # the authors' 3000 epochs of 10
  trebi:                      # the authors' diffusion steps; no periodic evaluation: its
    algo: trebi               # planner takes ~90 s an act call on 10 states, so 100 of them
    steps: 1000000            # would add ~240,000 CPU-hours (benchmarks/grid_cost.py)
    eval_every: null
    overrides: {}
  bcq_lag: {algo: bcq_lag, steps: 100000, overrides: {}}
  bear_lag: {algo: bear_lag, steps: 300000, overrides: {}}
  cpq: {algo: cpq, steps: 100000, overrides: {}}
  coptidice: {algo: coptidice, steps: 100000, overrides: {}}
  # Where OSRL's code departs from its method's paper, the corrected form beside the entry
  # the paper ran (docs/reference/baselines-osrl.md).
  bcq_lag_fixed: {algo: bcq_lag_fixed, steps: 100000, overrides: {}}
  bear_lag_fixed: {algo: bear_lag_fixed, steps: 300000, overrides: {}}
  cpq_fixed: {algo: cpq_fixed, steps: 100000, overrides: {}}
  coptidice_fixed: {algo: coptidice_fixed, steps: 100000, overrides: {}}
  cdt:                        # the reference sizes, spelled out over the default's small ones
    algo: cdt
    steps: 100000
    overrides: {batch_size: 2048, embed_dim: 128, layers: 3, heads: 8}
  # Fig. 5's OOD-source ablation and Table 6's IQL reward critic: the reference recipe with
  # one setting changed, on the whole dataset. (`ccac_tuned` of config/experiments/compare.yaml, chosen
  # at 4000 steps, is not part of the paper's grid.)
  ccac_offline:
    algo: ccac
    filters: [full]
    fractions: [1.0]
    steps: 200000
    overrides: {ood_source: offline}
  ccac_both:
    algo: ccac
    filters: [full]
    fractions: [1.0]
    steps: 200000
    overrides: {ood_source: both}
  ccac_no_ood:
    algo: ccac
    filters: [full]
    fractions: [1.0]
    steps: 200000
    overrides: {ood_source: none}
  ccac_iql:
    algo: ccac
    filters: [full]
    fractions: [1.0]
    steps: 200000
    overrides: {reward_critic: iql}

data:
  seed: 0
  filter_seed: 0
  partial_threshold: {}       # the task table's: 10 for Run and Circle, 20 for Velocity
  collect:
    # No length here: each task collects as long as DSRL's own learner ran on it
    # (`dsrl_collect_steps`, docs/reference/tasks.md): 10M steps, AntRun and DroneCircle 26M,
    # AntCircle 54M, the Velocity tasks 30M; 1.2-22 hours of one core each.
    steps: {}
    runs: 1
    max_per_cell: 0
    threads: 1
    overrides: {}

generator:
  steps: 200000               # the reference M
  overrides: {}

train:
  device: auto                # CUDA when present
  log_every: null
  checkpoint_every: 10000     # long runs: resume after a preempted job
  eval_every: 10000           # Fig. 9's training curves (never used to choose a model)
  eval_episodes: 10

rollout:
  budgets: [3, 4, 5, 6, 7, 8, 9]
  episodes: 20
  seed_offset: 1000

report:
  scatter_budget: 5
