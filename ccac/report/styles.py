"""One look per method, the same in every figure.

A method's colour and marker follow from its name alone, never from the order in which a
figure happens to meet it, so CCAC is red and CDT pink in Fig. 3, Fig. 4 and every other one.

- The paper's method and each baseline have a colour and a marker of their own
  (:data:`ALGORITHM_STYLES`).
- A grid entry named after one of them plus a suffix (``ccac_no_ood``, ``bcq_lag_fixed``) is a
  variant of it: its colour and marker, hollow, on a dashed or dash-dotted line (from a hash
  of the name); two variants of one algorithm in a figure are told apart by their labels.
- Any other name gets a colour, marker and dotted line from a hash of the name: stable across
  figures and runs, though two such names may share a colour.
"""

from __future__ import annotations

import zlib
from typing import Iterable

# Colours chosen apart on the tab10/tab20 palettes; reference lines are drawn in black/grey.
ALGORITHM_STYLES: dict[str, dict[str, str]] = {
    "ccac": {"color": "#d62728", "marker": "o"},       # red: the paper's method
    "bc_safe": {"color": "#7f7f7f", "marker": "s"},    # grey
    "coptidice": {"color": "#1f77b4", "marker": "^"},  # blue
    "cpq": {"color": "#ff7f0e", "marker": "v"},        # orange
    "bcq_lag": {"color": "#2ca02c", "marker": "D"},    # green
    "bear_lag": {"color": "#9467bd", "marker": "P"},   # purple
    "cql_saute": {"color": "#8c564b", "marker": "X"},  # brown
    "cdt": {"color": "#e377c2", "marker": "*"},        # pink
    "fisor": {"color": "#17becf", "marker": "h"},      # cyan
    "voce": {"color": "#bcbd22", "marker": "<"},       # olive
    "trebi": {"color": "#393b79", "marker": ">"},      # navy
}
OTHER_COLOURS = ("#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2",
                 "#dbdb8d", "#9edae5", "#637939")
OTHER_MARKERS = ("o", "s", "^", "v", "D", "P", "X")
VARIANT_LINESTYLES = ("--", "-.", (0, (5, 1, 1, 1, 1, 1)))


def base_algorithm(method: str) -> str | None:
    """The algorithm a method's name starts from (the longest match), or None."""
    matches = [name for name in ALGORITHM_STYLES
               if method == name or method.startswith(name + "_")]
    return max(matches, key=len) if matches else None


def method_style(method: str) -> dict:
    """Colour, marker, line style and marker fill of one method, from its name alone."""
    base = base_algorithm(method)
    if base == method:
        return {**ALGORITHM_STYLES[base], "linestyle": "-", "fillstyle": "full"}
    code = zlib.crc32(method.encode("utf-8"))
    if base is not None:
        return {**ALGORITHM_STYLES[base], "fillstyle": "none",
                "linestyle": VARIANT_LINESTYLES[code % len(VARIANT_LINESTYLES)]}
    return {"color": OTHER_COLOURS[code % len(OTHER_COLOURS)],
            "marker": OTHER_MARKERS[(code // len(OTHER_COLOURS)) % len(OTHER_MARKERS)],
            "linestyle": ":", "fillstyle": "full"}


def method_styles(methods: Iterable[str]) -> dict[str, dict]:
    """:func:`method_style` of each distinct method, in order of first appearance."""
    return {method: method_style(method) for method in dict.fromkeys(methods)}
