# Helpers shared by the rules: the experiment grid, per-task settings and input functions.
# Rules call the `ccac` command line; the package never knows about Snakemake.

import math
import os
import re
import shlex
import sys
from pathlib import Path
from types import SimpleNamespace

import yaml

from ccac import costs
from ccac.algos.ccac.config import GENERATED_SOURCES
from ccac.algos.registry import ACTS_ON_DEVICE, BUDGET_ADAPTIVE, CCAC_FAMILY, STACKED
from ccac.grid import Grid, fraction_label
from ccac.provenance import grid_digest
from ccac.spec import RunSpec
from ccac.tasks import TASKS, get_task

# Jobs run the `ccac` console script that sits beside the interpreter running Snakemake (the
# project's virtual environment), whether or not that environment is activated.
_bin = str(Path(sys.executable).parent)
os.environ.update(PATH=os.pathsep.join([_bin, os.environ.get("PATH", "")]))


wildcard_constraints:
    task="|".join(TASKS),
    method="[A-Za-z0-9_]+",
    filter="full|partial",
    fraction=r"[0-9]+\.[0-9]+",
    seed=r"[0-9]+",
    run=r"[0-9]+",
    dataset=r"full|(?:full|partial)-p[0-9]+\.[0-9]+",


# ---------------------------------------------------------------------------------------------
# The grid

# The grid's settings as the schema completed them, as 12 hex digits: every table and figure
# records it (ccac/provenance.py), so a copied output still names the grid that made it.
GRID_DIGEST = grid_digest(config)

# A site whose CPUs or limits differ can point CCAC_COSTS at its own copy of the table.
COSTS_FILE = os.environ.get("CCAC_COSTS") or os.path.join(workflow.basedir, "workflow",
                                                          "costs.yaml")
with open(COSTS_FILE) as _costs_file:
    COSTS = yaml.safe_load(_costs_file)

# The grid expanded (its runs, each method's tasks, filters and fractions, its rollouts'
# budgets, which runs need a generator) and its jobs priced: ccac/grid.py.
GRID = Grid(config, COSTS)


def check_overrides():
    """Every `overrides` mapping of the config must name settings of its stage and values they
    accept: checked when the workflow loads, not when the first job that uses it starts."""
    from ccac.algos.ccac.config import GeneratorConfig
    from ccac.config import apply_overrides
    from ccac.data.collect_config import CollectConfig

    def checked(where, build):
        try:
            build()
        except ValueError as error:
            raise ValueError(f"config: {where}: {error}") from None

    for name in GRID.methods:
        checked(f"methods.{name}.overrides", lambda: GRID.settings(name))
    for where, settings, section in (("generator", GeneratorConfig, config["generator"]),
                                     ("data.collect", CollectConfig, config["data"]["collect"])):
        overrides = [f"{key}={value}" for key, value in (section.get("overrides") or {}).items()]
        checked(f"{where}.overrides", lambda: apply_overrides(settings(), overrides))


check_overrides()


def check_density_mode():
    """In `dsrl` density mode every task and fraction below 1 of the grid needs DSRL's preset."""
    from ccac.data.filters import dsrl_preset

    if config["data"].get("density_mode", "exact") != "dsrl":
        return
    for name in config["tasks"]:
        for fraction in config["fractions"]:
            if float(fraction) < 1.0:
                try:
                    dsrl_preset(name, float(fraction))
                except ValueError as error:
                    raise ValueError(f"config: data.density_mode dsrl: {error}") from None


check_density_mode()

TASK_NAMES, SEEDS, FRACTIONS = GRID.tasks, GRID.seeds, GRID.fractions
FILTERS, METHODS = GRID.filters, GRID.methods


def grid_runs():
    """Every (task, method, filter, fraction, seed) of the configured grid, as wildcards."""
    return [run.wildcards() for run in GRID.runs()]


