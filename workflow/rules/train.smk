# Offline training: one run directory per task, method, dataset and seed.


# Methods trained in stacked jobs (`train.runs_per_job` > 1) are left to the rules below.
rule train:
    """Train the method's algorithm on the (filtered) dataset with `ccac train`."""
    wildcard_constraints:
        method=f"(?!(?:{STACKED_METHODS})/)[^/]+" if STACKED_METHODS else "[^/]+",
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
    retries: train_retries()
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


# One rule per group of seeds (`seed_groups()`): each job trains the group's runs of one
# method in one process (`ccac train --seeds`), each run in its own folder as above.
for _seeds in seed_groups() if STACKED_METHODS else []:
    _label = "_".join(map(str, _seeds))

    rule:
        name:
            f"train_seeds_{_label}"
        wildcard_constraints:
            method=f"(?:{STACKED_METHODS})",
        input:
            data=training_data,
            generators=seed_group_generators(_seeds),
        output:
            policy=stacked_outputs(_seeds, "policy.pt"),
            config=stacked_outputs(_seeds, "config.json"),
            train_log=stacked_outputs(_seeds, "train_log.csv"),
        log:
            f"results/logs/train/{{task}}/{{method}}/{{filter}}-p{{fraction}}/seeds{_label}.log",
        params:
            outs=lambda wildcards, output: " ".join(
                f"--out {shlex.quote(os.path.dirname(p))}" for p in output.policy),
            seeds=",".join(map(str, _seeds)),
            algo=lambda wildcards: method_setting(wildcards, "algo"),
            steps=lambda wildcards: method_setting(wildcards, "steps"),
            budget=lambda wildcards: method_setting(wildcards, "budget", eval_budget(wildcards.task)),
            overrides=lambda wildcards: set_options(method_setting(wildcards, "overrides")),
            options=train_options,
            generators=lambda wildcards, input: " ".join(
                f"--generator {shlex.quote(path)}" for path in input.generators),
        priority: train_priority
        retries: train_retries(len(_seeds))
        threads: 1
        resources:
            gpu=gpu_count,
            runtime=seed_group_runtime(_seeds, train_ms),
        conda:
            "../envs/ccac.yaml"
        shell:
            "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
            "ccac train --algo {params.algo} --data {input.data:q} {params.outs} "
            "--steps {params.steps} --seeds {params.seeds} --budget {params.budget} "
            "{params.generators} {params.options} {params.overrides} --quiet > {log:q} 2>&1"
