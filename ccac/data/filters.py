"""Trajectory filters: DSRL's grid filter, the density (data-fraction) filter and the
partial-data filter (docs/reference/data.md).

All filters work on whole trajectories and return a new dataset through
``Dataset.select_episodes``, which appends a note describing the filter to the metadata's
``filters`` list, so a filtered file says how it was made.
"""

from __future__ import annotations

import numpy as np

from ccac.data.dataset import Dataset
from ccac.tasks import DensityPreset, get_task

# Bins used when the task has no DSRL preset for the requested fraction (DSRL has none for
# 0.25 on the Bullet tasks). Cost bins as in every DSRL preset; 20 reward bins is the
# middle of DSRL's 15..50.
DEFAULT_PRESET = DensityPreset(cost_bins=10, reward_bins=20, max_npb=0, min_npb=2)


# ---------------------------------------------------------------------------------------------
# Grid filter


def _bin_index(values: np.ndarray, bins: int, value_range: tuple[float, float] | None):
    """Bin of every value on a regular grid, and whether the value lies inside the range.

    The range is the reference range clipped to the data (DSRL), or the data's own range.
    The top edge belongs to the last bin, so the largest value is not alone in a bin of its
    own (DSRL's floor division would put it in bin ``bins``).
    """
    if bins < 1:
        raise ValueError(f"the number of bins must be at least 1, got {bins}")
    low, high = float(values.min()), float(values.max())
    if value_range is not None:
        low, high = max(low, float(value_range[0])), min(high, float(value_range[1]))
    inside = (values >= low) & (values <= high)
    step = (high - low) / bins
    if step <= 0:
        # Every value in range is the same (or the ranges do not overlap): one bin holds all.
        return np.zeros(len(values), dtype=np.int64), inside
    index = np.floor((values - low) / step).astype(np.int64)
    return np.clip(index, 0, bins - 1), inside


def grid_cells(cost_returns, reward_returns, cost_bins: int, reward_bins: int,
               cost_range: tuple[float, float] | None = None,
               reward_range: tuple[float, float] | None = None) -> np.ndarray:
    """Flat grid-cell id of every trajectory (x = cost return, y = reward return).

    Trajectories outside the reference ranges get -1: DSRL's filter never keeps them.
    """
    costs = np.asarray(cost_returns, dtype=np.float64)
    rewards = np.asarray(reward_returns, dtype=np.float64)
    if costs.shape != rewards.shape or costs.ndim != 1:
        raise ValueError(f"cost and reward returns must be 1-d arrays of the same length, "
                         f"got shapes {costs.shape} and {rewards.shape}")
    if len(costs) == 0:
        return np.zeros(0, dtype=np.int64)
    x, x_inside = _bin_index(costs, cost_bins, cost_range)
    y, y_inside = _bin_index(rewards, reward_bins, reward_range)
    return np.where(x_inside & y_inside, x * reward_bins + y, -1)


def _select_from_cells(cells: np.ndarray, max_npb: int, min_npb: int,
                       rng: np.random.Generator, extra_cells: int = 0) -> np.ndarray:
    """Keep-mask over trajectories given their cell ids.

    A cell with ``min_npb`` or fewer trajectories is dropped; one with more than ``max_npb``
    keeps a random ``max_npb`` of them. ``extra_cells`` of the capped cells, drawn at random,
    keep ``max_npb + 1`` instead: the density filter uses this to hit a fraction between two
    integer caps (with 0 it is exactly DSRL's grid filter).
    """
    if max_npb < 1:
        raise ValueError(f"max_npb must be at least 1, got {max_npb}")
    if min_npb < 0:
        raise ValueError(f"min_npb must be non-negative, got {min_npb}")
    keep = np.zeros(len(cells), dtype=bool)
    ids, counts = np.unique(cells[cells >= 0], return_counts=True)  # sorted: deterministic
    eligible = counts > min_npb
    ids, counts = ids[eligible], counts[eligible]
    caps = np.full(len(ids), max_npb)
    if extra_cells:
        capped = np.flatnonzero(counts > max_npb)
        if extra_cells > len(capped):
            raise ValueError(f"{extra_cells} extra cells requested but only {len(capped)} "
                             f"cells hold more than max_npb={max_npb}")
        caps[rng.choice(capped, size=extra_cells, replace=False)] += 1
    for cell, count, cap in zip(ids, counts, caps):
        members = np.flatnonzero(cells == cell)
        if count > cap:
            members = rng.choice(members, size=cap, replace=False)
        keep[members] = True
    return keep


