"""Dry runs of the grids: the jobs each lists, their commands, time limits, threads and GPUs,
the add-ons, and the cluster profile (nothing runs; see test_workflow.py for the real run).

Every dry run happens in a temporary working directory (``--directory``)."""

from __future__ import annotations

import json
import re

import pytest
import yaml

from ccac.data import dataset

from workflow_support import (ADDONS, DEFAULT_CONFIG, REPO, SMOKE_CONFIG, SNAKEFILE, as_from_the_repository,
                              assert_lists_exactly_its_runs, dry_run, job_counts, snakemake,
                              write_config)


# ---------------------------------------------------------------------------------------------
# (b) dry runs list the expected jobs


def test_dry_run_of_the_default_grid(tmp_path):
    # As the README runs it: no --configfile. The default grid is found beside the Snakefile,
    # whatever the working directory.
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-n", "-p",
                       "all", cwd=tmp_path)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    config = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert_lists_exactly_its_runs(output, config)
    n_tasks, n_seeds = len(config["tasks"]), len(config["seeds"])

    def runs(entries):  # an entry may restrict its tasks (TREBI: BallRun only)
        return sum(len(entry.get("tasks", config["tasks"])) * n_seeds for entry in entries)

    n_runs = runs(config["methods"].values())
    n_generators = n_tasks * n_seeds  # one per CCAC run
    n_collect = n_tasks * config["data"]["collect"]["runs"]
    n_switch = runs(entry for entry in config["methods"].values()
                    if entry["algo"] in ("ccac", "cql_saute", "cdt", "trebi"))
    assert job_counts(output) == {
        "dataset_collect_run": n_collect, "dataset_raw": n_tasks, "dataset_info": n_tasks,
        "train_generator": n_generators,
        "train": n_runs, "rollout": n_runs, "table1": 1, "fig7_dataset_scatter": 1,
        "fig3_budget_alignment": 1, "rollout_switch": n_switch, "fig4_budget_switch": 1,
        "fig6_cost_values": 1, "all": 1,
        "total": n_collect + 2 * n_tasks + n_generators + 2 * n_runs + n_switch + 6,
    }
    # Fig. 4's protocol: BallRun's budget 5 is doubled at half its horizon of 100 steps.
    assert "--budgets 5 --switch 50:10" in output
    for task in config["tasks"]:
        steps = config["data"]["collect"]["steps"][task]
        runs = [f"results/data/{task}/runs/run{k}.parquet"
                for k in range(config["data"]["collect"]["runs"])]
        for k, run in enumerate(runs):
            assert (f"ccac collect --task {task} --steps {steps} --seed {k} --out {run}"
                    in output)
        assert (f"ccac dataset merge {' '.join(runs)} --out results/data/{task}/full.parquet "
                f"--max-per-cell 0 --seed 0") in output
        for seed in config["seeds"]:
            assert f"results/rollouts/{task}/bc_safe/full-p1.0/seed{seed}.parquet" in output
            assert (f"--data results/data/{task}/full.parquet "
                    f"--out results/runs/{task}/bc_safe/full-p1.0/seed{seed}") in output
    # the tables and figures record the grid that made them (ccac/provenance.py)
    assert re.search(r"ccac report table1 --grid-digest [0-9a-f]{12} --rollouts", output)
    # CCAC as its authors run it.
    assert_reference_ccac(output, config)
    # Long jobs checkpoint: the generator and training jobs resume after a kill.
    assert f"--checkpoint-every {config['train']['checkpoint_every']}" in output
    # The paper's normalisation always takes its reward range from the unfiltered data.
    assert output.count("--reference-data results/data/") == n_runs + n_switch
    # The training and generator jobs take train.device and hold one `gpu` each
    # (--resources gpu=N bounds them); the rollouts act on the CPU (no planner here).
    device_jobs = n_runs + n_generators
    assert output.count(f"--device {config['train']['device']} ") == device_jobs
    assert output.count("resources: tmpdir=/tmp, gpu=1") == device_jobs
    assert output.count("--device cpu ") == n_runs + n_switch