def seed_groups():
    """The seeds one stacked job trains together: the grid's, in order, in groups of
    `train.runs_per_job`; empty when it is 1 (every run its own job)."""
    size = int(config["train"].get("runs_per_job") or 1)
    if size == 1:
        return []
    return [SEEDS[i:i + size] for i in range(0, len(SEEDS), size)]


def stacked_methods():
    """The grid's methods trained in stacked jobs: their algorithm has a stacked form and
    `train.runs_per_job` is above 1."""
    if not seed_groups():
        return []
    return [m for m in METHODS if config["methods"][m]["algo"] in STACKED]


# The names of `stacked_methods()` as one regex alternation ("" when there are none).
STACKED_METHODS = "|".join(re.escape(m) for m in stacked_methods())


def _with_seed(wildcards, seed):
    return SimpleNamespace(**dict(wildcards.items()), seed=str(seed))


def seed_group_priority(seeds, priority):
    """A stacked job's priority: its first run's (the runs of a group are alike)."""
    return lambda wildcards: priority(_with_seed(wildcards, seeds[0]))


def seed_group_runtime(seeds, work_ms):
    """A stacked job's minutes: the work of its K runs in one process (`work_ms(wildcards,
    runs)`: on a CPU K runs' worth, on a GPU one batched update's), under one limit."""
    return lambda wildcards, attempt: _minutes(work_ms(_with_seed(wildcards, seeds[0]),
                                                       len(seeds)), attempt)


def stacked_outputs(seeds, name):
    """File ``name`` of each seed's run folder, the task, method and data left as wildcards."""
    return [f"results/runs/{{task}}/{{method}}/{{filter}}-p{{fraction}}/seed{seed}/{name}"
            for seed in seeds]


def task_method_seeds(methods, filter=None):
    """(task, method, seed) for each of ``methods`` on every task it runs on and every seed;
    with ``filter``, only the methods that run on that data filter."""
    return [(t, m, s) for t in TASK_NAMES for m in methods
            if t in GRID.method_tasks(m) and (filter is None or filter in GRID.method_filters(m))
            for s in SEEDS]


def dataset_name(filter, fraction):
    """The file stem of a training dataset: "full" when no filter applies, else FILTER-pFRACTION."""
    if filter == "full" and float(fraction) == 1.0:
        return "full"
    return f"{filter}-p{fraction}"


def dataset_path(task, filter, fraction):
    return f"results/data/{task}/{dataset_name(filter, fraction)}.parquet"


def grid_datasets():
    return sorted({dataset_path(t, f, p) for t in TASK_NAMES for f in FILTERS for p in FRACTIONS})


def grid_dataset_infos():
    return [path.replace(".parquet", ".info.json") for path in grid_datasets()]


def rollout_path(task, method, filter, fraction, seed):
    return f"results/rollouts/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet"


def grid_rollouts():
    return [rollout_path(**run) for run in grid_runs()]


def adaptive_methods():
    """The configured methods whose algorithm takes the budget at deployment (Fig. 3)."""
    return [m for m in METHODS if config["methods"][m]["algo"] in BUDGET_ADAPTIVE]


def full_rollouts(methods):
    """Whole-dataset rollouts (full filter, fraction 1.0) of ``methods``, every task and seed."""
    return [rollout_path(t, m, "full", fraction_label(1.0), s)
            for t, m, s in task_method_seeds(methods)]


def fig3_rollouts():
    """Fig. 3: the budget-adaptive methods on the whole dataset."""
    return full_rollouts(adaptive_methods())


def switch_trace_path(task, method, filter, fraction, seed):
    return f"results/traces-switch/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet"


def fig4_traces():
    """Fig. 4: whole dataset, every task, budget-adaptive method and seed."""
    return [switch_trace_path(t, m, "full", fraction_label(1.0), s)
            for t, m, s in task_method_seeds(adaptive_methods())]


def generated_ood_methods():
    """CCAC entries whose OOD pairs come from the generator (Fig. 6 evaluates its pairs)."""
    return [m for m in ccac_methods() if GRID.settings(m).ood_source in GENERATED_SOURCES]


