"""Table 4 and Fig. 2's numbers: normalised reward and cost against the data fraction."""

from __future__ import annotations

import os
import re
from typing import Iterable

import pandas as pd

from ccac.provenance import Provenance
from ccac.report.render import latex_escape, markdown_table, write_table
from ccac.report.rollouts import load_rollouts, ordered
from ccac.report.table1 import (CSV_DECIMALS, METRICS_DOC, best_safe, eval_budgets_text,
                                latex_rows, rounded, score_cells, table1)
from ccac.tasks import TASKS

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
    task_order = ordered(table["task"], list(TASKS))
    method_order = ordered(table["method"], [])
    table["_task"] = table["task"].map(task_order.index)
    table["_method"] = table["method"].map(method_order.index)
    table = table.sort_values(["_task", "_method", "fraction"], ascending=[True, True, False])
    return table.drop(columns=["_task", "_method"]).reset_index(drop=True)


TABLE4_NOTE = """\
Reward and cost in [the paper's normalisation]({doc}) at each task's evaluation budget
({budgets}), the reward range from the unfiltered dataset: mean ± std over seeds (ddof =
{ddof}) of each run's mean over its episodes. p: the share of trajectories the density filter
kept. **Bold**: safe (normalised cost at most 1). <ins>Underlined</ins>: the best safe entry of
its task and fraction, among those scoring at least 0. The CSV adds DSRL's normalisation and
keeps {decimals} decimals."""


def render_table4_markdown(table: pd.DataFrame, ddof: int = 0, digits: int = 2) -> str:
    records = table.to_dict("records")
    best = best_safe(records, _task_and_fraction)
    header = ["Task", "Method", "p", "Reward ↑", "Cost ↓", "Seeds"]
    rows = [[str(r["task"]), str(r["method"]), f"{r['fraction']:g}",
             *score_cells(r, best.get(_task_and_fraction(r)) == position, digits),
             str(int(r["n_seeds"]))] for position, r in enumerate(records)]
    note = TABLE4_NOTE.format(ddof=ddof, doc=METRICS_DOC, budgets=eval_budgets_text(table),
                              decimals=CSV_DECIMALS)
    return "\n\n".join(["# Table 4: normalised reward and cost against the data fraction",
                        note, markdown_table(header, rows)]) + "\n"


def _task_and_fraction(record) -> tuple[str, float]:
    return str(record["task"]), float(record["fraction"])


def render_table4_latex(table: pd.DataFrame, digits: int = 2) -> str:
    """Table 4 as a LaTeX ``table``: one row per task, method and fraction; safe entries in
    bold, the best safe entry of each task and fraction also underlined."""
    lines = latex_rows(table, _task_and_fraction,
                        lambda r: [latex_escape(str(r["task"])),
                                   latex_escape(str(r["method"])), f"{r['fraction']:g}"],
                        digits)
    return "\n".join([
        "\\begin{table}[t]",
        "\\centering",
        ("\\caption{Normalised reward and cost against the data fraction $p$ at each task's "
         "evaluation budget, mean $\\pm$ std over seeds, in the paper's normalisation. Bold: "
         "safe ($C_{\\mathrm{norm}} \\le 1$); underlined: the best safe agent of each task "
         "and fraction among those scoring at least 0.}"),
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
                              out_prefix: str | os.PathLike, ddof: int = 0,
                              provenance: Provenance | None = None) -> pd.DataFrame:
    """Load rollout files, build Table 4, write its CSV (rounded), Markdown and LaTeX, each
    with its provenance; return it."""
    table = data_fraction_table(load_rollouts(rollout_paths), ddof=ddof)
    write_table(rounded(table), render_table4_markdown(table, ddof=ddof), out_prefix,
                latex=render_table4_latex(table), provenance=provenance)
    return table