def test_job_time_limits_follow_steps_and_measured_costs(tmp_path):
    """Each training and generator job's `runtime` (Slurm's time limit, minutes) is its steps
    times workflow/costs.yaml's measured ms per update, times the margin, plus start-up."""
    import math

    costs = yaml.safe_load((REPO / "workflow" / "costs.yaml").read_text())
    config = yaml.safe_load(DEFAULT_CONFIG.read_text())
    result = dry_run(tmp_path, DEFAULT_CONFIG)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    limits = _limits(output)

    def expected(work_ms):
        return math.ceil(costs["start_minutes"] + costs["margin"] * work_ms / 60000)

    for name, entry in config["methods"].items():
        # A resized entry (the default grid's small CDT) is priced at its own measured cost.
        update_ms = entry.get("costs", {}).get("update_ms", costs["update_ms"][entry["algo"]])
        assert limits[("train", name)] == {expected(entry["steps"] * update_ms)}, name
    work = config["generator"]["steps"] * costs["generator_update_ms"]
    assert limits[("train_generator", None)] == {expected(work)}
    work = config["data"]["collect"]["steps"]["BallRun"] * costs["collect_step_ms"]["BallRun"]
    assert limits[("dataset_collect_run", None)] == {expected(work)}


def _limits(output: str) -> dict[tuple, set[int]]:
    """{(rule, method): the runtimes its jobs ask for} of a dry run's printout."""
    limits = {}
    for block in output.split("\n\n"):
        rule = re.search(r"rule (\w+):", block)
        runtime = re.search(r"resources: .*runtime=(\d+)", block)
        method = re.search(r"method=(\w+)", block)
        if rule and runtime:
            limits.setdefault((rule.group(1), method.group(1) if method else None),
                              set()).add(int(runtime.group(1)))
    return limits


def test_a_partitions_limit_caps_every_job_and_gpu_jobs_are_sized_from_gpu_figures(tmp_path):
    """Under `cluster.max_runtime` no job asks for more (the long ones run as chains of
    attempts); on `train.device: cuda` a training job is sized from the GPU estimate."""
    import math

    costs = yaml.safe_load((REPO / "workflow" / "costs.yaml").read_text())
    config = yaml.safe_load(DEFAULT_CONFIG.read_text())
    capped = tmp_path / "capped.yaml"
    capped.write_text(yaml.safe_dump({"cluster": {"max_runtime": 30}}))
    result = dry_run(tmp_path, DEFAULT_CONFIG, "--configfile", str(DEFAULT_CONFIG), str(capped))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    limits = _limits(output)
    assert max(max(v) for v in limits.values()) == 30  # CCAC's run alone needs far more
    # The collection keeps no checkpoint to resume from, so its estimate over the limit is
    # said at once.
    work = config["data"]["collect"]["steps"]["BallRun"] * costs["collect_step_ms"]["BallRun"]
    minutes = math.ceil(costs["start_minutes"] + costs["margin"] * work / 60000)
    assert minutes > 30
    assert (f"warning: collections on 1 task(s) (BallRun) are estimated at up to {minutes} "
            "minutes, over cluster.max_runtime (30)") in output
    gpu = tmp_path / "gpu.yaml"
    gpu.write_text(yaml.safe_dump({"train": {**config["train"], "device": "cuda"}}))
    result = dry_run(tmp_path, DEFAULT_CONFIG, "--configfile", str(DEFAULT_CONFIG), str(gpu))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    entry = config["methods"]["ccac"]
    launch_ms = costs["update_ops"]["ccac"] * costs["gpu_launch_us"] / 1000
    flop_ms = costs["update_gflop"]["ccac"] / costs["gpu_tflops"]
    expected = math.ceil(costs["start_minutes"]
                         + costs["margin"] * entry["steps"] * max(launch_ms, flop_ms) / 60000)
    assert _limits(output)[("train", "ccac")] == {expected}


