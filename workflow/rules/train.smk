# Offline training: one run directory per task, method, dataset and seed.


rule train:
    """Train the method's algorithm on the (filtered) dataset with `ccac train`."""
    input:
        data=training_data,
        generator=generator_input,
    output:
        policy="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/policy.pt",
        config="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/config.json",
        train_log="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/train_log.csv",
    log:
        "results/logs/train/{task}/{method}/{filter}-p{fraction}/seed{seed}.log",
    params:
        run_dir=lambda wildcards, output: os.path.dirname(output.policy),
        algo=lambda wildcards: method_setting(wildcards, "algo"),
        steps=lambda wildcards: method_setting(wildcards, "steps"),
        budget=lambda wildcards: method_setting(wildcards, "budget", eval_budget(wildcards.task)),
        overrides=lambda wildcards: set_options(method_setting(wildcards, "overrides")),
        options=train_options,
        generator=generator_option,
    priority: train_priority
    threads: 1
    resources:
        gpu=gpu_count,
        runtime=train_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac train --algo {params.algo} --data {input.data:q} --out {params.run_dir:q} "
        "--steps {params.steps} --seed {wildcards.seed} --budget {params.budget} "
        "{params.generator} {params.options} {params.overrides} --quiet > {log:q} 2>&1"