def fig6_runs():
    """Fig. 6: (task, method, seed) on the whole dataset, for every task, generator-using CCAC
    entry and seed."""
    return task_method_seeds(generated_ood_methods())


def fig6_run_dirs():
    full = f"full-p{fraction_label(1.0)}"
    return [f"results/runs/{t}/{m}/{full}/seed{s}" for t, m, s in fig6_runs()]


def fig6_inputs():
    """The runs' policies and configs and the generators they were trained with."""
    full = f"full-p{fraction_label(1.0)}"
    inputs = []
    for task, method, seed in fig6_runs():
        run_dir = f"results/runs/{task}/{method}/{full}/seed{seed}"
        inputs += [f"{run_dir}/policy.pt", f"{run_dir}/config.json",
                   f"results/generators/{task}/{full}/seed{seed}.pt"]
    return inputs


def switch_option(wildcards):
    """`--budgets B --switch STEP:2B`: the task's evaluation budget, doubled at T / 2."""
    step, budget = get_task(wildcards.task).budget_switch
    return f"--budgets {eval_budget(wildcards.task):g} --switch {step}:{budget:g}"


def table1_rollouts():
    """Table 1: every method on the whole dataset."""
    return full_rollouts(METHODS)


# ---------------------------------------------------------------------------------------------
# Per-task settings


def collect_steps(wildcards):
    return GRID.collection_steps(wildcards.task)


def partial_threshold(wildcards):
    thresholds = config["data"].get("partial_threshold") or {}
    return float(thresholds.get(wildcards.task, get_task(wildcards.task).partial_threshold))


def eval_budget(task):
    return float(get_task(task).eval_budget)


def set_options(overrides):
    """`--set KEY=VALUE` options for a mapping of overrides, shell-quoted."""
    return " ".join(f"--set {shlex.quote(f'{key}={value}')}" for key, value in (overrides or {}).items())


def torch_device():
    return GRID.device


def device_options():
    """`--device` of every torch stage, and `--tf32` where the grid turns it on."""
    return f"--device {torch_device()}" + (" --tf32" if config["train"].get("tf32") else "")


def acts_on_device(wildcards):
    """Whether the method's policy acts on the GPU in a rollout (the diffusion planners)."""
    return config["methods"][wildcards.method]["algo"] in ACTS_ON_DEVICE


def rollout_device_options(wildcards):
    """A planner's rollout takes the grid's device; every other policy acts on the CPU, so
    its rollout holds no GPU."""
    return device_options() if acts_on_device(wildcards) else "--device cpu"


def rollout_gpu_count(wildcards):
    return gpu_count() if acts_on_device(wildcards) else 0


def rollout_group(wildcards):
    """The CPU rollouts share cluster jobs (the profile's `group-components` sets how many);
    a planner's rollout, long and on a GPU, is a job of its own."""
    return None if acts_on_device(wildcards) else "rollouts"


def gpu_count(wildcards=None):
    """The `gpu` resource of a torch job: 1 unless the grid runs on the CPU, so
    `--resources gpu=N` bounds the jobs on N GPUs at once, and Slurm asks for one per job."""
    return 0 if torch_device() == "cpu" else 1


# ---------------------------------------------------------------------------------------------
# Job sizes: runtimes (minutes) from each job's steps and the measured costs of workflow/costs.yaml


# A partition's longest time limit in minutes (`cluster.max_runtime`; unset: none). A training
# or generator job whose estimate is longer runs as a chain of attempts of at most this, each
# resuming from the checkpoint the last one left (train.checkpoint_every): the work lost per
# attempt is what came after its last checkpoint, since the job relies on that interval rather
# than on a signal before the limit.
MAX_RUNTIME = (config.get("cluster") or {}).get("max_runtime")
# Retries on top of the attempts a chain needs, for preemption and the like (the profile's own).
SPARE_RETRIES = 2


def _minutes(milliseconds, attempt):
    return costs.job_minutes(COSTS, milliseconds, attempt, MAX_RUNTIME)


