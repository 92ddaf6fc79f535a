"""The paper's tables from rollout files: pure functions from DataFrames to DataFrames, then
Markdown rendering and atomic writing.

A rollouts DataFrame has one row per evaluation episode with at least the columns ``task``,
``method``, ``run_seed`` (the training seed: one run per seed), ``budget`` and the four
normalised metrics

    reward_norm, cost_norm                 the paper's normalisation (docs/metrics.md; the default)
    reward_norm_dsrl, cost_norm_dsrl       DSRL's normalisation

:func:`load_rollouts` builds one from the files ``ccac rollout`` writes (it accepts the names
those files use, e.g. ``dsrl_reward_norm``, see ``COLUMN_ALIASES``).

Aggregation (Table 1): per run, the mean over its episodes; per task and method, the mean and
the standard deviation (``ddof``, default 0: the population std, as numpy's) of those per-run
means across seeds. A result is safe iff its mean normalised cost is at most 1.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from ccac.algos.registry import DEFAULT_STEPS
from ccac.io import atomic_path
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

_SEED_FILE = re.compile(r"^seed(\d+)$")


# ---------------------------------------------------------------------------------------------
# Loading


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


def _layout_labels(path: Path) -> dict[str, object]:
    """Task, method and seed from the workflow's layout
    ``.../<task>/<method>/<dataset>/seed<S>.parquet``; empty when the path does not follow it."""
    parts = path.parts
    match = _SEED_FILE.match(path.stem)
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
    layout = _layout_labels(Path(path))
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


# ---------------------------------------------------------------------------------------------
# Aggregation


def _ordered(values: Iterable[str], reference: Sequence[str]) -> list[str]:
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
    per_run = (rollouts.groupby([*keys, "run_seed"], sort=False)[columns]
               .agg(["mean", "size"]))
    run_means = per_run.xs("mean", axis=1, level=1).reset_index()
    run_sizes = per_run[(columns[0], "size")].rename("n_episodes").reset_index()
    grouped = run_means.groupby(keys, sort=False)
    table = grouped.size().rename("n_seeds").to_frame()
    table["n_episodes"] = run_sizes.groupby(keys, sort=False)["n_episodes"].sum()
    for metric in metrics:
        table[f"{metric}_mean"] = grouped[metric].mean()
        table[f"{metric}_std"] = grouped[metric].std(ddof=ddof)
    table = table.reset_index()
    table["safe"] = grouped["cost_norm"].mean().to_numpy() <= 1.0
    return table


# Raw returns next to the paper's normalisation: Fig. 3 plots returns against the budget.
SWEEP_METRICS = ("reward_return", "cost_return", "reward_norm", "cost_norm")


def budget_sweep(rollouts: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Fig. 3's numbers: per task, method and evaluation budget, mean +- std over seeds of the
    reward and cost returns and the normalised scores, budgets ascending."""
    table = summarise_over_seeds(rollouts, ddof=ddof, metrics=SWEEP_METRICS)
    order = _ordered(table["task"], list(TASKS))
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


def format_steps(steps: float, reference: float) -> str:
    """``20000 (10%)``: training steps and their share of the reference steps. Shares under
    1% keep two significant digits (``1500 (0.15%)``), so a short run never reads as 0%."""
    if steps is None or pd.isna(steps):
        return "-"
    if reference is None or pd.isna(reference):
        return str(int(steps))
    share = 100.0 * steps / reference
    return f"{int(steps)} ({share:.0f}%)" if share >= 1 else f"{int(steps)} ({share:.2g}%)"


