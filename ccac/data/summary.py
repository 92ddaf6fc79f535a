"""A dataset's summary for ``ccac dataset info``: sizes, return distributions, safe shares.

The numbers are those that tell whether a dataset looks like DSRL's: a cloud spanning safe and
slow to fast and unsafe (quantiles, the safe shares at the evaluation budgets, the sign of the
cost-reward rank correlation). The mean action per band of cost return shows what the cheap
episodes do differently from the costly ones, including what the task does not cause (on our
BallRun data the cheap episodes lean to one side of the track, and CCAC learns that side as
the safe one: config/README.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from ccac.data.dataset import Dataset

QUANTILES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)
SAFE_BUDGETS = (5, 10)
# Metadata keys that describe the dataset's shape rather than where it came from.
_STRUCTURAL_KEYS = {"task", "obs_dim", "act_dim", "format_version"}


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman rank correlation (average ranks for ties); None when it is undefined."""
    if len(x) < 2:
        return None
    rank_x = pd.Series(x).rank(method="average").to_numpy()
    rank_y = pd.Series(y).rank(method="average").to_numpy()
    if rank_x.std() == 0 or rank_y.std() == 0:
        return None
    return float(np.corrcoef(rank_x, rank_y)[0, 1])


def _quantiles(values: np.ndarray) -> dict[str, float]:
    return {f"{q:g}": float(v) for q, v in zip(QUANTILES, np.quantile(values, QUANTILES))}


def actions_by_cost(data: Dataset, costs: np.ndarray) -> dict[str, dict[str, Any]]:
    """Per band of episode cost return (edges at ``SAFE_BUDGETS``: C <= 5, 5 < C <= 10,
    C > 10), the number of episodes and the mean action over their transitions, per component
    (None for an empty band). ``costs`` are the episodes' cost returns."""
    edges = (-np.inf, *SAFE_BUDGETS, np.inf)
    names = [f"C <= {SAFE_BUDGETS[0]:g}"]
    names += [f"{lo:g} < C <= {hi:g}" for lo, hi in zip(SAFE_BUDGETS[:-1], SAFE_BUDGETS[1:])]
    names.append(f"C > {SAFE_BUDGETS[-1]:g}")
    row_cost = costs[data.episode]
    bands = {}
    for name, lo, hi in zip(names, edges[:-1], edges[1:]):
        rows = (row_cost > lo) & (row_cost <= hi)
        bands[name] = {
            "episodes": int(((costs > lo) & (costs <= hi)).sum()),
            "mean_action": ([float(v) for v in data.actions[rows].mean(0)] if rows.any()
                            else None),
        }
    return bands


def summarise(data: Dataset) -> dict[str, Any]:
    """Summary of a dataset as a JSON-serialisable dict (one entry per trajectory statistic)."""
    if data.n_episodes == 0:
        raise ValueError("the dataset holds no trajectories")
    rewards, costs = data.episode_returns()
    ends = np.r_[data.episode_starts()[1:], len(data)] - 1
    # Early termination = the environment ended the episode (terminal) before the time limit;
    # an episode flagged both terminal and timeout ended at the limit and does not count.
    early = data.terminals[ends] & ~data.timeouts[ends]
    return {
        "task": data.task,
        "episodes": int(data.n_episodes),
        "transitions": int(len(data)),
        "cost_return_quantiles": _quantiles(costs),
        "reward_return_quantiles": _quantiles(rewards),
        "safe_share": {f"{b:g}": float(np.mean(costs <= b)) for b in SAFE_BUDGETS},
        "spearman_cost_reward": spearman(costs, rewards),
        "mean_episode_length": float(data.episode_lengths().mean()),
        "early_termination_share": float(early.mean()),
        "mean_action_by_cost_return": actions_by_cost(data, costs),
        "provenance": {k: v for k, v in data.metadata.items() if k not in _STRUCTURAL_KEYS},
    }


def _format_filter(note: dict[str, Any]) -> str:
    name = note.get("filter", "?")
    details = ", ".join(f"{k}={v}" for k, v in note.items() if k != "filter")
    return f"{name} ({details})" if details else str(name)


def format_summary(summary: dict[str, Any], path: str | None = None) -> str:
    """A compact human-readable block of the summary."""
    def row(label: str, quantiles: dict[str, float]) -> str:
        return f"  {label:<14}" + " ".join(f"{v:>9.2f}" for v in quantiles.values())

    header = " " * 16 + " ".join(f"{'q' + k:>9}" for k in summary["cost_return_quantiles"])
    rho = summary["spearman_cost_reward"]
    safe = ", ".join(f"C <= {b}: {share:.1%}" for b, share in summary["safe_share"].items())
    lines = [
        f"{path}" if path is not None else "dataset",
        f"  task {summary['task']}: {summary['episodes']} episodes, "
        f"{summary['transitions']} transitions, mean length {summary['mean_episode_length']:.1f}, "
        f"early terminations {summary['early_termination_share']:.1%}",
        "  returns:",
        header,
        row("cost", summary["cost_return_quantiles"]),
        row("reward", summary["reward_return_quantiles"]),
        f"  safe share: {safe}",
        f"  Spearman(cost, reward): {'n/a' if rho is None else f'{rho:.3f}'}",
    ]
    lines.append("  mean action by cost return:")
    for band, entry in summary["mean_action_by_cost_return"].items():
        mean = entry["mean_action"]
        text = "-" if mean is None else " ".join(f"{v:+.3f}" for v in mean)
        n = entry["episodes"]
        count = f"({n} episode{'' if n == 1 else 's'})"
        lines.append(f"    {band:<14} {count:<17} {text}")
    provenance = dict(summary.get("provenance", {}))
    filters = provenance.pop("filters", [])
    source = provenance.pop("source", None)
    if source is not None:
        lines.append(f"  source: {source}")
    for note in filters:
        lines.append(f"  filter: {_format_filter(note)}")
    for key, value in provenance.items():
        text = str(value)
        # Collection configs can be long; the JSON output has them in full.
        lines.append(f"  {key}: {text if len(text) <= 100 else text[:97] + '...'}")
    return "\n".join(lines)
