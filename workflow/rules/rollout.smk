# Evaluation: budget-conditioned rollouts of every trained policy.


rule rollout:
    """Roll a trained policy out at the configured budgets (one row per episode)."""
    input:
        policy="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/policy.pt",
        config="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/config.json",
        reference=reference_data,
    output:
        "results/rollouts/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet",
    log:
        "results/logs/rollout/{task}/{method}/{filter}-p{fraction}/seed{seed}.log",
    params:
        run_dir=lambda wildcards, input: os.path.dirname(input.policy),
        budgets=rollout_budgets,
        episodes=config["rollout"]["episodes"],
        seed=lambda wildcards: config["rollout"]["seed_offset"] + int(wildcards.seed),
        reference=reference_option,
        device=rollout_device_options,
    group:
        rollout_group
    threads: 1
    resources:
        gpu=rollout_gpu_count,
        runtime=rollout_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac rollout --policy {params.run_dir:q} --task {wildcards.task} "
        "--budgets {params.budgets} --episodes {params.episodes} --seed {params.seed} "
        "--out {output:q} {params.reference} {params.device} --quiet > {log:q} 2>&1"


rule rollout_switch:
    """Fig. 4: roll a budget-adaptive policy out at the task's evaluation budget, doubled
    halfway through each episode; one row per time step."""
    input:
        policy="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/policy.pt",
        config="results/runs/{task}/{method}/{filter}-p{fraction}/seed{seed}/config.json",
        reference=reference_data,
    output:
        episodes="results/rollouts-switch/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet",
        trace="results/traces-switch/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet",
    log:
        "results/logs/rollout-switch/{task}/{method}/{filter}-p{fraction}/seed{seed}.log",
    params:
        run_dir=lambda wildcards, input: os.path.dirname(input.policy),
        switch=switch_option,
        episodes=config["rollout"]["episodes"],
        seed=lambda wildcards: config["rollout"]["seed_offset"] + int(wildcards.seed),
        reference=reference_option,
        device=rollout_device_options,
    group:
        rollout_group
    threads: 1
    resources:
        gpu=rollout_gpu_count,
        runtime=switch_runtime,
    conda:
        "../envs/ccac.yaml"
    shell:
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}; "
        "ccac rollout --policy {params.run_dir:q} --task {wildcards.task} {params.switch} "
        "--episodes {params.episodes} --seed {params.seed} --out {output.episodes:q} "
        "--trace-out {output.trace:q} {params.reference} {params.device} --quiet "
        "> {log:q} 2>&1"