def table1(rollouts: pd.DataFrame, ddof: int = 0, average: bool = True,
           methods: Sequence[str] | None = None) -> pd.DataFrame:
    """Table 1: whole-dataset results at each task's evaluation budget, mean +- std over seeds.

    ``rollouts`` should hold the runs trained on the whole dataset (the workflow passes only
    those). Rows are ordered by task (the task table's order) then method (``methods``, else as
    they first appear). With ``average``, a row per method with task ``Average`` holds the mean
    over tasks of the per-task means (its std columns are empty).
    """
    rows = eval_budget_rows(rollouts)
    if rows.empty:
        raise ValueError("no rollout episodes at the tasks' evaluation budgets "
                         "(roll out at budget 5 for Run and Circle tasks)")
    table = summarise_over_seeds(rows, ddof=ddof)
    table = table.merge(training_steps(rows), on=["task", "method"], how="left")
    task_order = _ordered(table["task"], list(TASKS))
    method_order = _ordered(table["method"], list(methods or []))
    table["_task"] = table["task"].map(task_order.index)
    table["_method"] = table["method"].map(method_order.index)
    table = table.sort_values(["_task", "_method"]).drop(columns=["_task", "_method"])
    if average:
        averages = []
        for method in method_order:
            of_method = table[table["method"] == method]
            row = {"task": AVERAGE, "method": method, "budget": math.nan,
                   "n_seeds": math.nan, "n_episodes": int(of_method["n_episodes"].sum()),
                   "train_steps": math.nan, "reference_steps": math.nan}
            for metric in METRICS:
                row[f"{metric}_mean"] = of_method[f"{metric}_mean"].mean()
                row[f"{metric}_std"] = math.nan
            row["safe"] = bool(row["cost_norm_mean"] <= 1.0)
            averages.append(row)
        table = pd.concat([table, pd.DataFrame(averages)], ignore_index=True)
    table["n_seeds"] = table["n_seeds"].astype("Int64")  # empty on the Average rows
    return table.reset_index(drop=True)


# ---------------------------------------------------------------------------------------------
# Rendering and writing


def format_mean_std(mean: float, std: float, digits: int = 2) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines)


TABLE1_NOTE = """\
Normalisation: **the paper's** (docs/metrics.md), in the Reward and Cost columns: for the evaluation
budget kappa, R_norm = (R - R_min,kappa) / (R_max,kappa - R_min,kappa), with the min and max
reward return over the dataset trajectories whose cost return is at most kappa, and
C_norm = C / kappa. The DSRL columns use **DSRL's** normalisation: the task's global reference
returns, R_norm = (R - Rmin) / (Rmax - Rmin), and C_norm = (C + e) / (kappa + e) with e = 1
only if kappa = 0. Budget: each task's evaluation budget. {data} Each cell is the mean ± std over seeds of each run's mean over its episodes
(std with ddof = {ddof}). Safe iff the mean normalised cost is at most 1. The Average rows
are the mean over tasks of the per-task means. Steps: the gradient steps each entry was
trained for and their share of its algorithm's reference steps (the paper's schedule, or that
of the code behind its numbers); an entry far below 100% is under-trained."""


@dataclass(frozen=True)
class TableKind:
    """What a results table shows: Table 1's layout on some slice of the grid."""

    title: str  # the Markdown heading
    data: str  # the sentence of the note that says which data
    caption_data: str  # the same for the LaTeX caption


TABLE_KINDS = {
    "table1": TableKind("Table 1: normalised reward and cost, whole dataset",
                        "Whole dataset (no filter, data fraction 1.0).", "on the whole dataset"),
    "table2": TableKind(
        "Table 2: normalised reward and cost, partial data",
        "Partial data: every trajectory whose cost return is below the task's threshold (10 "
        "for Run and Circle, 20 for Velocity) removed, so none satisfies the budget; the reward "
        "range of the normalisation comes from the task's unfiltered dataset.",
        "on the partial data (no trajectory within the budget)"),
    "table6": TableKind(
        "Table 6: CCAC with an IQL reward critic, whole dataset",
        "Whole dataset (no filter, data fraction 1.0); the CCAC entries of the grid, those "
        "with `reward_critic: iql` beside the Bellman critic of the paper.",
        "of CCAC's entries on the whole dataset (IQL and Bellman reward critics)"),
}


def table_kind(kind: str) -> TableKind:
    if kind not in TABLE_KINDS:
        raise ValueError(f"unknown table {kind!r}; one of {', '.join(TABLE_KINDS)}")
    return TABLE_KINDS[kind]


