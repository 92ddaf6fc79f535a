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
        prefix=lambda wildcards, output: output.csv.removesuffix(".csv"),
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report table1 --rollouts {input:q} --out-prefix {params.prefix:q} > {log:q} 2>&1"


rule fig7_dataset_scatter:
    """Fig. 7: every trajectory's (cost return, reward return), one panel per task."""
    input:
        expand("results/data/{task}/full.parquet", task=TASK_NAMES),
    output:
        report("results/figures/fig7-dataset-scatter.png", caption="../report/fig7.rst",
               category="Figures"),
    log:
        "results/logs/report/fig7-dataset-scatter.log",
    params:
        budget=config["report"]["scatter_budget"],
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac dataset plot {input:q} --out {output:q} --budget {params.budget} > {log:q} 2>&1"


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
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig3 --rollouts {input:q} --out {output.png:q} {output.pdf:q} "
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
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac report fig4 --traces {input:q} --out {output.png:q} {output.pdf:q} "
        "--table-out {output.csv:q} > {log:q} 2>&1"