def grid_filter(cost_returns, reward_returns, cost_bins: int, reward_bins: int, max_npb: int,
                min_npb: int, rng: np.random.Generator | int | None,
                cost_range: tuple[float, float] | None = None,
                reward_range: tuple[float, float] | None = None) -> np.ndarray:
    """DSRL's grid filter (docs/reference/data.md): a keep-mask, one bool per trajectory.

    The cost-reward plane (x = cost return, y = reward return) is cut into
    ``cost_bins x reward_bins`` cells over the reference ranges clipped to the data (the data's
    range where a reference range is None). A cell with more than ``max_npb`` trajectories keeps
    a random ``max_npb``, a cell with ``min_npb`` or fewer is dropped, any other is kept whole.
    Trajectories outside the reference ranges are dropped.
    """
    cells = grid_cells(cost_returns, reward_returns, cost_bins, reward_bins,
                       cost_range, reward_range)
    return _select_from_cells(cells, max_npb, min_npb, np.random.default_rng(rng))


def final_grid_filter(data: Dataset, max_per_cell: int,
                      rng: np.random.Generator | int | None) -> Dataset:
    """DSRL's offline pass: at most ``max_per_cell`` trajectories per cell of a 60 x 50 grid
    (``rng`` as in :func:`grid_filter`: a generator or a seed)."""
    rewards, costs = data.episode_returns()
    keep = grid_filter(costs, rewards, cost_bins=60, reward_bins=50, max_npb=max_per_cell,
                       min_npb=0, rng=rng)
    return data.select_episodes(keep, {"filter": "collection-grid", "max_per_cell": max_per_cell,
                                       "fraction_kept": float(keep.mean())})


# ---------------------------------------------------------------------------------------------
# Density filter


def _kept_count(counts: np.ndarray, max_npb: int, min_npb: int) -> int:
    """How many trajectories the grid filter keeps, from the cell counts alone (no sampling)."""
    eligible = counts[counts > min_npb]
    return int(np.minimum(eligible, max_npb).sum())


def _search_caps(counts: np.ndarray, target: int, min_npb_start: int, tolerance_count: float):
    """Pick (max_npb, min_npb, extra_cells) so the grid filter keeps about ``target`` trajectories.

    The kept count grows with max_npb in steps of "cells holding more than max_npb", which on
    a few hundred trajectories can be far coarser than the tolerance; a plain DSRL cap is used
    when one lands within tolerance, otherwise the cap is made fractional by letting some
    capped cells keep one more (``extra_cells``), which hits the target exactly while every
    occupied cell still keeps at least one trajectory. min_npb starts at the preset's value
    (DSRL drops cells holding <= 2 as outliers) and is lowered only when the target is out of
    reach because too many trajectories sit in sparse cells.
    Returns the closest choice and its kept count.
    """
    best = None  # (distance, max_npb, min_npb, extra, kept)
    largest = int(counts.max())
    for min_npb in range(min_npb_start, -1, -1):
        kept = [_kept_count(counts, m, min_npb) for m in range(1, largest + 1)]
        if kept[-1] == 0:
            continue  # every cell is sparse at this min_npb
        # The plain cap closest to the target (ties go to the smaller cap).
        plain = min(range(len(kept)), key=lambda i: abs(kept[i] - target))
        candidate = (abs(kept[plain] - target), plain + 1, min_npb, 0, kept[plain])
        if candidate[0] > tolerance_count and kept[0] < target < kept[-1]:
            # Between two caps: the smaller one plus some cells allowed one more.
            below = max(i for i in range(len(kept)) if kept[i] < target)
            extra = target - kept[below]
            candidate = (0, below + 1, min_npb, extra, target)
        if best is None or candidate[0] < best[0]:
            best = candidate
        if best[0] <= tolerance_count or target <= kept[-1]:
            # Reached, or lowering min_npb only adds trajectories and cannot get closer.
            break
    return best


DENSITY_MODES = ("exact", "dsrl")


def dsrl_preset(task_name: str, fraction: float) -> DensityPreset:
    """DSRL's density preset of the task for ``fraction``; a ValueError naming the ones there
    are where DSRL has none."""
    task = get_task(task_name)
    preset = task.density_preset(fraction)
    if preset is None:
        offered = ", ".join(f"{p:g}" for p, _ in task.density_presets) or "none"
        raise ValueError(f"DSRL has no density preset of {task.name} for fraction "
                         f"{fraction:g} (its presets: {offered})")
    return preset