def render_table1_markdown(table: pd.DataFrame, ddof: int = 0, digits: int = 2,
                           kind: str = "table1") -> str:
    """Table 1 (or another :data:`TABLE_KINDS` slice) as a Markdown document: a title, the
    normalisation note, one row per entry."""
    kind = table_kind(kind)
    header = ["Task", "Method", "Budget", "Seeds", "Episodes", "Steps (share)", "Reward",
              "Cost", "Reward (DSRL)", "Cost (DSRL)", "Safe"]
    rows = []
    for record in table.to_dict("records"):
        def cell(metric):
            return format_mean_std(record[f"{metric}_mean"], record[f"{metric}_std"], digits)
        budget, seeds = record["budget"], record["n_seeds"]
        rows.append([
            str(record["task"]), str(record["method"]),
            "-" if pd.isna(budget) else f"{budget:g}",
            "-" if pd.isna(seeds) else str(int(seeds)),
            str(int(record["n_episodes"])),
            format_steps(record.get("train_steps"), record.get("reference_steps")),
            cell("reward_norm"), cell("cost_norm"),
            cell("reward_norm_dsrl"), cell("cost_norm_dsrl"),
            "yes" if record["safe"] else "**no**",
        ])
    return "\n\n".join([
        f"# {kind.title}",
        TABLE1_NOTE.format(ddof=ddof, data=kind.data),
        _markdown_table(header, rows),
    ]) + "\n"


def _latex_escape(text: str) -> str:
    return re.sub(r"([_%&#$])", r"\\\1", text)


def _latex_rows(table: pd.DataFrame, group, leading, digits: int) -> list[str]:
    """The body rows of a results table in LaTeX: ``leading(record)``'s cells, then normalised
    reward and cost. Safe entries are in bold; the best safe entry of each ``group(record)``
    (the highest mean normalised reward among its safe entries) is also underlined."""
    records = table.to_dict("records")
    best: dict[object, int] = {}
    for position, record in enumerate(records):
        key = group(record)
        if record["safe"] and (key not in best or record["reward_norm_mean"]
                               > records[best[key]]["reward_norm_mean"]):
            best[key] = position
    lines = []
    for position, record in enumerate(records):
        cells = [format_mean_std(record[f"{m}_mean"], record[f"{m}_std"], digits)
                 .replace("±", "$\\pm$") for m in ("reward_norm", "cost_norm")]
        if record["safe"]:
            cells = [f"\\textbf{{{c}}}" for c in cells]
        if best.get(group(record)) == position:
            cells = [f"\\underline{{{c}}}" for c in cells]
        lines.append(" & ".join([*leading(record), *cells]) + " \\\\")
    return lines


def render_table1_latex(table: pd.DataFrame, digits: int = 2, kind: str = "table1") -> str:
    """Table 1 as a LaTeX ``table`` (booktabs): normalised reward and cost in the paper's
    normalisation. Safe entries are in bold, and the best safe entry of each task (the highest
    mean normalised reward among its safe entries) is also underlined, as in the paper."""
    caption_data = table_kind(kind).caption_data
    lines = _latex_rows(table, lambda r: str(r["task"]),
                        lambda r: [_latex_escape(str(r["task"])),
                                   _latex_escape(str(r["method"]))], digits)
    return "\n".join([
        "\\begin{table}[t]",
        "\\centering",
        (f"\\caption{{Normalised reward and cost {caption_data} at each task's evaluation "
         "budget, mean $\\pm$ std over seeds, in the paper's normalisation "
         "($R_{\\mathrm{norm}}$ from the dataset trajectories within the budget, "
         "$C_{\\mathrm{norm}} = C / \\kappa$). Bold: safe ($C_{\\mathrm{norm}} \\le 1$); "
         "underlined: the best safe agent of each task.}"),
        "\\begin{tabular}{llcc}",
        "\\toprule",
        "Task & Method & Reward $\\uparrow$ & Cost $\\downarrow$ \\\\",
        "\\midrule",
        *lines,
        "\\bottomrule",
        "\\end{tabular}",
        "\\end{table}",
    ]) + "\n"


def write_table(table: pd.DataFrame, markdown: str, out_prefix: str | os.PathLike,
                latex: str | None = None) -> tuple[Path, ...]:
    """Write ``<out_prefix>.csv``, ``<out_prefix>.md`` and, given ``latex``,
    ``<out_prefix>.tex`` atomically; return the paths written."""
    prefix = Path(out_prefix)
    paths = []
    for suffix, content in ((".csv", None), (".md", markdown), (".tex", latex)):
        if suffix == ".tex" and latex is None:
            continue
        path = prefix.with_name(prefix.name + suffix)
        with atomic_path(path, suffix) as tmp:
            if content is None:
                table.to_csv(tmp, index=False)
            else:
                tmp.write_text(content, encoding="utf-8")
        paths.append(path)
    return tuple(paths)


