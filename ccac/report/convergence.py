"""Rules read off CCAC's training curves: whether its critics have converged over a window,
and whether its cost critic stays alive and the policy follows the budget (the rule of
docs/findings/critic-study.md). Each rule is a frozen dataclass, so a reading states its
thresholds."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from ccac.report.render import markdown_table

@dataclass(frozen=True)
class ConvergenceRule:
    """When the critics count as converged (docs/findings/ states it before the runs): over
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
    (docs/findings/critic-study.md, states it before the runs):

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
    return "\n".join([text, "", markdown_table(header, rows)])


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
    return "\n".join(lines + ["", markdown_table(header, rows)])
