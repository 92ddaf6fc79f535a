# One GPU machine, local execution, with the GPU settings of config/experiments/gpu.yaml:
#
#   .venv/bin/snakemake all --profile profiles/gpu \
#       --configfile config/paper.yaml config/experiments/gpu.yaml
#
# The add-on puts the torch jobs on CUDA and stacks the seeds of BC-safe, BCQ-Lag and CCAC
# (and CCAC's generators) into one job each (`train.runs_per_job`), whose one batched update
# serves every run; `gpu=4` below lets four such jobs share the card at once. The other
# algorithms train one run per job; the rollouts act on the CPU but for the planners'.
# Raise `gpu` while the card's memory and utilisation allow (`nvidia-smi`), and `cores` to
# the machine's (the CPU rollouts and the collection fill them).
cores: 16
resources:
  - gpu=4
keep-going: true
rerun-incomplete: true
printshellcmds: true
retries: 1
