# Snakemake on a SLURM cluster, through snakemake-executor-plugin-slurm (in environment.txt):
#
#   snakemake all --profile profiles/slurm --configfile config/paper.yaml
#
# Site settings go on the command line or in a copy of this file: the account and partition
# (`--default-resources slurm_account=ACC slurm_partition=PART`, or `slurm-no-account: true`),
# and `slurm-status-command: squeue` where the cluster keeps no accounting database (sacct).
# tests/slurm/smoke-grid.sh runs the smoke grid with this profile on a one-node Slurm.
executor: slurm
jobs: 200                   # jobs queued at once
# No cap on a job's threads: without it a dry run (-n) caps them at one core and prints
# OMP_NUM_THREADS=1 for the training jobs that set-threads gives 4.
cores: 1024
keep-going: true            # a failed job leaves no output; the rest of the grid goes on
latency-wait: 60            # seconds to wait for a job's outputs on a shared file system
rerun-incomplete: true
printshellcmds: true
# A job killed at its time limit (or preempted) is submitted again, up to twice. Training and
# generator jobs resume from their checkpoint (train.checkpoint_every), and each attempt's
# time limit is the estimate times the attempt's number (workflow/rules/common.smk). Where a
# partition caps the time limit, say so in a grid add-on, `cluster: {max_runtime: MINUTES}`:
# no job then asks for more, and a training or generator job estimated longer runs as a chain
# of attempts, its rule's retries raised to what the chain needs, plus these 2.
retries: 2
# The CPU rollouts (a few minutes each; 3600 of them in the paper grid) go to the cluster 16 to
# a job (16 cores and 16 x 4 GB, side by side, about one rollout's time); a planner's rollout (FISOR,
# TREBI: hours on a GPU) is a job of its own. A group asks for one core per rollout: where
# the partition's nodes have fewer than 16, give their count instead (a larger group pends).
group-components:
  - rollouts=16

# Per job unless the rule sizes it: mem_mb in MiB, runtime in minutes. The torch rules
# (train, train_generator, rollout, rollout_switch) and the collection size their runtime from
# their steps and the measured costs in workflow/costs.yaml; they hold one GPU unless
# `train.device` is cpu. --cpus-per-task is each job's threads (set-threads below).
default-resources:
  mem_mb: 2000
  runtime: 30

# Threads of a job: OMP_NUM_THREADS of its torch, and its --cpus-per-task on Slurm.
set-threads:
  train: 4
  train_generator: 4

set-resources:
  dataset_collect_run:
    mem_mb: 4000
  dataset_raw:
    mem_mb: 8000
  dataset_filter:
    mem_mb: 4000
  train_generator:
    mem_mb: 8000
  train:
    mem_mb: 16000
  rollout:
    mem_mb: 4000
  rollout_switch:
    mem_mb: 4000
