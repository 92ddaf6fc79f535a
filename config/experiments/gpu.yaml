# The GPU settings of a grid (an add-on: it changes no entry), for profiles/gpu:
#   .venv/bin/snakemake all --profile profiles/gpu --configfile config/paper.yaml config/experiments/gpu.yaml
# Every torch job on CUDA, its time limit sized from the GPU estimates of workflow/costs.yaml;
# the seeds of each method with a stacked form trained together, three to a job (the paper
# grid's three seeds): one batched update for the three runs, each still in its own folder.
# `benchmarks/grid_cost.py config/paper.yaml --runs-per-job 3` prices it.
train:
  device: cuda
  runs_per_job: 3