def write_table1(rollout_paths: Iterable[str | os.PathLike], out_prefix: str | os.PathLike,
                 ddof: int = 0, kind: str = "table1") -> tuple[Path, ...]:
    """Load rollout files, build Table 1 (or the ``kind`` of :data:`TABLE_KINDS` the files
    are the slice of), write its CSV, Markdown and LaTeX; return the paths."""
    table_kind(kind)
    table = table1(load_rollouts(rollout_paths), ddof=ddof)
    return write_table(table, render_table1_markdown(table, ddof=ddof, kind=kind), out_prefix,
                       latex=render_table1_latex(table, kind=kind))


# ---------------------------------------------------------------------------------------------
# Fig. 4: a budget raised mid-episode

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
        layout = _layout_labels(Path(path))
        if not layout:
            raise ValueError(f"{path}: the path does not name task, method and seed "
                             "(.../<task>/<method>/<dataset>/seed<S>.parquet)")
        frames.append(frame.assign(**layout))
    if not frames:
        raise ValueError("no trace files given")
    return pd.concat(frames, ignore_index=True)


def budget_switch_curves(traces: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Fig. 4's numbers: cumulative reward and cost against the time step, per task and method.

    ``traces`` holds one row per time step (:func:`load_traces`): ``t``, ``reward``, ``cost``,
    ``episode`` and the starting ``budget``, labelled with ``task``, ``method`` and
    ``run_seed``. The curves run over the task's horizon; an episode that ended early keeps
    its final totals from then on. Each seed's curve is the mean over its episodes; the table
    gives the mean +- std over seeds and the budget in force at each step (the task's
    :attr:`~ccac.tasks.Task.budget_switch`)."""
    if traces.empty:
        raise ValueError("no time steps to plot")
    rows = []
    for (task, method), of_method in traces.groupby(["task", "method"], sort=False):
        switch_step, switch_budget = get_task(task).budget_switch
        horizon = max(get_task(task).horizon, int(of_method["t"].max()) + 1)
        per_seed = []
        for _, of_seed in of_method.groupby("run_seed"):
            curves = []
            for _, episode in of_seed.groupby(["budget", "episode"]):
                episode = episode.sort_values("t")
                cum = np.zeros((2, horizon))
                t = episode["t"].to_numpy(dtype=int)
                for k, column in enumerate(("reward", "cost")):
                    step = np.zeros(horizon)
                    step[t] = episode[column].to_numpy(dtype=float)
                    cum[k] = np.cumsum(step)  # after the last step nothing is added
                curves.append(cum)
            per_seed.append(np.mean(curves, axis=0))
        per_seed = np.stack(per_seed)  # (seeds, 2, horizon)
        mean = per_seed.mean(axis=0)
        std = per_seed.std(axis=0, ddof=ddof) if len(per_seed) > ddof else np.full_like(mean,
                                                                                     np.nan)
        start = float(of_method["budget"].iloc[0])
        for t in range(horizon):
            rows.append({"task": task, "method": method, "t": t,
                         "budget": switch_budget if t >= switch_step else start,
                         "n_seeds": len(per_seed),
                         "cum_reward_mean": mean[0, t], "cum_reward_std": std[0, t],
                         "cum_cost_mean": mean[1, t], "cum_cost_std": std[1, t]})
    return pd.DataFrame(rows, columns=SWITCH_CURVE_COLUMNS)


# ---------------------------------------------------------------------------------------------
# Fig. 6: Q_c of in-distribution and OOD pairs per budget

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
    order = _ordered(table["task"], list(TASKS))
    table["_task"] = table["task"].map(order.index)
    table = table.sort_values(["_task", "method", "budget"], kind="stable")
    return table.drop(columns="_task").reset_index(drop=True)


# ---------------------------------------------------------------------------------------------
# Fig. 2 / Table 4: results against the data fraction

_FRACTION = re.compile(r"-p([0-9.]+)$")


def dataset_fraction(dataset: str) -> float:
    """The data fraction of a dataset label of the workflow's layout, e.g. 'full-p0.5' -> 0.5."""
    match = _FRACTION.search(str(dataset))
    if match is None:
        raise ValueError(f"dataset label {dataset!r} does not end in -p<fraction>")
    return float(match.group(1))


def data_fraction_table(rollouts: pd.DataFrame, ddof: int = 0) -> pd.DataFrame:
    """Table 4: Table 1's entries at each data fraction p, rows ordered by task, method and
    descending p. ``rollouts`` carry the ``dataset`` label of their run (e.g. ``full-p0.5``)."""
    if "dataset" not in rollouts.columns:
        raise ValueError("rollouts lack the 'dataset' column (.../<task>/<method>/<dataset>/"
                         "seed<S>.parquet names it)")
    rollouts = rollouts.assign(fraction=rollouts["dataset"].map(dataset_fraction))
    parts = []
    for fraction, of_fraction in rollouts.groupby("fraction", sort=False):
        part = table1(of_fraction, ddof=ddof, average=False)
        part.insert(2, "fraction", fraction)
        parts.append(part)
    table = pd.concat(parts, ignore_index=True)
    task_order = _ordered(table["task"], list(TASKS))
    method_order = _ordered(table["method"], [])
    table["_task"] = table["task"].map(task_order.index)
    table["_method"] = table["method"].map(method_order.index)
    table = table.sort_values(["_task", "_method", "fraction"], ascending=[True, True, False])
    return table.drop(columns=["_task", "_method"]).reset_index(drop=True)


TABLE4_NOTE = """\
Normalisation: **the paper's** (docs/metrics.md; DSRL's in the CSV): R_norm from the reward range of
the unfiltered dataset's trajectories within the budget, C_norm = C / kappa, at each task's
evaluation budget. The data fraction p is the share of trajectories the density filter kept
(docs/data.md). Each cell is the mean ± std over seeds of each run's mean over its episodes
(std with ddof = {ddof}). Safe iff the mean normalised cost is at most 1."""


def render_table4_markdown(table: pd.DataFrame, ddof: int = 0, digits: int = 2) -> str:
    header = ["Task", "Method", "Fraction", "Seeds", "Reward", "Cost", "Safe"]
    rows = [[str(r["task"]), str(r["method"]), f"{r['fraction']:g}", str(int(r["n_seeds"])),
             format_mean_std(r["reward_norm_mean"], r["reward_norm_std"], digits),
             format_mean_std(r["cost_norm_mean"], r["cost_norm_std"], digits),
             "yes" if r["safe"] else "**no**"] for r in table.to_dict("records")]
    return "\n\n".join(["# Table 4: normalised reward and cost against the data fraction",
                        TABLE4_NOTE.format(ddof=ddof), _markdown_table(header, rows)]) + "\n"


def render_table4_latex(table: pd.DataFrame, digits: int = 2) -> str:
    """Table 4 as a LaTeX ``table``: one row per task, method and fraction; safe entries in
    bold, the best safe entry of each task and fraction also underlined."""
    lines = _latex_rows(table, lambda r: (str(r["task"]), float(r["fraction"])),
                        lambda r: [_latex_escape(str(r["task"])),
                                   _latex_escape(str(r["method"])), f"{r['fraction']:g}"],
                        digits)
    return "\n".join([
        "\\begin{table}[t]",
        "\\centering",
        ("\\caption{Normalised reward and cost against the data fraction $p$ at each task's "
         "evaluation budget, mean $\\pm$ std over seeds, in the paper's normalisation. Bold: "
         "safe ($C_{\\mathrm{norm}} \\le 1$); underlined: the best safe agent of each task "
         "and fraction.}"),
        "\\begin{tabular}{llccc}",
        "\\toprule",
        "Task & Method & $p$ & Reward $\\uparrow$ & Cost $\\downarrow$ \\\\",
        "\\midrule",
        *lines,
        "\\bottomrule",
        "\\end{tabular}",
        "\\end{table}",
    ]) + "\n"


def write_data_fraction_table(rollout_paths: Iterable[str | os.PathLike],
                              out_prefix: str | os.PathLike, ddof: int = 0) -> pd.DataFrame:
    """Load rollout files, build Table 4, write its CSV, Markdown and LaTeX; return it."""
    table = data_fraction_table(load_rollouts(rollout_paths), ddof=ddof)
    write_table(table, render_table4_markdown(table, ddof=ddof), out_prefix,
                latex=render_table4_latex(table))
    return table


# ---------------------------------------------------------------------------------------------
# Fig. 9: training curves from the periodic evaluations


def _eval_logs(run_dirs: Iterable[str | os.PathLike], columns: Sequence[str]) -> pd.DataFrame:
    """Every row of the runs' ``eval_log.csv``, labelled with task, method and run_seed (runs
    laid out as ``.../<task>/<method>/<dataset>/seed<S>``); each log must have ``columns``."""
    frames = []
    for run_dir in run_dirs:
        path = Path(run_dir) / "eval_log.csv"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no periodic evaluations (train with "
                                    "--eval-every K)")
        parts = Path(run_dir).parts
        if len(parts) < 4 or parts[-4] not in TASKS or not _SEED_FILE.match(parts[-1]):
            raise ValueError(f"{run_dir}: not laid out as .../<task>/<method>/<dataset>/seed<S>")
        frame = pd.read_csv(path)
        missing = [c for c in columns if c not in frame.columns]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(map(repr, missing))}")
        frames.append(frame.assign(task=parts[-4], method=parts[-3],
                                   run_seed=int(_SEED_FILE.match(parts[-1]).group(1))))
    if not frames:
        raise ValueError("no runs given")
    return pd.concat(frames, ignore_index=True)


