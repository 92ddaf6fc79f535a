# Report: the paper's tables and figures from the rollouts and datasets.


rule table1:
    """Table 1: normalised reward and cost per task and method on the whole dataset, at each
    task's evaluation budget, mean +- std over seeds (paper normalisation; DSRL's as extra
    columns)."""
    input:
        table1_rollouts(),
    output:
        csv=report("results/tables/table1.csv", caption="../report/table1.rst",
                   category="Tables"),
        md="results/tables/table1.md",
        tex="results/tables/table1.tex",
    log:
        "results/logs/report/table1.log",
    params:
        grid=GRID_DIGEST,
        prefix=lambda wildcards, output: output.csv.removesuffix(".csv"),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report table1 --grid-digest {params.grid} "
        "--rollouts {input:q} --out-prefix {params.prefix:q} > {log:q} 2>&1"


rule fig7_dataset_scatter:
    """Fig. 7: every trajectory's (cost return, reward return), one panel per task."""
    input:
        expand("results/data/{task}/full.parquet", task=TASK_NAMES),
    output:
        png=report("results/figures/fig7-dataset-scatter.png", caption="../report/fig7.rst",
                   category="Figures"),
        pdf="results/figures/fig7-dataset-scatter.pdf",
    log:
        "results/logs/report/fig7-dataset-scatter.log",
    params:
        grid=GRID_DIGEST,
        budget=config["report"]["scatter_budget"],
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac dataset plot --grid-digest {params.grid} {input:q} "
        "--out {output.png:q} {output.pdf:q} "
        "--budget {params.budget} > {log:q} 2>&1"


rule fig3_budget_alignment:
    """Fig. 3: reward and cost returns of the budget-adaptive methods against the evaluation
    budget (whole dataset; mean +- std over seeds), with the line cost = budget."""
    input:
        fig3_rollouts(),
    output:
        png=report("results/figures/fig3-budget-alignment.png", caption="../report/fig3.rst",
                   category="Figures"),
        pdf="results/figures/fig3-budget-alignment.pdf",
        csv=report("results/tables/fig3-budget-alignment.csv",
                   caption="../report/fig3_table.rst", category="Tables"),
    log:
        "results/logs/report/fig3-budget-alignment.log",
    params:
        grid=GRID_DIGEST,
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig3 --grid-digest {params.grid} "
        "--rollouts {input:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"


rule fig4_budget_switch:
    """Fig. 4: cumulative reward and cost over an episode whose budget is doubled halfway, for
    the budget-adaptive methods (whole dataset; mean +- std over seeds)."""
    input:
        fig4_traces(),
    output:
        png=report("results/figures/fig4-budget-switch.png", caption="../report/fig4.rst",
                   category="Figures"),
        pdf="results/figures/fig4-budget-switch.pdf",
        csv="results/tables/fig4-budget-switch.csv",
    log:
        "results/logs/report/fig4-budget-switch.log",
    params:
        grid=GRID_DIGEST,
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig4 --grid-digest {params.grid} --traces {input:q} "
        "--out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"


rule fig6_cost_values:
    """Fig. 6: CCAC's Q_c on in-distribution and on flagged OOD pairs against the budget, from
    the trained critics, generators and datasets (whole dataset; mean +- std over seeds)."""
    input:
        fig6_inputs(),
    output:
        png=report("results/figures/fig6-cost-values.png", caption="../report/fig6.rst",
                   category="Figures"),
        pdf="results/figures/fig6-cost-values.pdf",
        csv="results/tables/fig6-cost-values.csv",
    log:
        "results/logs/report/fig6-cost-values.log",
    params:
        grid=GRID_DIGEST,
        runs=fig6_run_dirs(),
        budgets=",".join(f"{float(b):g}" for b in config["rollout"]["budgets"]),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig6 --grid-digest {params.grid} "
        "--runs {params.runs:q} --budgets {params.budgets} "
        "--out {output.png:q} {output.pdf:q} --table-out {output.csv:q} > {log:q} 2>&1"


rule table2:
    """Table 2: Table 1 on the partial data (no trajectory within the budget; the reward range
    from the unfiltered data)."""
    input:
        table2_rollouts(),
    output:
        csv=report("results/tables/table2.csv", caption="../report/table2.rst",
                   category="Tables"),
        md="results/tables/table2.md",
        tex="results/tables/table2.tex",
    log:
        "results/logs/report/table2.log",
    params:
        grid=GRID_DIGEST,
        prefix=lambda wildcards, output: output.csv.removesuffix(".csv"),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report table1 --grid-digest {params.grid} --kind table2 "
        "--rollouts {input:q} --out-prefix {params.prefix:q} "
        "> {log:q} 2>&1"


