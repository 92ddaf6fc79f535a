# An ablation as one grid entry, and a figure of its own: the worked example of
# docs/reference/extending.md. An add-on to a grid, not a grid on its own:
#   .venv/bin/snakemake -j2 all results/figures/ablation-lambda-c.png \
#       --configfile config/config.yaml docs/examples/ablation.yaml
# The default grid's runs are reused; this adds two CCAC runs (one per seed) and their
# rollouts. tests/test_workflow.py runs this file on the smoke grid, its steps cut to 50.

methods:
  # CCAC with one scalar OOD multiplier in place of the network of kappa: does the OOD term
  # need to depend on the budget? Everything else as the grid's `ccac` entry.
  ccac_scalar_lambda:
    algo: ccac
    tasks: [BallRun]
    filters: [full]
    fractions: [1.0]
    steps: 15000
    overrides: {lambda_c: scalar}

# Rule files of this grid's own, included after the workflow's rules.
extra_rules: [docs/examples/ablation.smk]