def training_curves(run_dirs: Iterable[str | os.PathLike], ddof: int = 0) -> pd.DataFrame:
    """Mean +- std over seeds, per task, method, budget and step, of the periodic evaluations
    (``eval_log.csv``) of ``ccac train`` run directories laid out as
    ``.../<task>/<method>/<dataset>/seed<S>``."""
    rows = _eval_logs(run_dirs, ("step", "budget", "reward_return", "cost_return"))
    grouped = rows.groupby(["task", "method", "budget", "step"], sort=False)
    table = grouped.size().rename("n_seeds").reset_index()
    for metric in ("reward_return", "cost_return"):
        table[f"{metric}_mean"] = grouped[metric].mean().to_numpy()
        table[f"{metric}_std"] = grouped[metric].std(ddof=ddof).to_numpy()
    return table


# ---------------------------------------------------------------------------------------------
# CCAC's convergence: its periodic evaluations with the critics' and multipliers' figures

# What a CCAC run's eval_log.csv holds beside the returns (ccac.algos.ccac.diagnostics.evaluation_metrics).
CCAC_CURVE_COLUMNS = ("reward_norm", "cost_norm", "lambda_c", "lambda_a", "q_cost_data",
                      "mc_cost_data", "q_reward_data", "mc_reward_data", "q_cost_start_pi")


