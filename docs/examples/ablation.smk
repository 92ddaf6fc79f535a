# A figure over chosen entries: the worked example of docs/reference/extending.md, included by
# docs/examples/ablation.yaml's `extra_rules`. It uses the workflow's helpers (full_rollouts,
# GRID_DIGEST) and the `ccac report fig5` command, so it holds no logic of its own.

ABLATION_ENTRIES = ["ccac", "ccac_scalar_lambda"]  # the entries to draw side by side

_missing = [name for name in ABLATION_ENTRIES if name not in config["methods"]]
if _missing:
    raise ValueError(f"docs/examples/ablation.smk: the grid has no entry {', '.join(_missing)} "
                     f"(its entries: {', '.join(config['methods'])})")


rule ablation_lambda_c:
    """CCAC with its OOD multiplier a network of kappa (the paper) and a scalar, side by side
    on the whole dataset: normalised reward and cost at each task's evaluation budget."""
    input:
        full_rollouts(ABLATION_ENTRIES),
    output:
        png="results/figures/ablation-lambda-c.png",
        csv="results/tables/ablation-lambda-c.csv",
    log:
        "results/logs/report/ablation-lambda-c.log",
    params:
        grid=GRID_DIGEST,
    conda:
        "../../workflow/envs/ccac.yaml"
    shell:
        "ccac report fig5 --grid-digest {params.grid} --rollouts {input:q} "
        "--out {output.png:q} --table-out {output.csv:q} "
        "--title 'The OOD multiplier: a network of kappa or a scalar' > {log:q} 2>&1"
