# CCAC's generator stage: a CVAE and an OOD classifier pre-trained on the training dataset,
# which the policy stage fine-tunes (or, with generator_mode=frozen, uses as it is). One
# generator per task, dataset and seed; with train.checkpoint_every it checkpoints and resumes.


# With `train.runs_per_job` above 1 the generators, too, train in stacked jobs (below).
rule train_generator:
    """Train the constraint-conditioned VAE and the classifier with `ccac train-generator`."""
    wildcard_constraints:
        seed="(?!)" if seed_groups() else r"\d+",
    input:
        data=training_data,
    output:
        "results/generators/{task}/{filter}-p{fraction}/seed{seed}.pt",
    log:
        "results/logs/generator/{task}/{filter}-p{fraction}/seed{seed}.log",
    params:
        steps=config["generator"]["steps"],
        overrides=set_options(config["generator"].get("overrides")),
        device=device_options(),
        loop=loop_options(),
    priority: generator_priority
    retries: generator_retries()
    threads: 1
    resources:
        gpu=gpu_count,
        runtime=generator_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac train-generator --data {input.data:q} --out {output:q} --steps {params.steps} "
        "--seed {wildcards.seed} {params.device} {params.loop} "
        "{params.overrides} --quiet "
        "> {log:q} 2>&1"


# One rule per group of seeds (`seed_groups()`): the group's generators for one task and
# dataset in one process (`ccac train-generator --seeds`), each its own file and logs.
for _seeds in seed_groups():
    _label = "_".join(map(str, _seeds))

    rule:
        name:
            f"train_generators_{_label}"
        input:
            data=training_data,
        output:
            [f"results/generators/{{task}}/{{filter}}-p{{fraction}}/seed{s}.pt" for s in _seeds],
        log:
            f"results/logs/generator/{{task}}/{{filter}}-p{{fraction}}/seeds{_label}.log",
        params:
            outs=lambda wildcards, output: " ".join(f"--out {shlex.quote(p)}" for p in output),
            seeds=",".join(map(str, _seeds)),
            steps=config["generator"]["steps"],
            overrides=set_options(config["generator"].get("overrides")),
            device=device_options(),
            loop=loop_options(),
        priority: seed_group_priority(_seeds, generator_priority)
        retries: generator_retries(len(_seeds))
        threads: 1
        resources:
            gpu=gpu_count,
            runtime=seed_group_runtime(_seeds, generator_ms),
        conda:
            "../envs/ccac.yaml"
        shell:
            "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
            "ccac train-generator --data {input.data:q} {params.outs} --steps {params.steps} "
            "--seeds {params.seeds} {params.device} {params.loop} "
            "{params.overrides} --quiet "
            "> {log:q} 2>&1"
