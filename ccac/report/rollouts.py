"""Rollout files as one DataFrame, and its aggregation over episodes and seeds.

A rollouts DataFrame has one row per evaluation episode with at least the columns ``task``,
``method``, ``run_seed`` (the training seed: one run per seed), ``budget`` and the four
normalised metrics

    reward_norm, cost_norm                 the paper's normalisation (docs/reference/metrics.md; the default)
    reward_norm_dsrl, cost_norm_dsrl       DSRL's normalisation

:func:`load_rollouts` builds one from the files ``ccac rollout`` writes (it accepts the names
those files use, e.g. ``dsrl_reward_norm``, see ``COLUMN_ALIASES``).

Aggregation: per run, the mean over its episodes; per task and method, the mean and the
standard deviation (``ddof``, default 0: the population std, as numpy's) of those per-run means
across seeds. A result is safe iff its mean normalised cost is at most 1.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from ccac.algos.registry import DEFAULT_STEPS
from ccac.tasks import TASKS, get_task

METRICS = ("reward_norm", "cost_norm", "reward_norm_dsrl", "cost_norm_dsrl")


# Canonical name -> names it may have in a rollouts file (first found wins).
COLUMN_ALIASES: dict[str, tuple[str, ...]] = {
    "reward_norm": ("reward_norm", "reward_norm_paper"),
    "cost_norm": ("cost_norm", "cost_norm_paper"),
    "reward_norm_dsrl": ("reward_norm_dsrl", "dsrl_reward_norm"),
    "cost_norm_dsrl": ("cost_norm_dsrl", "dsrl_cost_norm"),
}


AVERAGE = "Average"


SEED_FILE = re.compile(r"^seed(\d+)$")


def standardise_columns(frame: pd.DataFrame, source: str = "<rollouts>") -> pd.DataFrame:
    """Rename the metric columns to their canonical names; raise ValueError naming a missing one."""
    renames = {}
    for canonical, aliases in COLUMN_ALIASES.items():
        found = next((name for name in aliases if name in frame.columns), None)
        if found is None:
            raise ValueError(f"{source}: no column {' or '.join(map(repr, aliases))}")
        if found != canonical:
            renames[found] = canonical
    return frame.rename(columns=renames)


def layout_labels(path: Path) -> dict[str, object]:
    """Task, method and seed from the workflow's layout
    ``.../<task>/<method>/<dataset>/seed<S>.parquet``; empty when the path does not follow it."""
    parts = path.parts
    match = SEED_FILE.match(path.stem)
    if len(parts) < 4 or match is None or parts[-4] not in TASKS:
        return {}
    return {"task": parts[-4], "method": parts[-3], "dataset": parts[-2],
            "run_seed": int(match.group(1))}


def label_rollouts(frame: pd.DataFrame, path: str | os.PathLike) -> pd.DataFrame:
    """Add ``task``, ``method`` and ``run_seed`` to the episodes of one rollouts file.

    Columns of the file win (``task``, ``method``, ``run_seed`` or ``train_seed``); otherwise the
    path's layout gives them (``.../<task>/<method>/<dataset>/seed<S>.parquet``); as a last
    resort the method is the ``algorithm`` column and the seed the (rollout) ``seed`` column.
    """
    source = str(path)
    frame = standardise_columns(frame, source)
    layout = layout_labels(Path(path))
    frame = frame.copy()
    if "task" not in frame.columns:
        if "task" not in layout:
            raise ValueError(f"{source}: no 'task' column and the path does not name the task")
        frame["task"] = layout["task"]
    if "method" not in frame.columns:
        if "method" in layout:
            frame["method"] = layout["method"]
        elif "algorithm" in frame.columns:
            frame["method"] = frame["algorithm"]
        else:
            raise ValueError(f"{source}: no 'method' or 'algorithm' column and the path does "
                             "not name the method")
    if "dataset" not in frame.columns and "dataset" in layout:
        frame["dataset"] = layout["dataset"]
    if "run_seed" not in frame.columns:
        if "train_seed" in frame.columns:
            frame["run_seed"] = frame["train_seed"]
        elif "run_seed" in layout:
            frame["run_seed"] = layout["run_seed"]
        elif "seed" in frame.columns:
            frame["run_seed"] = frame["seed"]
        else:
            raise ValueError(f"{source}: no 'train_seed' or 'seed' column and the path does "
                             "not name the seed")
    if "budget" not in frame.columns:
        raise ValueError(f"{source}: no 'budget' column")
    frame["source"] = source
    return frame


def load_rollouts(paths: Iterable[str | os.PathLike]) -> pd.DataFrame:
    """Read rollout files (Parquet) into one labelled rollouts DataFrame."""
    frames = []
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such rollouts file")
        frames.append(label_rollouts(pd.read_parquet(path), path))
    if not frames:
        raise ValueError("no rollouts files given")
    return pd.concat(frames, ignore_index=True)


def ordered(values: Iterable[str], reference: Sequence[str]) -> list[str]:
    """Unique values, those in ``reference`` first in its order, then the rest as they come."""
    unique = list(dict.fromkeys(values))
    known = [v for v in reference if v in unique]
    return known + [v for v in unique if v not in known]


def eval_budget_rows(rollouts: pd.DataFrame) -> pd.DataFrame:
    """The episodes evaluated at their task's evaluation budget (Run, Circle 5; Velocity 10)."""
    budgets = rollouts["task"].map(lambda name: float(get_task(name).eval_budget))
    keep = np.isclose(rollouts["budget"].to_numpy(dtype=float), budgets.to_numpy(dtype=float))
    return rollouts[keep]


