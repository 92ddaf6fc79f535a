"""Table 1 (and Tables 2 and 6, the same layout on other slices): normalised reward and cost
per task and method at the task's evaluation budget, over seeds."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import pandas as pd

from ccac.report.render import format_mean_std, format_steps, latex_escape, markdown_table, write_table
from ccac.report.rollouts import (AVERAGE, METRICS, eval_budget_rows, load_rollouts, ordered,
                                  summarise_over_seeds, training_steps)
from ccac.tasks import TASKS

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
    task_order = ordered(table["task"], list(TASKS))
    method_order = ordered(table["method"], list(methods or []))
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


TABLE1_NOTE = """\
Normalisation: **the paper's** (docs/reference/metrics.md), in the Reward and Cost columns: for the evaluation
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
        markdown_table(header, rows),
    ]) + "\n"


def latex_rows(table: pd.DataFrame, group, leading, digits: int) -> list[str]:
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
    lines = latex_rows(table, lambda r: str(r["task"]),
                        lambda r: [latex_escape(str(r["task"])),
                                   latex_escape(str(r["method"]))], digits)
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


def write_table1(rollout_paths: Iterable[str | os.PathLike], out_prefix: str | os.PathLike,
                 ddof: int = 0, kind: str = "table1") -> tuple[Path, ...]:
    """Load rollout files, build Table 1 (or the ``kind`` of :data:`TABLE_KINDS` the files
    are the slice of), write its CSV, Markdown and LaTeX; return the paths."""
    table_kind(kind)
    table = table1(load_rollouts(rollout_paths), ddof=ddof)
    return write_table(table, render_table1_markdown(table, ddof=ddof, kind=kind), out_prefix,
                       latex=render_table1_latex(table, kind=kind))