def train_ms(wildcards, runs=1):
    return GRID.train_ms(wildcards.method, wildcards.task, runs)


def train_runtime(wildcards, attempt):
    return _minutes(train_ms(wildcards), attempt)


def generator_ms(wildcards=None, runs=1):
    return GRID.generator_ms(runs)


def generator_runtime(wildcards, attempt):
    return _minutes(generator_ms(), attempt)


def chained_retries(works_ms):
    """`retries` of resumable jobs under `cluster.max_runtime`, the attempts the longest job
    needs, less the first, plus the spare ones; None (the profile's retries) without a limit."""
    if MAX_RUNTIME is None:
        return None
    longest = max(works_ms, default=0.0)
    return costs.attempts_needed(COSTS, longest, MAX_RUNTIME) - 1 + SPARE_RETRIES


def train_retries(runs_per_job=1):
    """`retries` of the training rules: enough for the grid's longest job of
    ``runs_per_job`` runs."""
    return chained_retries([train_ms(SimpleNamespace(**run), runs_per_job)
                            for run in grid_runs()])


def generator_retries(runs_per_job=1):
    return chained_retries([generator_ms(runs=runs_per_job)])


def collect_runtime(wildcards, attempt):
    return _minutes(GRID.collect_ms(wildcards.task), attempt)


def rollout_runtime(wildcards, attempt):
    return _minutes(GRID.rollout_job_ms(wildcards.method, wildcards.task), attempt)


def switch_runtime(wildcards, attempt):
    episodes = int(config["rollout"]["episodes"])
    return _minutes(GRID.rollout_ms(wildcards.method, wildcards.task, 1, episodes), attempt)


# Longest chain first: a job's priority is the estimated minutes of its own work plus the longest
# training run waiting on it. Without it, `-j2` on a laptop starts the short baseline runs first
# and leaves the long generator-then-CCAC chain to run alone at the end, one core idle.
def train_priority(wildcards):
    return train_runtime(wildcards, 1)


def generator_priority(wildcards):
    runs = [SimpleNamespace(task=wildcards.task, filter=wildcards.filter,
                            fraction=wildcards.fraction, seed=wildcards.seed, method=method)
            for method in METHODS]
    waiting = [train_runtime(run, 1) for run in runs if GRID.uses_generator(run.method)]
    return generator_runtime(wildcards, 1) + max(waiting, default=0)


def curve_methods():
    """The methods with periodic evaluations (Fig. 9's training curves)."""
    return [m for m in METHODS if GRID.eval_every(m)]


def train_options(wildcards):
    """Optional `ccac train` flags from the config's train section and the method's
    `eval_every` (omitted when unset; the flags are the run spec's, ccac/spec.py)."""
    train = config.get("train", {})
    options = [device_options(), loop_options()]
    every = GRID.eval_every(wildcards.method)
    if every:
        budgets = train.get("eval_budgets") or None
        options.append(RunSpec.flags(
            eval_every=int(every), eval_episodes=train.get("eval_episodes"),
            eval_budgets=None if budgets is None else [float(b) for b in budgets]))
    return " ".join(options)


def loop_options():
    """`--log-every`, `--checkpoint-every` and `--keep-checkpoint` of the training and
    generator stages, from train.log_every, checkpoint_every and keep_checkpoints (each
    omitted when unset)."""
    train = config.get("train", {})
    options = [RunSpec.flags(log_every=train.get("log_every"),
                             checkpoint_every=train.get("checkpoint_every"))]
    if train.get("keep_checkpoints"):
        options.append("--keep-checkpoint")
    return " ".join(option for option in options if option)


def method_setting(wildcards, key, default=None):
    return config["methods"][wildcards.method].get(key, default)


# ---------------------------------------------------------------------------------------------
# Input functions


def dsrl_file(wildcards):
    """The task's DSRL file under $DSRL_DATASET_DIR if it exists there, else nothing (collect)."""
    if not DSRL_DATASET_DIR:
        return []
    path = Path(DSRL_DATASET_DIR).expanduser() / get_task(wildcards.task).dsrl_filename
    return [str(path)] if path.is_file() else []


