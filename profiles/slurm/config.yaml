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
keep-going: true            # a failed job leaves no output; the rest of the grid goes on
latency-wait: 60            # seconds to wait for a job's outputs on a shared file system
rerun-incomplete: true
printshellcmds: true

# Per job unless a rule is named below: mem_mb in MiB, runtime in minutes.
default-resources:
  mem_mb: 2000
  runtime: 30
  cpus_per_task: 1

# Threads are what a job's torch uses (OMP_NUM_THREADS); on Slurm they become --cpus-per-task.
set-threads:
  train: 4
  train_generator: 4

# The training rules ask for one GPU each (`ccac train --device auto` takes CUDA when the job
# has one). The paper's schedules (200k steps) take about 3.5 h per CCAC run on a CPU.
set-resources:
  dataset_collect_run:
    mem_mb: 4000
    runtime: 240
  dataset_raw:
    mem_mb: 8000
    runtime: 30
  dataset_filter:
    mem_mb: 4000
    runtime: 30
  train_generator:
    mem_mb: 8000
    runtime: 240
    gpu: 1
  train:
    mem_mb: 16000
    runtime: 720
    gpu: 1
  rollout:
    mem_mb: 4000
    runtime: 60