def test_the_longest_chain_of_work_is_scheduled_first(tmp_path):
    """Priorities are estimated minutes: a training job's own, a generator's plus the longest
    CCAC run waiting on it, so `-j2` starts the generator-then-CCAC chain before the baselines
    and the grid does not end on one long job with a core idle."""
    config = write_config(tmp_path / "grid.yaml", **{"train.eval_every": None}, methods={
        "bc_safe": {"algo": "bc_safe", "steps": 1000, "overrides": {}},
        "ccac": {"algo": "ccac", "steps": 1000, "overrides": {}},
        "ccac_offline": {"algo": "ccac", "steps": 3000, "overrides": {"ood_source": "offline"}},
        "small_cdt": {"algo": "cdt", "steps": 1000, "costs": {"update_ms": 60.0},
                      "overrides": {"embed_dim": 64}}})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    priority, runtime = {}, {}
    for block in output.split("\n\n"):
        rule = re.search(r"rule (\w+):", block)
        found = re.search(r"priority: (\d+)", block)
        limit = re.search(r"runtime=(\d+)", block)
        if rule and limit and rule.group(1) in ("train", "train_generator"):
            method = re.search(r"method=(\w+)", block)
            key = (rule.group(1), method.group(1) if method else None)
            priority[key] = int(found.group(1)) if found else 0
            runtime[key] = int(limit.group(1))
    for key in [k for k in priority if k[0] == "train"]:
        assert priority[key] == runtime[key], key
    # The offline-OOD entry needs no generator, so only `ccac` waits on it.
    assert priority[("train_generator", None)] == (runtime[("train_generator", None)]
                                                   + runtime[("train", "ccac")])
    assert priority[("train_generator", None)] > max(priority[("train", "ccac")],
                                                     priority[("train", "bc_safe")])
    # Priced at its own cost: 10 min start-up + 3 x 1000 x 60 ms.
    assert runtime[("train", "small_cdt")] == 13


def test_periodic_evaluation_is_set_per_method(tmp_path):
    """A method's own `eval_every` replaces train.eval_every for it alone; Fig. 9 then plots
    the methods that have curves."""
    config = write_config(tmp_path / "curves.yaml", **{"train.eval_every": None}, methods={
        "bc_safe": {"algo": "bc_safe", "steps": 10, "overrides": {}},
        "bc_safe_curve": {"algo": "bc_safe", "steps": 10, "eval_every": 5, "overrides": {}}})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    lines = [line for line in output.splitlines() if "ccac train --algo bc_safe " in line]
    assert lines and all(("--eval-every 5" in line) == ("/bc_safe_curve/" in line)
                         for line in lines)
    fig9 = output[output.index("rule fig9_training_curves"):].split("\n\n")[0]
    assert "bc_safe_curve" in fig9 and "/bc_safe/" not in fig9


def test_a_cpu_grid_holds_no_gpu(tmp_path):
    result = dry_run(tmp_path, write_config(tmp_path / "cpu.yaml", **{"train.device": "cpu"}))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    assert "gpu=1" not in output and "--device cpu " in output


def _jobs(output: str, rule: str) -> list[tuple[str, str]]:
    """(resources line, shell command) of each job of ``rule`` in a dry run's printout."""
    jobs, current = [], None
    for line in output.splitlines():
        stripped = line.strip()
        if stripped.startswith("rule "):
            current = stripped == f"rule {rule}:"
            resources = None
        elif current and stripped.startswith("resources:"):
            resources = stripped
        elif current and stripped.startswith("Shell command:"):
            jobs.append((resources, stripped))
    return jobs


def _planner(command: str) -> bool:
    return "/fisor/" in command or "/trebi/" in command


def test_tf32_reaches_every_torch_stage_on_the_device_only_when_the_grid_asks(tmp_path):
    for tf32 in (None, True):
        changes = {"train.device": "auto"} | ({} if tf32 is None else {"train.tf32": tf32})
        result = dry_run(tmp_path, write_config(tmp_path / "grid.yaml", **changes))
        output = result.stdout + result.stderr
        assert result.returncode == 0, output[-3000:]
        device_jobs = _jobs(output, "train") + _jobs(output, "train_generator")
        assert device_jobs and all(("--tf32" in command) == bool(tf32)
                                   for _, command in device_jobs)
        assert all("--device cpu" in command and "--tf32" not in command
                   for _, command in _jobs(output, "rollout") if not _planner(command))


