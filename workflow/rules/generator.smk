# CCAC's generator stage: a CVAE and an OOD classifier pre-trained on the training dataset,
# which the policy stage fine-tunes (or, with generator_mode=frozen, uses as it is). One
# generator per task, dataset and seed; with train.checkpoint_every it checkpoints and resumes.


rule train_generator:
    """Train the constraint-conditioned VAE and the classifier with `ccac train-generator`."""
    input:
        data=training_data,
    output:
        "results/generators/{task}/{filter}-p{fraction}/seed{seed}.pt",
    log:
        "results/logs/generator/{task}/{filter}-p{fraction}/seed{seed}.log",
    params:
        steps=config["generator"]["steps"],
        overrides=set_options(config["generator"].get("overrides")),
        device=torch_device(),
        checkpoint=generator_checkpoint_option(),
    priority: generator_priority
    threads: 1
    resources:
        gpu=gpu_count,
        runtime=generator_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac train-generator --data {input.data:q} --out {output:q} --steps {params.steps} "
        "--seed {wildcards.seed} --device {params.device} {params.checkpoint} "
        "{params.overrides} --quiet "
        "> {log:q} 2>&1"