def summarise_over_seeds(rollouts: pd.DataFrame, ddof: int = 0,
                         metrics: Sequence[str] = METRICS) -> pd.DataFrame:
    """Per task, method and budget: mean and std across runs of each run's mean over episodes.

    Returns one row per (task, method, budget) with ``n_seeds``, ``n_episodes``,
    ``<metric>_mean`` and ``<metric>_std`` for every metric and ``safe`` (from ``cost_norm``).
    """
    metrics = tuple(metrics)
    missing = [c for c in ("task", "method", "run_seed", "budget", "cost_norm", *metrics)
               if c not in rollouts.columns]
    if missing:
        raise ValueError(f"rollouts lack column(s): {', '.join(missing)}")
    keys = ["task", "method", "budget"]
    columns = list(dict.fromkeys([*metrics, "cost_norm"]))
    run_means = per_run_means(rollouts, columns)
    grouped = run_means.groupby(keys, sort=False)
    table = grouped.size().rename("n_seeds").to_frame()
    table["n_episodes"] = grouped["n_episodes"].sum()
    for metric in metrics:
        table[f"{metric}_mean"] = grouped[metric].mean()
        table[f"{metric}_std"] = grouped[metric].std(ddof=ddof)
    table = table.reset_index()
    table["safe"] = grouped["cost_norm"].mean().to_numpy() <= 1.0
    return table


def per_run_means(rollouts: pd.DataFrame, metrics: Sequence[str]) -> pd.DataFrame:
    """One row per task, method, budget and run (``run_seed``): each metric's mean over the
    run's episodes, and ``n_episodes``; runs in order of appearance."""
    keys = ["task", "method", "budget", "run_seed"]
    metrics = list(dict.fromkeys(metrics))
    grouped = rollouts.groupby(keys, sort=False)
    table = grouped[metrics].mean()
    table["n_episodes"] = grouped.size()
    return table.reset_index()


# Raw returns next to the paper's normalisation: Fig. 3 plots returns against the budget.
SWEEP_METRICS = ("reward_return", "cost_return", "reward_norm", "cost_norm")


def budget_sweep(rollouts: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Fig. 3's numbers: per task, method and evaluation budget, mean +- std over seeds of the
    reward and cost returns and the normalised scores, budgets ascending."""
    table = summarise_over_seeds(rollouts, ddof=ddof, metrics=SWEEP_METRICS)
    order = ordered(table["task"], list(TASKS))
    table["_task"] = table["task"].map(order.index)
    table = table.sort_values(["_task", "method", "budget"], kind="stable")
    return table.drop(columns="_task").reset_index(drop=True)


def training_steps(rollouts: pd.DataFrame) -> pd.DataFrame:
    """Per task and method: the gradient steps its runs were trained for (``train_steps``,
    the largest if its seeds differ) and its algorithm's reference steps (the paper's, or the
    code of the numbers it reports: the registry's ``DEFAULT_STEPS``). NaN where the rollout
    files predate the ``train_steps`` column."""

    groups = rollouts.groupby(["task", "method"], sort=False)
    out = groups.size().reset_index()[["task", "method"]]
    out["train_steps"] = (groups["train_steps"].max().to_numpy(dtype=float)
                          if "train_steps" in rollouts.columns else math.nan)
    out["reference_steps"] = ([float(DEFAULT_STEPS[a])
                               for a in groups["algorithm"].first()]
                              if "algorithm" in rollouts.columns else math.nan)
    return out
