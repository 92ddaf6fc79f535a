# CCAC reproduction workflow: datasets -> training -> rollouts -> tables and figures.
#
#   snakemake -j2 all                                  # the default grid (config/config.yaml)
#   snakemake -j2 all --configfile config/smoke.yaml   # the tiny grid the tests run
#   snakemake --report results/report.html             # every table and figure, captioned
#
# Every rule calls one `ccac` subcommand; every output lives under results/. The keys of the
# config are documented in config/README.md and checked by workflow/schemas/config.schema.yaml.

import os

from snakemake.utils import min_version, validate

min_version("9.0")


# A grid file is the whole grid. The default grid is read only when no --configfile is given,
# so `--configfile config/paper.yaml` runs the paper's grid and nothing of the default's
# (Snakemake would otherwise merge the two key by key). It is found beside this Snakefile, so
# `--directory DIR` runs the default grid too. `--config KEY=VALUE` still applies on top of
# either.
DEFAULT_GRID = os.path.join(workflow.basedir, "config", "config.yaml")

if not workflow.overwrite_configfiles:

    configfile: DEFAULT_GRID



validate(config, "workflow/schemas/config.schema.yaml")


# `snakemake --report results/report.html`: every table and figure with its caption.
report: "workflow/report/workflow.rst"

# Real DSRL data, when present: $DSRL_DATASET_DIR/<EnvId>-<Cmax>-<ntraj>.hdf5 is imported
# instead of collecting a dataset online (DSRL's own default cache is ~/.dsrl/datasets).
DSRL_DATASET_DIR = os.environ.get("DSRL_DATASET_DIR", "~/.dsrl/datasets")


# Cheap jobs that run where Snakemake runs, not as cluster jobs.
localrules:
    all,
    dataset_info,
    table1,
    fig7_dataset_scatter,
    fig3_budget_alignment,
    fig4_budget_switch,
    fig6_cost_values,
    table2,
    fig10_partial_budgets,
    table4_fig2,
    fig8_datasets,
    fig5_ood_source,
    table6,
    fig9_training_curves,
    ccac_convergence,
    convergence,


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/generator.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/rollout.smk"
include: "workflow/rules/report.smk"


warn_of_jobs_over_the_limit()
stop_local_jobs_on_interrupt()


# The grid's own rule files (`extra_rules`, docs/reference/extending.md): a table or a figure
# over chosen entries, added without touching the workflow.
for extra_rules in config["extra_rules"]:
    include: os.path.join(workflow.basedir, extra_rules)


rule all:
    input:
        grid_dataset_infos(),
        grid_rollouts(),
        "results/tables/table1.csv",
        "results/tables/table1.md",
        "results/tables/table1.tex",
        "results/figures/fig7-dataset-scatter.png",
        "results/figures/fig7-dataset-scatter.pdf",
        experiment_targets(),
    default_target: True