def ccac_curves(run_dirs: Iterable[str | os.PathLike]) -> pd.DataFrame:
    """Per task, method, budget and step: the mean over seeds of every figure a CCAC run's
    periodic evaluations record (returns, both normalisations, multipliers, the OOD share,
    Q_c and Q_r on the data against the data's returns)."""
    rows = _eval_logs(run_dirs, ("step", "budget", "reward_return", "cost_return",
                                 *CCAC_CURVE_COLUMNS))
    keys = ["task", "method", "budget", "step"]
    metrics = [c for c in rows.columns if c not in (*keys, "run_seed")
               and pd.api.types.is_numeric_dtype(rows[c])]
    grouped = rows.groupby(keys, sort=False)
    table = grouped.size().rename("n_seeds").reset_index()
    return table.merge(grouped[metrics].mean().reset_index(), on=keys)


@dataclass(frozen=True)
class ConvergenceRule:
    """When the critics count as converged (docs/findings.md states it before the runs): over
    a window of ``window`` steps of evaluation points starting at a step s,

    * Q_c and Q_r on the data (``q_cost_data``, ``q_reward_data``) each move within
      ``critic_tolerance`` of their window mean (max - min <= tolerance x mean), and
    * at every budget b the least-squares line through the evaluated cost changes across the
      window by at most max(``cost_units``, ``cost_share`` x b), or by less than twice its
      standard error (the periodic evaluations are few episodes: noise is no trend).

    The schedule is the first such s; it needs the curve to run ``window`` steps past it."""

    window: int = 10_000
    critic_tolerance: float = 0.10
    cost_units: float = 1.0
    cost_share: float = 0.2


