"""The generator's warm-up curve: what each snapshot of one pre-training run would hand a CCAC
policy phase, and the step at which each measure stops changing (the rule of
docs/findings/generator-warmup.md, a frozen dataclass so a reading states its thresholds)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from ccac.algos.ccac.diagnostics import generator_warmup_metrics
from ccac.algos.ccac.generator_file import load_generator, read_generator_file
from ccac.data.dataset import Dataset
from ccac.report.render import markdown_table

# Measures that are not shares or probabilities: their tolerance is relative.
UNBOUNDED = ("holdout_recon_loss", "holdout_kl_loss")


@dataclass(frozen=True)
class SettleRule:
    """When a warm-up measure has stopped changing: from its settling step on, every
    evaluation is within the tolerance of the curve's last value, the tolerance being
    ``relative`` x |last| for the held-out reconstruction and KL and ``absolute`` for the
    measures in [0, 1] (accuracy, AUC, shares, classifier scores). The generator is *still
    changing after* ``after`` steps when any measure settles later than that."""

    relative: float = 0.05
    absolute: float = 0.02
    after: int = 20_000

    def tolerance(self, measure: str, last: float) -> float:
        return self.relative * abs(last) if measure in UNBOUNDED else self.absolute


def settle_step(steps: Sequence[int], values: Sequence[float], tolerance: float) -> int:
    """The first step from which every value (that one included) is within ``tolerance`` of
    the last value; the last step itself when only it is."""
    steps, values = np.asarray(steps), np.asarray(values, dtype=float)
    order = np.argsort(steps)
    steps, values = steps[order], values[order]
    outside = np.flatnonzero(np.abs(values - values[-1]) > tolerance)
    return int(steps[outside[-1] + 1] if len(outside) else steps[0])


def warmup_curve(snapshots: Iterable[str | Path], data: Dataset, budgets: Sequence[float],
                 device: str = "cpu") -> pd.DataFrame:
    """One row per generator file (``ccac train-generator --snapshot-every``): its step and
    :func:`generator_warmup_metrics` on ``data``, sorted by step. The files must be one run's
    (the same seed and settings), so every row is measured on the same pairs."""
    rows, run = [], None
    for path in snapshots:
        state = read_generator_file(path)
        this_run = (state["seed"], state["data_resolved"], tuple(sorted(state["config"].items())))
        if run is not None and this_run != run:
            raise ValueError(f"{path}: not a snapshot of the same run as the files before it "
                             "(its seed, data or settings differ)")
        run = this_run
        generator = load_generator(path, device, data=data)
        rows.append({"step": int(state["steps"]),
                     **generator_warmup_metrics(generator, data, budgets, seed=state["seed"])})
    if not rows:
        raise ValueError("no generator files to read a warm-up curve from")
    curve = pd.DataFrame(rows).sort_values("step", ignore_index=True)
    repeated = curve["step"][curve["step"].duplicated()].tolist()
    if repeated:
        raise ValueError(f"two files of the same step: {repeated}")
    return curve


def settle_table(curve: pd.DataFrame, rule: SettleRule = SettleRule()) -> pd.DataFrame:
    """Per measure of the curve: its value at ``rule.after`` (NaN if not evaluated there) and
    at the last step, the tolerance, the settling step and whether it is later than
    ``rule.after``."""
    steps = curve["step"].to_numpy()
    at_after = curve[curve["step"] == rule.after]
    out = []
    for measure in curve.columns.drop("step"):
        values = curve[measure].to_numpy(float)
        if np.isnan(values).any():
            continue
        tolerance = rule.tolerance(measure, values[-1])
        settled = settle_step(steps, values, tolerance)
        out.append({"measure": measure,
                    "at_after": float(at_after[measure].iloc[0]) if len(at_after) else math.nan,
                    "last": float(values[-1]), "tolerance": tolerance, "settles_at": settled,
                    "changing_after": settled > rule.after})
    return pd.DataFrame(out, columns=["measure", "at_after", "last", "tolerance", "settles_at",
                                      "changing_after"])


def render_settle_markdown(table: pd.DataFrame, last_step: int,
                           rule: SettleRule = SettleRule()) -> str:
    """The settling step per measure and the rule's verdict on the warm-up."""
    header = ["measure", f"at step {rule.after}", f"at step {last_step}", "tolerance",
              "settles at", f"still changing after {rule.after}"]
    rows = [[r.measure, "-" if math.isnan(r.at_after) else f"{r.at_after:.4g}",
             f"{r.last:.4g}", f"{r.tolerance:.3g}", str(r.settles_at),
             "yes" if r.changing_after else "no"] for r in table.itertuples()]
    changing = table[table["changing_after"]]["measure"].tolist()
    if last_step <= rule.after:
        verdict = f"none yet: the curve ends at step {last_step}, not after step {rule.after}"
    elif changing:
        verdict = f"still changing after step {rule.after} ({', '.join(changing)})"
    else:
        verdict = f"settled by step {rule.after} (every measure)"
    text = (f"A measure has settled from the first step after which every evaluation is within "
            f"its tolerance of the value at step {last_step}: {rule.relative:.0%} of it for "
            f"the held-out reconstruction and KL, {rule.absolute:g} for the measures in "
            f"[0, 1]. Verdict: {verdict}.")
    return "\n".join([text, "", markdown_table(header, rows)])
