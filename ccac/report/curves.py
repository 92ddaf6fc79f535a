"""Curves over time: cumulative returns over an episode whose budget changes (Fig. 4), Q_c
per budget (Fig. 6), training curves from periodic evaluations (Fig. 9) and CCAC's curves with
its critics' and multipliers' figures."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from ccac.report.rollouts import SEED_FILE, layout_labels, ordered
from ccac.tasks import TASKS, get_task

SWITCH_CURVE_COLUMNS = ["task", "method", "t", "budget", "n_seeds",
                        "cum_reward_mean", "cum_reward_std", "cum_cost_mean", "cum_cost_std"]


TRACE_COLUMNS = ("t", "reward", "cost", "episode", "budget")


def load_traces(paths: Iterable[str | os.PathLike]) -> pd.DataFrame:
    """Read per-step trace files (``ccac rollout --trace-out``) laid out as
    ``.../<task>/<method>/<dataset>/seed<S>.parquet`` into one labelled DataFrame."""
    frames = []
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such trace file")
        frame = pd.read_parquet(path)
        missing = [c for c in TRACE_COLUMNS if c not in frame.columns]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(map(repr, missing))}")
        layout = layout_labels(Path(path))
        if not layout:
            raise ValueError(f"{path}: the path does not name task, method and seed "
                             "(.../<task>/<method>/<dataset>/seed<S>.parquet)")
        frames.append(frame.assign(**layout))
    if not frames:
        raise ValueError("no trace files given")
    return pd.concat(frames, ignore_index=True)


def switch_curves_per_seed(traces: pd.DataFrame) -> pd.DataFrame:
    """Fig. 4's curves of each run: cumulative reward and cost against the time step, the mean
    over the run's episodes, per task, method and ``run_seed``.

    ``traces`` holds one row per time step (:func:`load_traces`): ``t``, ``reward``, ``cost``,
    ``episode`` and the starting ``budget``, labelled with ``task``, ``method`` and
    ``run_seed``. The curves run over the task's horizon; an episode that ended early keeps
    its final totals from then on. ``budget`` is the budget in force at each step (the task's
    :attr:`~ccac.tasks.Task.budget_switch`)."""
    if traces.empty:
        raise ValueError("no time steps to plot")
    frames = []
    for (task, method), of_method in traces.groupby(["task", "method"], sort=False):
        switch_step, switch_budget = get_task(task).budget_switch
        horizon = max(get_task(task).horizon, int(of_method["t"].max()) + 1)
        start = float(of_method["budget"].iloc[0])
        steps = np.arange(horizon)
        for seed, of_seed in of_method.groupby("run_seed"):
            curves = []
            for _, episode in of_seed.groupby(["budget", "episode"]):
                cum = np.zeros((2, horizon))
                t = episode["t"].to_numpy(dtype=int)
                for k, column in enumerate(("reward", "cost")):
                    step = np.zeros(horizon)
                    step[t] = episode[column].to_numpy(dtype=float)
                    cum[k] = np.cumsum(step)  # after the last step nothing is added
                curves.append(cum)
            mean = np.mean(curves, axis=0)
            frames.append(pd.DataFrame({
                "task": task, "method": method, "run_seed": seed, "t": steps,
                "budget": np.where(steps >= switch_step, switch_budget, start),
                "cum_reward": mean[0], "cum_cost": mean[1]}))
    return pd.concat(frames, ignore_index=True)


def budget_switch_curves(traces: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Fig. 4's numbers from the per-step ``traces``: :func:`summarise_switch_curves` of
    :func:`switch_curves_per_seed`."""
    return summarise_switch_curves(switch_curves_per_seed(traces), ddof=ddof)