def collection_runs(wildcards):
    """The task's collection runs, unless its DSRL file is there to import instead."""
    if dsrl_file(wildcards):
        return []
    runs = range(int(config["data"]["collect"]["runs"]))
    return [f"results/data/{wildcards.task}/runs/run{k}.parquet" for k in runs]


def training_data(wildcards):
    return dataset_path(wildcards.task, wildcards.filter, wildcards.fraction)


def generator_input(wildcards, seed=None):
    """CCAC's generator for this run (of ``seed``, default the wildcard's), unless its OOD
    pairs come from elsewhere (docs/reference/ccac.md)."""
    if not GRID.uses_generator(wildcards.method):
        return []
    seed = wildcards.seed if seed is None else seed
    return [
        f"results/generators/{wildcards.task}/{wildcards.filter}-p{wildcards.fraction}/"
        f"seed{seed}.pt"
    ]


def generator_option(wildcards):
    return " ".join(f"--generator {shlex.quote(path)}" for path in generator_input(wildcards))


def seed_group_generators(seeds):
    """The input function of a stacked job's generators: each seed's, in the seeds' order."""
    return lambda wildcards: [path for seed in seeds for path in generator_input(wildcards, seed)]


def reference_data(wildcards):
    """The paper's normalisation always takes its reward range from the task's unfiltered data,
    so scores compare across data fractions and exist under the partial filter (docs/reference/metrics.md)."""
    return [f"results/data/{wildcards.task}/full.parquet"]


def reference_option(wildcards):
    return " ".join(f"--reference-data {shlex.quote(path)}" for path in reference_data(wildcards))


def filter_options(wildcards):
    options = []
    if wildcards.filter == "partial":
        options.append(f"--drop-safe-below {partial_threshold(wildcards):g}")
    if float(wildcards.fraction) != 1.0:
        options.append(f"--fraction {float(wildcards.fraction):g}")
        if config["data"].get("density_mode", "exact") != "exact":
            options.append(f"--density-mode {config['data']['density_mode']}")
        elif config["data"].get("closest_fraction"):
            options.append("--closest")
    return " ".join(options)


def rollout_budgets(wildcards):
    """The task's budgets (the config's per task, else the task table's, else the config's
    `budgets`) plus its evaluation budget (Table 1 needs it)."""
    return ",".join(f"{b:g}" for b in GRID.rollout_budgets(wildcards.task))


# ---------------------------------------------------------------------------------------------
# The paper's experiments (config/README.md lists them): which the grid covers, and their inputs


def ccac_methods():
    return [m for m in METHODS if config["methods"][m]["algo"] in CCAC_FAMILY]


def partial_methods():
    return [m for m in METHODS if "partial" in GRID.method_filters(m)]


def table2_rollouts():
    """Table 2: the partial data (fraction 1.0), every method that runs on it."""
    return [rollout_path(t, m, "partial", fraction_label(1.0), s)
            for t, m, s in task_method_seeds(partial_methods())]


def fig10_rollouts():
    """Fig. 10: the budget-adaptive methods on the partial data."""
    adaptive = set(adaptive_methods())
    return [rollout_path(t, m, "partial", fraction_label(1.0), s)
            for t, m, s in task_method_seeds([m for m in partial_methods() if m in adaptive])]


def table4_rollouts():
    """Table 4 / Fig. 2: every fraction of the full filter, every method and seed."""
    return [rollout_path(**run.wildcards()) for run in GRID.runs() if run.filter == "full"]


def fig9_run_dirs():
    """The runs on the whole dataset of every method with periodic evaluations."""
    return [f"results/runs/{t}/{m}/full-p{fraction_label(1.0)}/seed{s}"
            for t, m, s in task_method_seeds(curve_methods(), "full")]


