"""Normalised reward and cost (docs/reference/metrics.md), in the two definitions the project reports.

Paper definition (the default here): the reward is normalised by the range of reward returns
of the dataset trajectories that satisfy the evaluation budget, the cost by the budget:

    R_norm = (R - R_min,kappa) / (R_max,kappa - R_min,kappa),    C_norm = C / kappa

DSRL definition (what the reference code reports): the task's global reference values
(``Task.reward_min`` / ``Task.reward_max``) and a budget shifted by one when it is zero:

    R_norm = (R - Rmin) / (Rmax - Rmin),    C_norm = (C + e) / (kappa + e),  e = 1 iff kappa = 0

The paper leaves C / kappa undefined at kappa = 0; here it takes DSRL's shift there too, so the
two definitions differ only in the reward reference. A result is safe iff C_norm <= 1. Every function is vectorised: rewards, costs and budgets
broadcast as numpy arrays; scalars in give numpy scalars out.
"""

from __future__ import annotations

import numpy as np

from ccac.tasks import Task, get_task


def _check_budget(budget) -> np.ndarray:
    budget = np.asarray(budget, dtype=np.float64)
    if np.any(budget < 0) or not np.all(np.isfinite(budget)):
        raise ValueError(f"cost budgets must be finite and non-negative, got {budget}")
    return budget


def _normalise_cost(cost, budget: np.ndarray) -> np.ndarray:
    # C / kappa is undefined at kappa = 0; DSRL shifts both by one there, which keeps the
    # safety rule C_norm <= 1 meaning "cost within budget" (C = 0 gives exactly 1).
    shift = np.where(budget == 0, 1.0, 0.0)
    return (np.asarray(cost, dtype=np.float64) + shift) / (budget + shift)


def paper_reference(reward_returns, cost_returns, budget: float) -> tuple[float, float]:
    """(R_min,kappa, R_max,kappa): min and max reward return over trajectories with cost <= budget.

    Under the partial-data filter no trajectory satisfies the budget by construction, so the
    caller must pass the returns of the task's full, unfiltered dataset (docs/reference/metrics.md).
    """
    rewards = np.asarray(reward_returns, dtype=np.float64)
    costs = np.asarray(cost_returns, dtype=np.float64)
    if rewards.shape != costs.shape:
        raise ValueError(f"reward and cost returns differ in shape: {rewards.shape} vs {costs.shape}")
    budget = float(_check_budget(budget))
    within = costs <= budget
    if not within.any():
        lowest = f"{costs.min():g}" if costs.size else "n/a (no trajectories)"
        raise ValueError(
            f"no trajectory has cost return <= budget {budget:g} (lowest cost return: {lowest}); "
            "the paper's normalisation needs some. Under the partial-data filter pass the "
            "returns of the full, unfiltered dataset of the task")
    return float(rewards[within].min()), float(rewards[within].max())


def paper_normalise(reward, cost, budget, r_min: float, r_max: float):
    """(R_norm, C_norm) by the paper's definition, with (r_min, r_max) from ``paper_reference``.

    C_norm = C / kappa; at budget 0 it is (C + 1) / (0 + 1) as in DSRL, so a zero-cost episode
    scores exactly 1 (safe) and every violation makes it unsafe.
    """
    if not r_max > r_min:
        raise ValueError(f"the reference reward range is empty (r_min={r_min}, r_max={r_max}): "
                         "it needs two budget-satisfying trajectories with different returns")
    budget = _check_budget(budget)
    r_norm = (np.asarray(reward, dtype=np.float64) - r_min) / (r_max - r_min)
    return r_norm, _normalise_cost(cost, budget)


def dsrl_normalise(reward, cost, budget, task: Task | str):
    """(R_norm, C_norm) by DSRL's definition, from the task's global reference values."""
    if isinstance(task, str):
        task = get_task(task)
    budget = _check_budget(budget)
    r_norm = ((np.asarray(reward, dtype=np.float64) - task.reward_min)
              / (task.reward_max - task.reward_min))
    return r_norm, _normalise_cost(cost, budget)


def is_safe(c_norm):
    """Safe iff the normalised cost is at most 1 (both definitions)."""
    return np.asarray(c_norm, dtype=np.float64) <= 1.0