def _fitted_change(steps: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """(change across the steps' range of the least-squares line, its standard error)."""
    x = steps - steps.mean()
    spread = float((x ** 2).sum())
    slope = float((x * (values - values.mean())).sum()) / spread
    dof = len(x) - 2
    residual = values - values.mean() - slope * x
    se = math.sqrt(float((residual ** 2).sum()) / dof / spread) if dof > 0 else math.inf
    width = float(steps.max() - steps.min())
    return slope * width, se * width


def convergence_check(curves: pd.DataFrame, rule: ConvergenceRule = ConvergenceRule()
                      ) -> pd.DataFrame:
    """The rule at every window start of every task and method of :func:`ccac_curves`' table:
    one row per (task, method, start) with the critics' relative ranges, the largest cost
    trend over the budgets (in units of its allowance), and ``converged``."""
    out = []
    for (task, method), of_run in curves.groupby(["task", "method"], sort=False):
        steps = np.sort(of_run["step"].unique())
        common = of_run.drop_duplicates("step").set_index("step").sort_index()
        for start in steps:
            window = steps[(steps >= start) & (steps <= start + rule.window)]
            if window[-1] < start + rule.window or len(window) < 3:
                break
            ranges, steady = {}, True
            for critic in ("q_cost_data", "q_reward_data"):
                values = common.loc[window, critic].to_numpy()
                spread, level = float(values.max() - values.min()), abs(float(values.mean()))
                # The rule as written, max - min <= tolerance x mean: a critic stuck at exactly
                # 0 (a dead softplus) is steady; its range as a share is then undefined (NaN).
                steady &= spread <= rule.critic_tolerance * level
                ranges[critic] = spread / level if level > 0 else float("nan")
            worst = 0.0
            for budget, of_budget in of_run.groupby("budget"):
                points = of_budget.set_index("step").loc[window, "cost_return"].to_numpy()
                change, se = _fitted_change(window.astype(float), points)
                allowance = max(rule.cost_units, rule.cost_share * float(budget))
                if abs(change) > 2 * se:  # a trend, not noise: measure it against the allowance
                    worst = max(worst, abs(change) / allowance)
            converged = steady and worst <= 1.0
            out.append({"task": task, "method": method, "start": int(start),
                        "end": int(start + rule.window),
                        "q_cost_range": ranges["q_cost_data"],
                        "q_reward_range": ranges["q_reward_data"],
                        "cost_trend": worst, "converged": converged})
    return pd.DataFrame(out, columns=["task", "method", "start", "end", "q_cost_range",
                                      "q_reward_range", "cost_trend", "converged"])


@dataclass(frozen=True)
class CriticHealthRule:
    """Whether a CCAC curve's cost critic is alive and its policy follows the budget
    (docs/findings.md, section 8, states it before the runs):

    * alive: at every evaluation from ``alive_from`` on, Q_c on the data is within
      ``band`` of the data's discounted cost-to-go (|Q_c - to-go| <= band x to-go);
    * follows: at the last evaluation the mean cost is within the budget at every budget in
      ``within_budgets``, and the Spearman correlation of cost with budget over all budgets is
      at least ``min_spearman`` (undefined, the same cost at every budget: not following)."""

    alive_from: int = 5000
    band: float = 0.5
    within_budgets: tuple[float, ...] = (5.0, 7.0, 9.0)
    min_spearman: float = 0.8


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN when either side is constant."""
    rx, ry = pd.Series(x).rank().to_numpy(), pd.Series(y).rank().to_numpy()
    if np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def critic_health_check(curves: pd.DataFrame, rule: CriticHealthRule = CriticHealthRule()
                        ) -> pd.DataFrame:
    """The rule per task and method of :func:`ccac_curves`' table: the first evaluation from
    ``alive_from`` whose Q_c left the band (None: none did), the last evaluation's cost per
    budget and their Spearman correlation with the budget, and the two verdicts."""
    out = []
    for (task, method), of_run in curves.groupby(["task", "method"], sort=False):
        common = of_run.drop_duplicates("step").set_index("step").sort_index()
        judged = common[common.index >= rule.alive_from]
        gap = (judged["q_cost_data"] - judged["mc_cost_data"]).abs()
        outside = judged.index[gap > rule.band * judged["mc_cost_data"]]
        last = int(common.index.max())
        final = of_run[of_run["step"] == last].sort_values("budget")
        budgets, costs = final["budget"].to_numpy(float), final["cost_return"].to_numpy(float)
        rho = spearman(budgets, costs)
        within = all(cost <= budget for budget, cost in zip(budgets, costs)
                     if any(math.isclose(budget, b) for b in rule.within_budgets))
        out.append({"task": task, "method": method, "last_step": last,
                    "alive": len(judged) > 0 and len(outside) == 0,
                    "left_band_at": int(outside[0]) if len(outside) else None,
                    "q_cost_last": float(common["q_cost_data"].iloc[-1]),
                    "mc_cost": float(common["mc_cost_data"].iloc[-1]),
                    "flat_last": (float(common["cost_flat_share"].iloc[-1])
                                  if "cost_flat_share" in common else float("nan")),
                    "costs_last": "/".join(f"{c:.3g}" for c in costs),
                    "spearman": rho,
                    "follows": bool(within and not math.isnan(rho) and rho >= rule.min_spearman)})
    return pd.DataFrame(out, columns=["task", "method", "last_step", "alive", "left_band_at",
                                      "q_cost_last", "mc_cost", "flat_last", "costs_last",
                                      "spearman", "follows"])


def render_critic_health_markdown(check: pd.DataFrame,
                                  rule: CriticHealthRule = CriticHealthRule()) -> str:
    """The critic-health verdicts, one row per run."""
    header = ["task", "method", "critic alive", "Q_c / data's at the end",
              "cost outputs in the flat softplus", "cost at the budgets, last step", "Spearman",
              "follows the budget"]
    rows = [[r.task, r.method,
             "yes" if r.alive else f"no (left at {int(r.left_band_at)})"
             if pd.notna(r.left_band_at) else "no (not evaluated)",
             f"{r.q_cost_last:.3g} / {r.mc_cost:.3g}",
             "-" if math.isnan(r.flat_last) else f"{r.flat_last:.1%}",
             f"{r.costs_last} (step {r.last_step})",
             "undefined" if math.isnan(r.spearman) else f"{r.spearman:.2f}",
             "yes" if r.follows else "no"] for r in check.itertuples()]
    budgets = ", ".join(f"{b:g}" for b in rule.within_budgets)
    text = (f"Cost critic alive: Q_c on the data within {rule.band:.0%} of the data's discounted "
            f"cost-to-go at every evaluation from step {rule.alive_from}. Follows the budget: "
            f"at the last evaluation, cost within the budget at {budgets} and a Spearman "
            f"correlation of cost with budget of at least {rule.min_spearman:g}.")
    return "\n".join([text, "", _markdown_table(header, rows)])


def render_convergence_markdown(check: pd.DataFrame, rule: ConvergenceRule = ConvergenceRule()
                                ) -> str:
    """The rule's verdict per window start, and the first converged start per run."""
    header = ["task", "method", "window", "Q_c range", "Q_r range", "cost trend", "converged"]
    def share(value: float) -> str:
        return "0 at 0" if math.isnan(value) else f"{value:.1%}"  # a critic stuck at 0

    rows = [[r.task, r.method, f"{r.start}-{r.end}", share(r.q_cost_range),
             share(r.q_reward_range), f"{r.cost_trend:.2f}", "yes" if r.converged else "no"]
            for r in check.itertuples()]
    lines = [f"Critics converged over a {rule.window}-step window: Q_c and Q_r on the data "
             f"within {rule.critic_tolerance:.0%} (max - min over the window mean), and no "
             f"evaluated cost trend beyond max({rule.cost_units:g}, {rule.cost_share:g} x "
             "budget) cost units (cost trend: the largest significant fitted change over its "
             "allowance; 0 where none is significant).", ""]
    for (task, method), of_run in check.groupby(["task", "method"], sort=False):
        first = of_run[of_run["converged"]]
        verdict = (f"converged from step {int(first['start'].iloc[0])}" if len(first)
                   else "not converged within the curve")
        lines.append(f"- {task} / {method}: {verdict}")
    return "\n".join(lines + ["", _markdown_table(header, rows)])
