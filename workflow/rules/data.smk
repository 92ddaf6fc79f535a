# Datasets: one raw dataset per task (imported from DSRL or collected online), the filtered
# variants the grid trains on, and a JSON summary of each (for the report).


rule dataset_collect_run:
    """One online learner run (docs/reference/data.md); run k is seeded with the data seed + k."""
    output:
        "results/data/{task}/runs/run{run}.parquet",
    log:
        "results/logs/data/{task}/runs/run{run}.log",
    params:
        steps=collect_steps,
        seed=lambda wildcards: config["data"]["seed"] + int(wildcards.run),
        overrides=set_options(config["data"]["collect"].get("overrides")),
    threads: config["data"]["collect"]["threads"]
    resources:
        runtime=collect_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac collect --task {wildcards.task} --steps {params.steps} --seed {params.seed} "
        "--out {output:q} {params.overrides} --quiet > {log:q} 2>&1"


rule dataset_raw:
    """The task's whole dataset: DSRL's file when $DSRL_DATASET_DIR holds it, else the
    collection runs joined (and thinned on DSRL's final grid when max_per_cell is set)."""
    input:
        dsrl=dsrl_file,
        runs=collection_runs,
    output:
        "results/data/{task}/full.parquet",
    log:
        "results/logs/data/{task}/full.log",
    params:
        max_per_cell=config["data"]["collect"]["max_per_cell"],
        seed=config["data"]["seed"],
    conda:
        "../envs/ccac.yaml"
    shell:
        "if [ -n '{input.dsrl}' ]; then "
        "ccac dataset import {input.dsrl:q} {output:q} --task {wildcards.task}; "
        "else "
        "ccac dataset merge {input.runs:q} --out {output:q} "
        "--max-per-cell {params.max_per_cell} --seed {params.seed}; "
        "fi > {log:q} 2>&1"


rule dataset_filter:
    """Partial-data filter (drop trajectories with cost below the threshold) and/or density
    filter (keep a fraction of the trajectories, spread over the cost-reward plane)."""
    input:
        "results/data/{task}/full.parquet",
    output:
        "results/data/{task}/{filter}-p{fraction}.parquet",
    log:
        "results/logs/data/{task}/{filter}-p{fraction}.log",
    params:
        options=filter_options,
        seed=config["data"]["filter_seed"],
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac dataset filter {input:q} {output:q} {params.options} --seed {params.seed} "
        "> {log:q} 2>&1"


rule dataset_info:
    """Episodes, transitions, return quantiles and safe shares of a dataset, as JSON."""
    input:
        "results/data/{task}/{dataset}.parquet",
    output:
        "results/data/{task}/{dataset}.info.json",
    log:
        "results/logs/data/{task}/{dataset}.info.log",
    conda:
        "../envs/ccac.yaml"
    shell:
        "ccac dataset info {input:q} --json > {output:q}.tmp 2> {log:q} "
        "&& mv {output:q}.tmp {output:q}"