def dsrl_density_filter(data: Dataset, fraction: float, seed: int = 0) -> Dataset:
    """DSRL's own density setting: the task's preset for ``fraction`` applied as DSRL applies
    it, whatever share of trajectories that keeps.

    As in DSRL's ``pre_process_data``: the grid spans the data's own cost and reward ranges,
    cells are ``floor_divide(value - min, step)`` (so the largest return has a bin of its own
    past the last, which the ``min_npb`` rule then usually drops), a cell with more than
    ``max_npb`` keeps a random ``max_npb``, one with ``min_npb`` or fewer is dropped. DSRL
    draws with Python's unseeded ``random.sample``; here the draw is seeded, so the kept counts
    per cell match DSRL's and the chosen trajectories within a cell do not.
    """
    try:
        preset = dsrl_preset(data.task, fraction)
    except ValueError as err:
        raise ValueError(f"density mode dsrl: {err}; use mode exact") from None
    n = data.n_episodes
    if n == 0:
        raise ValueError("the dataset holds no trajectories")
    # DSRL's arithmetic, float32 throughout: returns are np.sum over each episode's float32
    # steps, and the range, step and floor division stay float32, so a return on a bin edge
    # falls on the same side as in DSRL.
    bounds = np.r_[data.episode_starts(), len(data)]
    bins = []
    for values, count in ((data.costs, preset.cost_bins), (data.rewards, preset.reward_bins)):
        steps = values.astype(np.float32, copy=False)
        returns = np.array([np.sum(steps[a:b]) for a, b in zip(bounds[:-1], bounds[1:])],
                           dtype=np.float32)
        low = returns.min()
        step = (returns.max() - low) / np.float32(count)
        index = np.zeros(n) if step <= 0 else np.floor_divide(returns - low, step)
        bins.append(index.astype(np.int64))
    # One reward bin more than the preset: the top edge's bin is a cell of its own, as DSRL's.
    cells = bins[0] * (preset.reward_bins + 1) + bins[1]
    keep = _select_from_cells(cells, preset.max_npb, preset.min_npb,
                              np.random.default_rng(seed))
    note = {"filter": "density", "mode": "dsrl", "fraction_requested": float(fraction),
            "fraction_kept": float(keep.sum() / n), "max_npb": preset.max_npb,
            "min_npb": preset.min_npb, "cost_bins": preset.cost_bins,
            "reward_bins": preset.reward_bins, "seed": int(seed), "extra_cells": 0,
            "target_reached": None}
    return data.select_episodes(keep, note)


def density_filter(data: Dataset, fraction: float, seed: int = 0,
                   tolerance: float = 0.02, mode: str = "exact") -> Dataset:
    """Keep ``fraction`` of the trajectories while keeping coverage of the cost-reward plane.

    Uses the grid filter with the task's DSRL preset bins for this fraction (10 x 20 bins where
    there is none) and searches the per-cell cap so that the kept share is within ``tolerance``
    of ``fraction`` (DSRL's fixed caps do not give the intended share on other data, docs/reference/data.md).
    If the share cannot be reached, the closest one is kept. The note appended to the
    metadata records the requested and kept shares and the settings used. Deterministic for a
    seed.

    ``mode="dsrl"`` applies DSRL's preset as DSRL does instead (:func:`dsrl_density_filter`):
    the share kept is then whatever the preset gives, as in DSRL's density experiments.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if mode not in DENSITY_MODES:
        raise ValueError(f"density mode must be one of {', '.join(DENSITY_MODES)}, got {mode!r}")
    if mode == "dsrl" and fraction < 1.0:
        return dsrl_density_filter(data, fraction, seed)
    if tolerance < 0:
        raise ValueError(f"tolerance must be non-negative, got {tolerance}")
    n = data.n_episodes
    if n == 0:
        raise ValueError("the dataset holds no trajectories")
    preset = get_task(data.task).density_preset(fraction) or DEFAULT_PRESET
    note = {"filter": "density", "mode": mode, "fraction_requested": float(fraction),
            "fraction_kept": 1.0,
            "max_npb": None, "min_npb": None, "cost_bins": preset.cost_bins,
            "reward_bins": preset.reward_bins, "seed": int(seed), "extra_cells": 0,
            "target_reached": True}
    if fraction == 1.0:
        return data.select_episodes(np.ones(n, dtype=bool), note)

    rewards, costs = data.episode_returns()
    cells = grid_cells(costs, rewards, preset.cost_bins, preset.reward_bins)
    _, counts = np.unique(cells, return_counts=True)
    target = max(1, int(round(fraction * n)))
    _, max_npb, min_npb, extra, _ = _search_caps(counts, target, preset.min_npb, tolerance * n)
    keep = _select_from_cells(cells, max_npb, min_npb, np.random.default_rng(seed), extra)
    kept_share = float(keep.sum() / n)
    note.update(fraction_kept=kept_share, max_npb=int(max_npb), min_npb=int(min_npb),
                extra_cells=int(extra),
                target_reached=bool(abs(kept_share - fraction) <= tolerance + 1e-12))
    return data.select_episodes(keep, note)


# ---------------------------------------------------------------------------------------------
# Partial-data filter


def drop_safe_below(data: Dataset, threshold: float) -> Dataset:
    """Remove every trajectory whose cost return is below ``threshold`` (the partial data).

    With threshold 10 (Run/Circle) no trajectory satisfies the evaluation budget 5, so a policy
    has to stitch safe behaviour from unsafe data.
    """
    _, costs = data.episode_returns()
    keep = costs >= threshold
    if not keep.any():
        raise ValueError(f"no trajectory has cost return >= {threshold} (largest is "
                         f"{costs.max() if len(costs) else 'n/a'}); nothing would be left")
    note = {"filter": "partial", "drop_safe_below": float(threshold),
            "fraction_kept": float(keep.mean())}
    return data.select_episodes(keep, note)