def test_a_dry_run_through_the_cluster_profile_shows_the_jobs_threads(tmp_path):
    """The profile's set-threads (4 for training) reach the printed commands of a dry run,
    which without a `cores` setting caps every job at one thread."""
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-n", "-p",
                       "all", "--configfile", str(write_config(tmp_path / "grid.yaml")),
                       "--profile", str(REPO / "profiles" / "slurm"), cwd=tmp_path)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    threads = yaml.safe_load((REPO / "profiles/slurm/config.yaml").read_text())["set-threads"]
    train = [command for _, command in _jobs(output, "train")]
    assert train and all(f"OMP_NUM_THREADS={threads['train']} " in c for c in train)


def test_only_the_planners_rollouts_hold_a_gpu(tmp_path):
    """A diffusion planner acts on the GPU; every other policy's rollout runs on the CPU,
    holds no GPU, and shares a cluster job with other rollouts (group `rollouts`)."""
    result = dry_run(tmp_path, write_config(tmp_path / "grid.yaml", **{"train.device": "auto"}))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    rollouts = _jobs(output, "rollout")
    planners = [job for job in rollouts if _planner(job[1])]
    others = [job for job in rollouts if not _planner(job[1])]
    assert len(planners) == 2 and others  # the smoke grid's FISOR and TREBI
    assert all("gpu=1" in resources and "--device auto" in command
               for resources, command in planners)
    assert all("gpu=0" in resources and "--device cpu" in command
               for resources, command in others)
    assert all("gpu=1" in resources for resources, _ in _jobs(output, "train"))


def test_dry_run_lists_the_papers_full_grid(tmp_path):
    paper = REPO / "config" / "paper.yaml"
    # As a cluster user types it: the grid file alone, no --replace-workflow-config.
    as_from_the_repository(tmp_path)
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-n", "-p",
                       "all", "--configfile", str(paper), cwd=tmp_path, timeout=900)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    config = yaml.safe_load(paper.read_text())
    # The paper's grid alone: no `ccac_tuned`, TREBI at its authors' sizes.
    assert_lists_exactly_its_runs(output, config)
    assert "ccac_tuned" not in output and "--set width=" not in output
    assert len(config["tasks"]) == 10 and len(config["fractions"]) == 4
    tasks, seeds, fractions = 10, 3, 4
    # The 10 baselines, the 4 corrected forms of OSRL's and CCAC; BC-safe runs on the
    # whole-data filter only, the others on both filters; the 4 CCAC variants on the whole
    # dataset only.
    runs_per_task_seed = 14 * 2 * fractions + fractions + 4
    counts = job_counts(output)
    assert counts["train"] == counts["rollout"] == tasks * seeds * runs_per_task_seed == 3600
    # CCAC: one per dataset (the variants share the whole dataset's; ccac_no_ood needs none)
    assert counts["train_generator"] == tasks * seeds * 2 * fractions
    assert counts["dataset_raw"] == tasks
    # config/README.md's cost table counts the same jobs
    assert (f"{counts['train']:,} training runs, {counts['train_generator']:,} generators"
            in (REPO / "config" / "README.md").read_text())
    # Every experiment of the paper is a target of this grid.
    for rule in ("table1", "table2", "table4_fig2", "table6", "fig3_budget_alignment",
                 "fig4_budget_switch", "fig5_ood_source", "fig6_cost_values",
                 "fig7_dataset_scatter", "fig8_datasets", "fig9_training_curves",
                 "fig10_partial_budgets"):
        assert counts[rule] == 1, rule
    # The default grid's laptop-sized settings do not leak into the reference runs.
    assert "--set batch_size=128" not in output and "--set batch_size=2048" in output
    assert "--algo ccac --data results/data/BallRun/full.parquet" in output
    # The Velocity tasks roll out at their own budgets: Fig. 10's and the evaluation budget.
    assert "--budgets 3,6,9,10,12,15,18 " in output
    assert "--steps 20000 " not in output and "--steps 4000 " not in output
    assert_reference_ccac(output, config)