def summarise_switch_curves(per_seed: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """The mean +- std over seeds of :func:`switch_curves_per_seed`'s curves, per task, method
    and time step."""
    grouped = per_seed.groupby(["task", "method", "t"], sort=False)
    table = grouped["budget"].first().reset_index()
    table["n_seeds"] = grouped.size().to_numpy()
    for column in ("cum_reward", "cum_cost"):
        table[f"{column}_mean"] = grouped[column].mean().to_numpy()
        table[f"{column}_std"] = grouped[column].std(ddof=ddof).to_numpy()
    return table[SWITCH_CURVE_COLUMNS]


COST_VALUE_COLUMNS = ("ind_q_cost", "ood_q_cost", "ood_share")


def cost_value_summary(rows: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Mean +- std over seeds, per task, method and budget, of the per-run figures of
    :func:`ccac.algos.ccac.diagnostics.cost_values_by_budget` (``rows`` labelled with task, method and
    run_seed)."""
    if rows.empty:
        raise ValueError("no runs to summarise")
    grouped = rows.groupby(["task", "method", "budget"], sort=False)
    table = grouped.size().rename("n_seeds").reset_index()
    for column in COST_VALUE_COLUMNS:
        table[f"{column}_mean"] = grouped[column].mean().to_numpy()
        table[f"{column}_std"] = grouped[column].std(ddof=ddof).to_numpy()
    order = ordered(table["task"], list(TASKS))
    table["_task"] = table["task"].map(order.index)
    table = table.sort_values(["_task", "method", "budget"], kind="stable")
    return table.drop(columns="_task").reset_index(drop=True)


def eval_logs(run_dirs: Iterable[str | os.PathLike], columns: Sequence[str]) -> pd.DataFrame:
    """Every row of the runs' ``eval_log.csv``, labelled with task, method and run_seed (runs
    laid out as ``.../<task>/<method>/<dataset>/seed<S>``); each log must have ``columns``."""
    frames = []
    for run_dir in run_dirs:
        path = Path(run_dir) / "eval_log.csv"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no periodic evaluations (train with "
                                    "--eval-every K)")
        parts = Path(run_dir).parts
        if len(parts) < 4 or parts[-4] not in TASKS or not SEED_FILE.match(parts[-1]):
            raise ValueError(f"{run_dir}: not laid out as .../<task>/<method>/<dataset>/seed<S>")
        frame = pd.read_csv(path)
        missing = [c for c in columns if c not in frame.columns]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(map(repr, missing))}")
        frames.append(frame.assign(task=parts[-4], method=parts[-3],
                                   run_seed=int(SEED_FILE.match(parts[-1]).group(1))))
    if not frames:
        raise ValueError("no runs given")
    return pd.concat(frames, ignore_index=True)


def training_curves(run_dirs: Iterable[str | os.PathLike], ddof: int = 0) -> pd.DataFrame:
    """Mean +- std over seeds, per task, method, budget and step, of the periodic evaluations
    (``eval_log.csv``) of ``ccac train`` run directories laid out as
    ``.../<task>/<method>/<dataset>/seed<S>``."""
    rows = eval_logs(run_dirs, ("step", "budget", "reward_return", "cost_return"))
    grouped = rows.groupby(["task", "method", "budget", "step"], sort=False)
    table = grouped.size().rename("n_seeds").reset_index()
    for metric in ("reward_return", "cost_return"):
        table[f"{metric}_mean"] = grouped[metric].mean().to_numpy()
        table[f"{metric}_std"] = grouped[metric].std(ddof=ddof).to_numpy()
    return table


# What a CCAC run's eval_log.csv holds beside the returns (ccac.algos.ccac.diagnostics.evaluation_metrics).
CCAC_CURVE_COLUMNS = ("reward_norm", "cost_norm", "lambda_c", "lambda_a", "q_cost_data",
                      "mc_cost_data", "q_reward_data", "mc_reward_data", "q_cost_start_pi")


def ccac_curves(run_dirs: Iterable[str | os.PathLike]) -> pd.DataFrame:
    """Per task, method, budget and step: the mean over seeds of every figure a CCAC run's
    periodic evaluations record (returns, both normalisations, multipliers, the OOD share,
    Q_c and Q_r on the data against the data's returns)."""
    rows = eval_logs(run_dirs, ("step", "budget", "reward_return", "cost_return",
                                 *CCAC_CURVE_COLUMNS))
    keys = ["task", "method", "budget", "step"]
    metrics = [c for c in rows.columns if c not in (*keys, "run_seed")
               and pd.api.types.is_numeric_dtype(rows[c])]
    grouped = rows.groupby(keys, sort=False)
    table = grouped.size().rename("n_seeds").reset_index()
    return table.merge(grouped[metrics].mean().reset_index(), on=keys)
