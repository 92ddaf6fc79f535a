"""Tables as text: mean +- std cells, Markdown and LaTeX, written atomically."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import pandas as pd

from ccac.io import atomic_path
from ccac.provenance import Provenance

def format_mean_std(mean: float, std: float, digits: int = 2) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines)


def latex_escape(text: str) -> str:
    return re.sub(r"([_%&#$])", r"\\\1", text)


def write_table(table: pd.DataFrame, markdown: str, out_prefix: str | os.PathLike,
                latex: str | None = None,
                provenance: Provenance | None = None) -> tuple[Path, ...]:
    """Write ``<out_prefix>.csv``, ``<out_prefix>.md`` and, given ``latex``,
    ``<out_prefix>.tex`` atomically, each with the provenance (commit, grid, date: in the
    Markdown and LaTeX as a last line, beside the CSV as a file); return the tables' paths."""
    provenance = provenance or Provenance.now()
    markdown = provenance.markdown(markdown)
    latex = None if latex is None else provenance.latex(latex)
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
    provenance.write_sidecar(prefix.with_name(prefix.name + ".csv"))
    return tuple(paths)


def format_steps(steps: float, reference: float) -> str:
    """``20000 (10%)``: training steps and their share of the reference steps. Shares under
    1% keep two significant digits (``1500 (0.15%)``), so a short run never reads as 0%."""
    if steps is None or pd.isna(steps):
        return "-"
    if reference is None or pd.isna(reference):
        return str(int(steps))
    share = 100.0 * steps / reference
    return f"{int(steps)} ({share:.0f}%)" if share >= 1 else f"{int(steps)} ({share:.2g}%)"
