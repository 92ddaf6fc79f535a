# Helpers shared by the rules: the experiment grid, per-task settings and input functions.
# Rules call the `ccac` command line; the package never knows about Snakemake.

import os
import shlex
import sys
from pathlib import Path

from ccac.algos.registry import BUDGET_ADAPTIVE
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
    dataset=r"full|(?:full|partial)-p[0-9]+\.[0-9]+",


# ---------------------------------------------------------------------------------------------
# The grid


def fraction_label(value):
    """The wildcard text of a data fraction: 1.0 -> "1.0", 0.75 -> "0.75"."""
    return repr(float(value))


TASK_NAMES = list(config["tasks"])
SEEDS = [int(s) for s in config["seeds"]]
FRACTIONS = [fraction_label(f) for f in config["fractions"]]
FILTERS = list(config["filters"])
METHODS = list(config["methods"])


def grid_runs():
    """Every (task, method, filter, fraction, seed) of the configured grid."""
    return [
        dict(task=t, method=m, filter=f, fraction=p, seed=s)
        for t in TASK_NAMES
        for m in METHODS
        for f in method_filters(m)
        for p in FRACTIONS
        for s in SEEDS
    ]


def method_filters(method):
    """The grid's data filters this method runs on (a method entry may restrict them)."""
    allowed = config["methods"][method].get("filters", FILTERS)
    return [f for f in FILTERS if f in allowed]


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


def fig3_rollouts():
    """Fig. 3: whole dataset, every task, budget-adaptive method and seed."""
    return [
        rollout_path(t, m, "full", fraction_label(1.0), s)
        for t in TASK_NAMES
        for m in adaptive_methods()
        for s in SEEDS
    ]


def switch_trace_path(task, method, filter, fraction, seed):
    return f"results/traces-switch/{task}/{method}/{filter}-p{fraction}/seed{seed}.parquet"


def fig4_traces():
    """Fig. 4: whole dataset, every task, budget-adaptive method and seed."""
    return [
        switch_trace_path(t, m, "full", fraction_label(1.0), s)
        for t in TASK_NAMES
        for m in adaptive_methods()
        for s in SEEDS
    ]


def switch_option(wildcards):
    """`--budgets B --switch STEP:2B`: the task's evaluation budget, doubled at T / 2."""
    step, budget = get_task(wildcards.task).budget_switch
    return f"--budgets {eval_budget(wildcards.task):g} --switch {step}:{budget:g}"


def table1_rollouts():
    """Table 1: whole dataset (full filter, fraction 1.0), every task, method and seed."""
    return [
        rollout_path(t, m, "full", fraction_label(1.0), s)
        for t in TASK_NAMES
        for m in METHODS
        for s in SEEDS
    ]


# ---------------------------------------------------------------------------------------------
# Per-task settings


def _per_task(mapping, task, default):
    return mapping.get(task, default) if mapping else default


def collect_steps(wildcards):
    collect = config["data"]["collect"]
    return int(_per_task(collect.get("steps"), wildcards.task, collect["default_steps"]))


def partial_threshold(wildcards):
    thresholds = config["data"].get("partial_threshold")
    return float(_per_task(thresholds, wildcards.task, get_task(wildcards.task).partial_threshold))


def eval_budget(task):
    return float(get_task(task).eval_budget)


def set_options(overrides):
    """`--set KEY=VALUE` options for a mapping of overrides, shell-quoted."""
    return " ".join(f"--set {shlex.quote(f'{key}={value}')}" for key, value in (overrides or {}).items())


def train_options():
    """Optional `ccac train` flags from the config's train section (omitted when unset)."""
    train = config.get("train", {})
    options = [f"--device {train.get('device', 'auto')}"]
    for key, flag in (("log_every", "--log-every"), ("checkpoint_every", "--checkpoint-every"),
                      ("eval_every", "--eval-every"), ("eval_episodes", "--eval-episodes")):
        if train.get(key) is not None:
            options.append(f"{flag} {int(train[key])}")
    return " ".join(options)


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


def training_data(wildcards):
    return dataset_path(wildcards.task, wildcards.filter, wildcards.fraction)


def generator_input(wildcards):
    """CCAC's frozen generator for this run, unless its OOD pairs come from elsewhere (SPEC 5.7)."""
    method = config["methods"][wildcards.method]
    ood_source = str((method.get("overrides") or {}).get("ood_source", "cvae"))
    if method["algo"] != "ccac" or ood_source in ("offline", "none"):
        return []
    return [
        f"results/generators/{wildcards.task}/{wildcards.filter}-p{wildcards.fraction}/"
        f"seed{wildcards.seed}.pt"
    ]


def generator_option(wildcards):
    return " ".join(f"--generator {shlex.quote(path)}" for path in generator_input(wildcards))


def reference_data(wildcards):
    """The paper's normalisation always takes its reward range from the task's unfiltered data,
    so scores compare across data fractions and exist under the partial filter (SPEC 4)."""
    return [f"results/data/{wildcards.task}/full.parquet"]


def reference_option(wildcards):
    return " ".join(f"--reference-data {shlex.quote(path)}" for path in reference_data(wildcards))


def filter_options(wildcards):
    options = []
    if wildcards.filter == "partial":
        options.append(f"--drop-safe-below {partial_threshold(wildcards):g}")
    if float(wildcards.fraction) != 1.0:
        options.append(f"--fraction {float(wildcards.fraction):g}")
    return " ".join(options)


def rollout_budgets(wildcards):
    """The configured budgets plus the task's evaluation budget (Table 1 needs it)."""
    budgets = {float(b) for b in config["rollout"]["budgets"]} | {eval_budget(wildcards.task)}
    return ",".join(f"{b:g}" for b in sorted(budgets))
