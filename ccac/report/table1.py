"""Table 1 (and Tables 2 and 6, the same layout on other slices): normalised reward and cost
per task and method at the task's evaluation budget, over seeds."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import pandas as pd

from ccac.provenance import Provenance
from ccac.report.render import (format_mean_std, format_steps, latex_escape, markdown_table,
                                 write_table)
from ccac.report.rollouts import (AVERAGE, METRICS, eval_budget_rows, load_rollouts, ordered,
                                  summarise_over_seeds, training_steps)
from ccac.tasks import TASKS

def table1(rollouts: pd.DataFrame, ddof: int = 0, average: bool = True,
           methods: Sequence[str] | None = None) -> pd.DataFrame:
    """Table 1: whole-dataset results at each task's evaluation budget, mean +- std over seeds.

    ``rollouts`` should hold the runs trained on the whole dataset (the workflow passes only
    those). Rows are ordered by task (the task table's order) then method (``methods``, else as
    they first appear). With ``average`` and two tasks or more, a row per method run on every
    task, with task ``Average``, holds the mean over tasks of the per-task means (its std
    columns are empty).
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
    if average and table["task"].nunique() >= 2:
        averages = []
        n_tasks = table["task"].nunique()
        for method in method_order:
            of_method = table[table["method"] == method]
            if of_method["task"].nunique() < n_tasks:
                continue  # an average over some of the tasks would not compare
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


METRICS_DOC = "../../docs/reference/metrics.md"  # relative to results/tables/, where it is written
CSV_DECIMALS = 3
TABLE1_NOTE = """\
{data} [The paper's normalisation]({doc}) at each task's evaluation budget ({budgets}); mean ±
std over seeds (ddof = {ddof}) of each run's mean over its episodes. **Bold**: safe (cost at
most 1). <ins>Underlined</ins>: the best safe entry of its task scoring at least 0 (the data's
worst trajectory within the budget). Steps: trained, and their share of the reference schedule.
The CSV adds DSRL's normalisation, to {decimals} decimals."""


def eval_budgets_text(table: pd.DataFrame) -> str:
    """``BallRun 5, HopperVelocity 10``: the evaluation budget of each task of ``table``."""
    tasks = [t for t in dict.fromkeys(table["task"]) if t in TASKS]
    return ", ".join(f"{t} {TASKS[t].eval_budget:g}" for t in tasks)


def best_safe(records: list[dict], group) -> dict[object, int]:
    """Per ``group(record)``, the position of the safe entry with the highest mean normalised
    reward, among entries scoring at least 0 (no worse than the data's worst trajectory within
    the budget): a safe policy below that floor is not a result worth marking."""
    best: dict[object, int] = {}
    for position, record in enumerate(records):
        key = group(record)
        if not record["safe"] or not record["reward_norm_mean"] >= 0.0:
            continue
        if key not in best or record["reward_norm_mean"] > records[best[key]]["reward_norm_mean"]:
            best[key] = position
    return best


def score_cells(record: dict, is_best: bool, digits: int, latex: bool = False) -> list[str]:
    """Normalised reward and cost of one entry: bold if safe, also underlined if the best."""
    cells = [format_mean_std(record[f"{m}_mean"], record[f"{m}_std"], digits)
             for m in ("reward_norm", "cost_norm")]
    if latex:
        cells = [c.replace("±", "$\\pm$") for c in cells]
        bold, underline = "\\textbf{{{}}}", "\\underline{{{}}}"
    else:
        bold, underline = "**{}**", "<ins>{}</ins>"
    if record["safe"]:
        cells = [bold.format(c) for c in cells]
    if is_best:
        cells = [underline.format(c) for c in cells]
    return cells


def rounded(table: pd.DataFrame, decimals: int = CSV_DECIMALS) -> pd.DataFrame:
    """The table's score columns rounded for its CSV (the episodes support far fewer digits
    than float arithmetic leaves)."""
    scores = [c for c in table.columns if c.endswith(("_mean", "_std"))]
    return table.round({c: decimals for c in scores})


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
    """Table 1 (or another :data:`TABLE_KINDS` slice) as a Markdown document: a title, a short
    note, one row per entry."""
    kind = table_kind(kind)
    records = table.to_dict("records")
    best = best_safe(records, lambda r: r["task"])
    header = ["Task", "Method", "Reward ↑", "Cost ↓", "Seeds", "Steps (share)"]
    rows = []
    for position, record in enumerate(records):
        seeds = record["n_seeds"]
        rows.append([
            str(record["task"]), str(record["method"]),
            *score_cells(record, best.get(record["task"]) == position, digits),
            "-" if pd.isna(seeds) else str(int(seeds)),
            format_steps(record.get("train_steps"), record.get("reference_steps")),
        ])
    note = TABLE1_NOTE.format(ddof=ddof, data=kind.data, doc=METRICS_DOC,
                              budgets=eval_budgets_text(table), decimals=CSV_DECIMALS)
    if AVERAGE in set(table["task"]):
        note += " Average: the mean of the per-task means (entries run on every task)."
    return "\n\n".join([f"# {kind.title}", note, markdown_table(header, rows)]) + "\n"


def latex_rows(table: pd.DataFrame, group, leading, digits: int) -> list[str]:
    """The body rows of a results table in LaTeX: ``leading(record)``'s cells, then normalised
    reward and cost. Safe entries are in bold; the best safe entry of each ``group(record)``
    (:func:`best_safe`) is also underlined."""
    records = table.to_dict("records")
    best = best_safe(records, group)
    return [" & ".join([*leading(record),
                        *score_cells(record, best.get(group(record)) == position, digits,
                                     latex=True)]) + " \\\\"
            for position, record in enumerate(records)]


def render_table1_latex(table: pd.DataFrame, digits: int = 2, kind: str = "table1") -> str:
    """Table 1 as a LaTeX ``table`` (booktabs): normalised reward and cost in the paper's
    normalisation. Safe entries are in bold, and the best safe entry of each task
    (:func:`best_safe`) is also underlined, as in the paper."""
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
         "underlined: the best safe agent of each task among those scoring at least 0 (the "
         "data's worst trajectory within the budget).}"),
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
                 ddof: int = 0, kind: str = "table1",
                 provenance: Provenance | None = None) -> tuple[Path, ...]:
    """Load rollout files, build Table 1 (or the ``kind`` of :data:`TABLE_KINDS` the files
    are the slice of), write its CSV (rounded, :func:`rounded`), Markdown and LaTeX, each with
    its provenance; return the paths."""
    table_kind(kind)
    table = table1(load_rollouts(rollout_paths), ddof=ddof)
    return write_table(rounded(table), render_table1_markdown(table, ddof=ddof, kind=kind),
                       out_prefix, latex=render_table1_latex(table, kind=kind),
                       provenance=provenance)