def assert_reference_ccac(output: str, config: dict) -> None:
    """The grid's `ccac` entry trains the reference recipe: no setting changed (the code's
    defaults fine-tune the generator beside the policy), with a pre-trained generator, and
    its variants change one setting each at most (besides `ccac_tuned`)."""
    assert config["methods"]["ccac"]["overrides"] == {}
    train_lines = [line for line in output.splitlines()
                   if "ccac train --algo ccac " in line and "/ccac/" in line]
    assert train_lines
    for line in train_lines:
        run = re.search(r"--out results/runs/(\w+)/ccac/(\w+)-p([0-9.]+)/seed(\d+)", line)
        assert run, line
        task, data, fraction, seed = run.groups()
        assert "--set" not in line, line
        assert (f"--generator results/generators/{task}/{data}-p{fraction}/seed{seed}.pt"
                in line), line
        assert f"--steps {config['methods']['ccac']['steps']} " in line
    assert f"--steps {config['generator']['steps']} " in output
    assert not config["generator"].get("overrides")


@pytest.mark.parametrize("grid", ["smoke.yaml", *sorted(
    f"experiments/{p.name}" for p in (REPO / "config" / "experiments").glob("*.yaml")
    if f"config/experiments/{p.name}" not in ADDONS)])
def test_a_grid_file_is_the_whole_grid(tmp_path, grid):
    """`--configfile GRID` runs GRID's runs and nothing of the default grid (Snakemake alone
    would merge the two key by key); the default and paper grids are checked above."""
    path = REPO / "config" / grid
    as_from_the_repository(tmp_path)
    result = dry_run(tmp_path, path)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    assert_lists_exactly_its_runs(output, yaml.safe_load(path.read_text()))


def test_the_gpu_addon_stacks_the_seeds_and_puts_the_torch_jobs_on_cuda(tmp_path):
    default = yaml.safe_load(DEFAULT_CONFIG.read_text())
    result = dry_run(tmp_path, DEFAULT_CONFIG, "--configfile", str(DEFAULT_CONFIG),
                     str(REPO / "config/experiments/gpu.yaml"))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    seeds = ",".join(str(s) for s in default["seeds"][:3])
    stacked = [line for line in output.splitlines() if "ccac train --algo ccac " in line]
    assert stacked and all(f"--seeds {seeds} " in line and "--device cuda" in line
                           for line in stacked)
    assert all("--device cpu" in command for _, command in _jobs(output, "rollout"))


@pytest.mark.parametrize("addon", [a for a in ADDONS if "methods" in yaml.safe_load(
    (REPO / a).read_text())])
def test_an_addon_adds_its_entries_to_the_default_grid(tmp_path, addon):
    """`--configfile config/config.yaml ADDON`: the default grid's runs, reused as they are,
    and the add-on's entries beside them."""
    default = yaml.safe_load(DEFAULT_CONFIG.read_text())
    extra = yaml.safe_load((REPO / addon).read_text())
    assert "tasks" not in extra  # an add-on, not a grid
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-n", "-p",
                       "all", "--configfile", str(DEFAULT_CONFIG), str(REPO / addon),
                       cwd=tmp_path)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    merged = {**default, **{k: v for k, v in extra.items() if k != "methods"},
              "methods": {**default["methods"], **extra["methods"]}}
    assert_lists_exactly_its_runs(output, merged)


def test_two_grid_files_merge_and_the_default_is_not_read(tmp_path):
    """Several --configfile files merge in order (a variant file over a grid); the default grid
    still stays out."""
    variant = tmp_path / "variant.yaml"
    variant.write_text(yaml.safe_dump({"seeds": [3]}))
    as_from_the_repository(tmp_path)
    result = dry_run(tmp_path, SMOKE_CONFIG, "--configfile", str(SMOKE_CONFIG), str(variant))
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    config = yaml.safe_load(SMOKE_CONFIG.read_text())
    config["seeds"] = [3]
    assert_lists_exactly_its_runs(output, config)


@pytest.mark.parametrize("key", ["rollout", "generator", "methods"])
def test_a_grid_file_without_a_required_key_names_it(tmp_path, key):
    config = yaml.safe_load(SMOKE_CONFIG.read_text())
    del config[key]
    path = tmp_path / "partial-grid.yaml"
    path.write_text(yaml.safe_dump(config))
    result = dry_run(tmp_path, path)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert f"'{key}' is a required property" in output, output[-3000:]
    assert not (tmp_path / "results").exists()


