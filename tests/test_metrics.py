"""Normalised reward and cost, the paper's and DSRL's (docs/reference/metrics.md), on hand-computed numbers."""

from __future__ import annotations

import numpy as np
import pytest

from ccac.data.filters import drop_safe_below
from ccac.metrics import dsrl_normalise, is_safe, paper_normalise, paper_reference
from ccac.tasks import get_task

REWARDS = [100.0, 200.0, 300.0, 400.0]
COSTS = [0.0, 4.0, 5.0, 20.0]


def test_paper_reference_uses_trajectories_within_budget():
    # Cost returns 0, 4, 5 satisfy budget 5 (<= is inclusive); 20 does not.
    assert paper_reference(REWARDS, COSTS, 5) == (100.0, 300.0)
    assert paper_reference(REWARDS, COSTS, 4) == (100.0, 200.0)
    assert paper_reference(REWARDS, COSTS, 0) == (100.0, 100.0)


def test_paper_normalise_by_hand():
    r_norm, c_norm = paper_normalise(250.0, 2.5, 5.0, 100.0, 300.0)
    assert r_norm == pytest.approx(0.75)
    assert c_norm == pytest.approx(0.5)


def test_paper_normalise_is_vectorised():
    r_norm, c_norm = paper_normalise(np.array([100.0, 300.0, 400.0]), np.array([0.0, 5.0, 10.0]),
                                     5.0, 100.0, 300.0)
    np.testing.assert_allclose(r_norm, [0.0, 1.0, 1.5])
    np.testing.assert_allclose(c_norm, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(is_safe(c_norm), [True, True, False])


def test_paper_normalise_budget_zero_shifts_by_one():
    # (C + 1) / (0 + 1): a cost-free episode scores exactly 1 (safe), any cost is unsafe.
    _, c_norm = paper_normalise([0.0, 0.0, 0.0], [0.0, 1.0, 3.0], 0.0, 0.0, 1.0)
    np.testing.assert_allclose(c_norm, [1.0, 2.0, 4.0])
    np.testing.assert_array_equal(is_safe(c_norm), [True, False, False])


def test_per_episode_budgets_broadcast():
    _, c_norm = paper_normalise([0.0, 0.0, 0.0], [2.0, 2.0, 0.0], np.array([4.0, 1.0, 0.0]),
                                0.0, 1.0)
    np.testing.assert_allclose(c_norm, [0.5, 2.0, 1.0])


def test_paper_normalise_rejects_an_empty_reference_range():
    with pytest.raises(ValueError, match="reference reward range"):
        paper_normalise(1.0, 0.0, 5.0, 100.0, 100.0)


def test_negative_budget_is_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        paper_normalise(1.0, 0.0, -1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="non-negative"):
        paper_reference(REWARDS, COSTS, -1.0)


def test_partial_data_reference_comes_from_the_unfiltered_set(make_trajectories):
    full = make_trajectories(REWARDS, COSTS)
    partial = drop_safe_below(full, 10)  # only the cost-20 trajectory is left
    with pytest.raises(ValueError, match="unfiltered"):
        paper_reference(*partial.episode_returns(), budget=5)
    r_min, r_max = paper_reference(*full.episode_returns(), budget=5)
    assert (r_min, r_max) == (100.0, 300.0)
    # A policy trained on the partial data is scored against the full set's safe range.
    r_norm, c_norm = paper_normalise(200.0, 7.5, 5, r_min, r_max)
    assert (r_norm, c_norm) == (pytest.approx(0.5), pytest.approx(1.5))
    assert not is_safe(c_norm)


def test_paper_reference_error_when_no_trajectory_qualifies():
    with pytest.raises(ValueError, match="no trajectory has cost return <= budget 5"):
        paper_reference([1.0, 2.0], [10.0, 12.0], 5)
    with pytest.raises(ValueError, match="no trajectory"):
        paper_reference([], [], 5)


def test_dsrl_normalise_by_hand():
    task = get_task("BallRun")  # Rmin 26.34, Rmax 1327.45
    midpoint = 26.34 + 0.5 * (1327.45 - 26.34)
    r_norm, c_norm = dsrl_normalise([26.34, midpoint, 1327.45], [0.0, 5.0, 10.0], 5.0, task)
    np.testing.assert_allclose(r_norm, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(c_norm, [0.0, 1.0, 2.0])
    # The task may be given by name.
    r_name, _ = dsrl_normalise(midpoint, 0.0, 5.0, "BallRun")
    assert r_name == pytest.approx(0.5)


def test_dsrl_normalise_budget_zero():
    _, c_norm = dsrl_normalise([0.0, 0.0], [0.0, 2.0], 0.0, "CarRun")
    np.testing.assert_allclose(c_norm, [1.0, 3.0])


def test_is_safe_boundary():
    np.testing.assert_array_equal(is_safe([0.0, 1.0, 1.0001]), [True, True, False])
    assert bool(is_safe(0.99))