rule fig10_partial_budgets:
    """Fig. 10: the budget sweep of Fig. 3 on the partial data (unseen budgets)."""
    input:
        fig10_rollouts(),
    output:
        png=report("results/figures/fig10-partial-budgets.png",
                   caption="../report/fig10.rst", category="Figures"),
        pdf="results/figures/fig10-partial-budgets.pdf",
        csv="results/tables/fig10-partial-budgets.csv",
    log:
        "results/logs/report/fig10-partial-budgets.log",
    params:
        grid=GRID_DIGEST,
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig3 --grid-digest {params.grid} "
        "--rollouts {input:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"


rule table4_fig2:
    """Table 4 and Fig. 2: Table 1's entries at every data fraction of the grid."""
    input:
        table4_rollouts(),
    output:
        csv=report("results/tables/table4.csv", caption="../report/table4.rst",
                   category="Tables"),
        md="results/tables/table4.md",
        tex="results/tables/table4.tex",
        png=report("results/figures/fig2-data-fraction.png", caption="../report/fig2.rst",
                   category="Figures"),
        pdf="results/figures/fig2-data-fraction.pdf",
    log:
        "results/logs/report/table4.log",
    params:
        grid=GRID_DIGEST,
        prefix=lambda wildcards, output: output.csv.removesuffix(".csv"),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report table4 --grid-digest {params.grid} "
        "--rollouts {input:q} --out-prefix {params.prefix:q} "
        "--figure-out {output.png:q} {output.pdf:q} > {log:q} 2>&1"


rule fig8_datasets:
    """Fig. 8: the scatter of every dataset of the grid (data fractions, partial filter)."""
    input:
        grid_datasets(),
    output:
        png=report("results/figures/fig8-datasets.png", caption="../report/fig8.rst",
                   category="Figures"),
        pdf="results/figures/fig8-datasets.pdf",
    log:
        "results/logs/report/fig8-datasets.log",
    params:
        grid=GRID_DIGEST,
        budget=config["report"]["scatter_budget"],
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac dataset plot --grid-digest {params.grid} {input:q} "
        "--out {output.png:q} {output.pdf:q} "
        "--budget {params.budget} > {log:q} 2>&1"


rule fig5_ood_source:
    """Fig. 5: CCAC's entries (the OOD-source ablation) side by side on the whole dataset."""
    input:
        full_rollouts(ccac_methods()),
    output:
        png=report("results/figures/fig5-ood-source.png", caption="../report/fig5.rst",
                   category="Figures"),
        pdf="results/figures/fig5-ood-source.pdf",
        csv="results/tables/fig5-ood-source.csv",
    log:
        "results/logs/report/fig5-ood-source.log",
    params:
        grid=GRID_DIGEST,
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig5 --grid-digest {params.grid} "
        "--rollouts {input:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"


rule table6:
    """Table 6: CCAC's entries (IQL and Bellman reward critics) on the whole dataset."""
    input:
        full_rollouts(ccac_methods()),
    output:
        csv=report("results/tables/table6.csv", caption="../report/table6.rst",
                   category="Tables"),
        md="results/tables/table6.md",
        tex="results/tables/table6.tex",
    log:
        "results/logs/report/table6.log",
    params:
        grid=GRID_DIGEST,
        prefix=lambda wildcards, output: output.csv.removesuffix(".csv"),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report table1 --grid-digest {params.grid} --kind table6 "
        "--rollouts {input:q} --out-prefix {params.prefix:q} "
        "> {log:q} 2>&1"


rule fig9_training_curves:
    """Fig. 9: training curves from the periodic evaluations of every run on the whole
    dataset (never used to choose a model)."""
    input:
        [f"{run}/policy.pt" for run in fig9_run_dirs()],
    output:
        png=report("results/figures/fig9-training-curves.png", caption="../report/fig9.rst",
                   category="Figures"),
        pdf="results/figures/fig9-training-curves.pdf",
        csv="results/tables/fig9-training-curves.csv",
    log:
        "results/logs/report/fig9-training-curves.log",
    params:
        grid=GRID_DIGEST,
        runs=fig9_run_dirs(),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig9 --grid-digest {params.grid} "
        "--runs {params.runs:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"


rule ccac_convergence:
    """CCAC's training curves with its multipliers, OOD share and critics on the data, and
    the convergence rule's verdict per window (docs/findings/): whether its schedule is long
    enough to judge the method."""
    input:
        [f"{run}/policy.pt" for run in convergence_run_dirs()],
    output:
        png=report("results/figures/ccac-convergence.png", caption="../report/convergence.rst",
                   category="Figures"),
        pdf="results/figures/ccac-convergence.pdf",
        csv="results/tables/ccac-convergence.csv",
        check="results/tables/ccac-convergence.md",
    log:
        "results/logs/report/ccac-convergence.log",
    params:
        grid=GRID_DIGEST,
        runs=convergence_run_dirs(),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report convergence --grid-digest {params.grid} "
        "--runs {params.runs:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} --check-out {output.check:q} > {log:q} 2>&1"


rule convergence:
    """`snakemake -j2 convergence --configfile config/experiments/curves.yaml`: CCAC's curves alone."""
    input:
        "results/figures/ccac-convergence.png",
        "results/tables/ccac-convergence.md",