def test_dry_run_of_the_smoke_grid_runs_every_stage(tmp_path):
    result = dry_run(tmp_path, SMOKE_CONFIG)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert_reference_ccac(output, yaml.safe_load(SMOKE_CONFIG.read_text()))
    tasks = 2  # BallRun and HopperVelocity, each through every per-task stage
    per_task = {"dataset_collect_run": 2, "dataset_raw": 1, "dataset_filter": 3,
                "dataset_info": 4, "train_generator": 4, "train": 6, "rollout": 6,
                "rollout_switch": 1}
    # On BallRun only (their entries' `tasks`): the three CCAC variants and every baseline but
    # BC-safe (the budget-adaptive CQL-Sauté, CDT and TREBI with a switch rollout too).
    variants = {"train": 12, "rollout": 12, "rollout_switch": 6}
    reports = {"table1": 1, "fig7_dataset_scatter": 1, "fig3_budget_alignment": 1,
               "fig4_budget_switch": 1, "fig6_cost_values": 1, "table2": 1,
               "fig10_partial_budgets": 1, "table4_fig2": 1, "fig8_datasets": 1,
               "fig5_ood_source": 1, "table6": 1, "fig9_training_curves": 1,
               "ccac_convergence": 1, "all": 1}
    expected = {**{rule: tasks * n + variants.get(rule, 0) for rule, n in per_task.items()},
                **reports}
    assert job_counts(output) == {**expected, "total": sum(expected.values())}
    # The Velocity task rolls out at the smoke config's budget for it and its own 10, and its
    # Fig. 4 switch raises 10 to 20 halfway through its 1000 steps.
    assert "--budgets 5,10 " in output and "--budgets 10 --switch 500:20" in output
    # Fig. 3 takes the budget-adaptive methods only.
    fig3 = output[output.index("rule fig3_budget_alignment"):].split("\n\n")[0]
    for method, adaptive in (("ccac", True), ("cql_saute", True), ("cdt", True),
                             ("trebi", True), ("bc_safe", False), ("bcq_lag", False),
                             ("voce", False)):
        assert (f"results/rollouts/BallRun/{method}/full-p1.0/seed0.parquet" in fig3) == adaptive
    # Every baseline runs through the DAG once, on the full data.
    for method in ("cql_saute", "bcq_lag", "bear_lag", "cpq", "coptidice", "cdt", "fisor",
                   "voce", "trebi"):
        assert f"ccac train --algo {method} " in output
        assert f"results/rollouts/BallRun/{method}/full-p1.0/seed0.parquet" in output
        assert f"results/runs/BallRun/{method}/partial-p1.0" not in output
    assert ("ccac dataset filter results/data/BallRun/full.parquet "
            "results/data/BallRun/partial-p1.0.parquet --drop-safe-below 1") in output
    assert ("--out results/rollouts/BallRun/bc_safe/full-p1.0/seed0.parquet "
            "--reference-data results/data/BallRun/full.parquet") in output
    # The smoke config restricts BC-safe to the full data: no run on the partial data.
    assert "results/runs/BallRun/bc_safe/partial-p1.0" not in output
    # CCAC trains on both, each with the generator of its own dataset and seed.
    for dataset in ("full", "partial"):
        generator = f"results/generators/BallRun/{dataset}-p1.0/seed0.pt"
        assert f"--generator {generator}" in output
        assert f"--out {generator}" in output


def test_grid_with_fractions_and_an_ablation_entry(tmp_path):
    config = write_config(
        tmp_path / "grid.yaml", fractions=[1.0, 0.5], seeds=[0, 1],
        methods={"bc_safe": {"algo": "bc_safe", "steps": 10},
                 "bc_safe_wide": {"algo": "bc_safe", "steps": 10,
                                  "overrides": {"hidden_dim": 512}}})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    counts = job_counts(output)
    # 1 task x 2 filters x 2 fractions x 2 methods x 2 seeds
    assert counts["train"] == 16 and counts["rollout"] == 16
    assert counts["dataset_filter"] == 3  # full-p0.5, partial-p1.0, partial-p0.5
    assert "--drop-safe-below 1 --fraction 0.5" in output
    assert "--set hidden_dim=512" in output
    assert "results/runs/BallRun/bc_safe_wide/full-p0.5/seed1/policy.pt" in output