def convergence_run_dirs():
    """CCAC's runs on the whole dataset with periodic evaluations, for its convergence figure."""
    curves = set(curve_methods())
    return [f"results/runs/{t}/{m}/full-p{fraction_label(1.0)}/seed{s}"
            for t, m, s in task_method_seeds([m for m in ccac_methods() if m in curves], "full")]


def experiment_targets():
    """The outputs `all` asks for beyond Table 1 and Fig. 7: each experiment the configured
    grid has the runs for (config/paper.yaml has them all)."""
    targets = []
    if adaptive_methods():
        targets += ["results/figures/fig3-budget-alignment.png",
                    "results/figures/fig4-budget-switch.png"]
    if generated_ood_methods():
        targets.append("results/figures/fig6-cost-values.png")
    if "partial" in FILTERS and partial_methods():
        targets += ["results/tables/table2.md", "results/figures/fig8-datasets.png"]
        if fig10_rollouts():
            targets.append("results/figures/fig10-partial-budgets.png")
    if len(FRACTIONS) > 1:
        targets += ["results/tables/table4.md", "results/figures/fig2-data-fraction.png"]
        if "results/figures/fig8-datasets.png" not in targets:
            targets.append("results/figures/fig8-datasets.png")
    if len(ccac_methods()) > 1:
        targets.append("results/figures/fig5-ood-source.png")
    if any(getattr(GRID.settings(m), "reward_critic", "bellman") == "iql"
           for m in ccac_methods()):
        targets.append("results/tables/table6.md")
    if curve_methods():
        targets.append("results/figures/fig9-training-curves.png")
        if convergence_run_dirs():
            targets.append("results/figures/ccac-convergence.png")
    return targets


def over_the_limit():
    """The jobs estimated over `cluster.max_runtime` that cannot finish as a chain of attempts,
    since they keep no checkpoint: rollouts and collections, as (what, the longest estimate in
    minutes, the tasks)."""
    if MAX_RUNTIME is None:
        return []
    over = {}

    def note(what, task, work_ms):
        minutes = costs.job_minutes(COSTS, work_ms)
        if minutes > MAX_RUNTIME:
            longest, tasks = over.get(what, (0, set()))
            over[what] = (max(longest, minutes), tasks | {task})

    for run in GRID.runs():
        note(f"rollouts of {run.method}", run.task, GRID.rollout_job_ms(run.method, run.task))
    for task in TASK_NAMES:
        note("collections", task, GRID.collect_ms(task))
    return [(what, longest, sorted(tasks)) for what, (longest, tasks) in over.items()]


def warn_of_jobs_over_the_limit():
    for what, longest, tasks in over_the_limit():
        print(f"warning: {what} on {len(tasks)} task(s) ({', '.join(tasks)}) are estimated at "
              f"up to {longest} minutes, over cluster.max_runtime ({MAX_RUNTIME}); such a job "
              "keeps no checkpoint, so it stops at the limit: give it a partition that allows "
              "that long (a rollout: fewer budgets or episodes; a collection: fewer steps)",
              file=sys.stderr)


def stop_local_jobs_on_interrupt():
    """On SIGINT or SIGTERM to Snakemake, SIGTERM every process it started too, then stop as
    before. Snakemake's local executor would wait for its running jobs to end (hours for a
    training run); a `ccac` stage unwinds on SIGTERM within a step, keeping its checkpoint.
    (Ctrl-C in a terminal reaches the jobs anyway: they share its process group.)"""
    import signal
    import threading

    import psutil

    if threading.current_thread() is not threading.main_thread():
        return  # Snakemake run through its API from a thread: signals are not ours to take
    previous = {}

    def forward(signum, frame):
        for child in psutil.Process().children(recursive=True):
            try:
                child.send_signal(signal.SIGTERM)
            except psutil.Error:
                pass  # already gone
        handler = previous[signum]
        if callable(handler):
            handler(signum, frame)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        else:
            raise SystemExit(128 + signum)

    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.getsignal(signum)
        signal.signal(signum, forward)