def test_runs_per_job_groups_the_seeds_of_stacked_methods_into_one_job(tmp_path):
    grid = write_config(tmp_path / "grouped.yaml", seeds=[0, 1, 2], **{"train.runs_per_job": 2})
    result = dry_run(tmp_path, grid)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    runs = "results/runs/BallRun/bc_safe/full-p1.0"
    grouped = [line for line in output.splitlines() if "ccac train --algo bc_safe" in line
               and "full-p1.0" in line]
    assert len(grouped) == 2, grouped
    assert f"--out {runs}/seed0 --out {runs}/seed1 " in grouped[0] + grouped[1]
    assert any("--seeds 0,1 " in line for line in grouped)
    assert any("--seeds 2 " in line and "--out " + runs + "/seed2 " in line for line in grouped)
    # A stacked CCAC job gets each seed's generator, in the seeds' order.
    stacked_ccac = [line for line in output.splitlines() if "ccac train --algo ccac " in line
                    and "--seeds 0,1 " in line and "ccac/full-p1.0/seed0 " in line]
    assert len(stacked_ccac) == 1, stacked_ccac
    assert ("--generator results/generators/BallRun/full-p1.0/seed0.pt --generator "
            "results/generators/BallRun/full-p1.0/seed1.pt ") in stacked_ccac[0]
    # So do the generators: one job per seed group, task and dataset.
    generators = [line for line in output.splitlines() if "ccac train-generator" in line
                  and "BallRun/full-p1.0/" in line]
    assert len(generators) == 2, generators
    assert ("--out results/generators/BallRun/full-p1.0/seed0.pt --out "
            "results/generators/BallRun/full-p1.0/seed1.pt ") in " ".join(generators)
    assert any("--seeds 2 " in line for line in generators)
    # Methods without a stacked form keep one job per seed; every run is still rolled out.
    counts = job_counts(output)
    assert counts["train_seeds_0_1"] == counts["train_seeds_2"]
    assert "train_generator" not in counts
    tuned = [line for line in output.splitlines() if "ccac train --algo ccac_tuned" in line]
    assert len(tuned) == 3 and not any("--seeds" in line for line in tuned)
    cpq = [line for line in output.splitlines() if "ccac train --algo cpq" in line]
    assert len(cpq) == 3 and not any("--seeds" in line for line in cpq)
    for seed in (0, 1, 2):
        assert f"results/rollouts/BallRun/bc_safe/full-p1.0/seed{seed}.parquet" in output


def test_a_stacked_job_trains_its_seeds_into_their_own_folders(tmp_path, make_dataset):
    grid = write_config(tmp_path / "grouped.yaml", seeds=[0, 1], **{"train.runs_per_job": 2})
    data = tmp_path / "results" / "data" / "BallRun" / "full.parquet"
    data.parent.mkdir(parents=True)
    costs = [[1.0] * (2 * k) + [0.0] * (20 - 2 * k) for k in range(6)]
    dataset.save(make_dataset(costs), data)
    runs = tmp_path / "results" / "runs" / "BallRun" / "bc_safe" / "full-p1.0"
    targets = [f"results/runs/BallRun/bc_safe/full-p1.0/seed{s}/policy.pt" for s in (0, 1)]
    # --allowed-rules takes several values: the targets go before it.
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-j1",
                       *targets, "--configfile", str(grid), "--allowed-rules", "train_seeds_0_1")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    for seed in (0, 1):
        run = json.loads((runs / f"seed{seed}" / "config.json").read_text())
        assert run["seed"] == seed and run["algorithm"] == "bc_safe"
        assert (runs / f"seed{seed}" / "train_log.csv").exists()
    log = tmp_path / "results" / "logs" / "train" / "BallRun" / "bc_safe" / "full-p1.0"
    assert (log / "seeds0_1.log").exists()


def test_ccac_ablation_without_ood_pairs_needs_no_generator(tmp_path):
    config = write_config(
        tmp_path / "grid.yaml", filters=["full"], fractions=[1.0],
        methods={"ccac": {"algo": "ccac", "steps": 10},
                 "ccac_no_ood": {"algo": "ccac", "steps": 10,
                                 "overrides": {"ood_source": "none"}}})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert job_counts(output)["train_generator"] == 1  # only for the method that decodes pairs
    assert "--generator results/generators/BallRun/full-p1.0/seed0.pt" in output
    assert "--set ood_source=none" in output
