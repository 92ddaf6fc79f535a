"""Grid, density and partial-data filters (docs/reference/data.md) on hand-built trajectory sets."""

from __future__ import annotations

import numpy as np
import pytest

from ccac.data.filters import density_filter, drop_safe_below, grid_cells, grid_filter

# A 2 x 2 grid over cost 0..10 (step 5) and reward 0..100 (step 50):
#   cell (0, 0): 5 trajectories -> capped at max_npb = 3
#   cell (0, 1): 2 trajectories -> kept (more than min_npb = 1)
#   cell (1, 0): 1 trajectory   -> dropped (min_npb or fewer)
#   cell (1, 1): 3 trajectories -> kept whole (3 is not more than max_npb); it holds the
#                top corner (10, 100), which belongs to the last bin, and (5, 55) on an edge.
GRID_COSTS = np.array([0, 1, 2, 3, 4, 1, 4, 7, 10, 6, 5], dtype=float)
GRID_REWARDS = np.array([0, 10, 20, 30, 40, 60, 90, 10, 100, 60, 55], dtype=float)
CELL_00 = [0, 1, 2, 3, 4]
CELL_01 = [5, 6]
CELL_10 = [7]
CELL_11 = [8, 9, 10]


def test_grid_cells_by_hand():
    cells = grid_cells(GRID_COSTS, GRID_REWARDS, cost_bins=2, reward_bins=2)
    expected = np.empty(len(GRID_COSTS), dtype=int)
    expected[CELL_00], expected[CELL_01], expected[CELL_10], expected[CELL_11] = 0, 1, 2, 3
    np.testing.assert_array_equal(cells, expected)


def test_grid_filter_caps_and_drops_cells():
    keep = grid_filter(GRID_COSTS, GRID_REWARDS, 2, 2, max_npb=3, min_npb=1,
                       rng=np.random.default_rng(0))
    assert keep.dtype == bool and keep.shape == GRID_COSTS.shape
    assert keep[CELL_00].sum() == 3
    assert keep[CELL_01].all()
    assert not keep[CELL_10].any()
    assert keep[CELL_11].all()
    assert keep.sum() == 8


def test_grid_filter_min_npb_drops_cells_with_that_many():
    keep = grid_filter(GRID_COSTS, GRID_REWARDS, 2, 2, max_npb=10, min_npb=2, rng=0)
    # Cells holding 2 or fewer go: (0, 1) with 2 and (1, 0) with 1.
    np.testing.assert_array_equal(np.flatnonzero(keep), sorted(CELL_00 + CELL_11))


def test_grid_filter_is_deterministic_for_a_seed():
    masks = [grid_filter(GRID_COSTS, GRID_REWARDS, 2, 2, 1, 0, rng=np.random.default_rng(7))
             for _ in range(2)]
    np.testing.assert_array_equal(masks[0], masks[1])
    assert masks[0].sum() == 4  # one per occupied cell


def test_grid_filter_drops_trajectories_outside_the_reference_range():
    # Cost range (0, 8) clipped to the data is [0, 8]: the trajectory at cost 10 is outside.
    keep = grid_filter(GRID_COSTS, GRID_REWARDS, 2, 2, max_npb=100, min_npb=0, rng=0,
                       cost_range=(0, 8))
    np.testing.assert_array_equal(~keep, GRID_COSTS > 8)


def _cloud(n=400, seed=3):
    """A DSRL-like cloud: reward grows with cost, denser at low cost."""
    rng = np.random.default_rng(seed)
    costs = np.round(rng.gamma(2.0, 12.0, size=n))
    rewards = 200 + 8 * costs + rng.normal(0, 60, size=n)
    return rewards, costs


@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.75])
def test_density_filter_reaches_the_fraction(make_trajectories, fraction):
    rewards, costs = _cloud()
    data = make_trajectories(rewards, costs)
    filtered = density_filter(data, fraction, seed=0)
    kept = filtered.n_episodes / data.n_episodes
    assert abs(kept - fraction) <= 0.02
    note = filtered.metadata["filters"][-1]
    assert note["filter"] == "density"
    assert note["fraction_requested"] == fraction
    assert note["fraction_kept"] == pytest.approx(kept)
    assert note["target_reached"] is True
    assert note["seed"] == 0
    for key in ("max_npb", "min_npb", "cost_bins", "reward_bins"):
        assert isinstance(note[key], int)
    # BallRun has DSRL presets for 0.5 and 0.75 (10 x 15 bins); 0.25 falls back to 10 x 20.
    assert (note["cost_bins"], note["reward_bins"]) == ((10, 20) if fraction == 0.25 else (10, 15))
    # Coverage: every cell the filter did not drop as sparse still holds a trajectory. The
    # grid is the full set's, so kept trajectories are found by their (distinct) rewards.
    all_rewards, all_costs = data.episode_returns()
    cells = grid_cells(all_costs, all_rewards, note["cost_bins"], note["reward_bins"])
    kept_mask = np.isin(all_rewards, filtered.episode_returns()[0])
    assert kept_mask.sum() == filtered.n_episodes
    ids, counts = np.unique(cells, return_counts=True)
    assert set(ids[counts > note["min_npb"]]) <= set(cells[kept_mask])


def test_density_filter_is_deterministic_for_a_seed(make_trajectories):
    data = make_trajectories(*_cloud())
    first, second = (density_filter(data, 0.5, seed=11) for _ in range(2))
    np.testing.assert_array_equal(first.episode_returns()[0], second.episode_returns()[0])
    other = density_filter(data, 0.5, seed=12)
    assert not np.array_equal(first.episode_returns()[0], other.episode_returns()[0])


def test_density_filter_full_fraction_keeps_everything(make_trajectories):
    data = make_trajectories(*_cloud(n=50))
    filtered = density_filter(data, 1.0, seed=0)
    assert filtered.n_episodes == data.n_episodes
    assert filtered.metadata["filters"][-1]["fraction_kept"] == 1.0


def test_density_filter_records_the_closest_share_when_out_of_reach(make_trajectories):
    # Five trajectories, each alone in its cell: every cell keeps one, so 0.25 cannot be had.
    data = make_trajectories([0, 100, 200, 300, 400], [0, 20, 40, 60, 80])
    note = density_filter(data, 0.25, seed=0).metadata["filters"][-1]
    assert note["fraction_kept"] == 1.0
    assert note["target_reached"] is False
    assert note["min_npb"] == 0


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_density_filter_rejects_bad_fractions(make_trajectories, fraction):
    data = make_trajectories([1, 2], [0, 1])
    with pytest.raises(ValueError, match="fraction"):
        density_filter(data, fraction, seed=0)


def test_drop_safe_below(make_trajectories):
    data = make_trajectories([1, 2, 3, 4, 5, 6], [0, 5, 9.5, 10, 12, 30])
    filtered = drop_safe_below(data, 10)
    rewards, costs = filtered.episode_returns()
    np.testing.assert_array_equal(costs, [10, 12, 30])
    np.testing.assert_array_equal(rewards, [4, 5, 6])
    assert filtered.metadata["filters"] == [
        {"filter": "partial", "drop_safe_below": 10.0, "fraction_kept": 0.5}]


def test_drop_safe_below_then_density_records_both(make_trajectories):
    rewards, costs = _cloud()
    data = drop_safe_below(make_trajectories(rewards, costs), 10)
    filtered = density_filter(data, 0.5, seed=0)
    assert [note["filter"] for note in filtered.metadata["filters"]] == ["partial", "density"]
    assert filtered.episode_returns()[1].min() >= 10


def test_drop_safe_below_fails_when_nothing_is_left(make_trajectories):
    data = make_trajectories([1, 2], [0, 3])
    with pytest.raises(ValueError, match="nothing would be left"):
        drop_safe_below(data, 10)


def test_cli_refuses_a_fraction_the_grid_filter_cannot_reach(tmp_path, make_trajectories,
                                                              capsys):
    from ccac import cli
    from ccac.data import dataset

    source = tmp_path / "small.parquet"
    # Four cells of ten trajectories: the fewest the filter can keep is one per cell, 10%.
    rewards, costs = np.repeat([10.0, 50, 90, 130], 10), np.repeat([1.0, 5, 10, 15], 10)
    dataset.save(make_trajectories(rewards, costs), source)
    out = tmp_path / "tiny.parquet"
    code = cli.main(["dataset", "filter", str(source), str(out), "--fraction", "0.001"])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists() and list(tmp_path.iterdir()) == [source]
    assert "error:" in err and str(source) in err and "4 of 40 trajectories" in err
    assert cli.main(["dataset", "filter", str(source), str(out), "--fraction", "0.5"]) == 0
    assert dataset.load(out).metadata["filters"][-1]["target_reached"]
    # --closest keeps the closest share, says so, and records it.
    assert cli.main(["dataset", "filter", str(source), str(out), "--fraction", "0.001",
                     "--closest"]) == 0
    assert "kept the closest share, 4 of 40 trajectories" in capsys.readouterr().err
    note = dataset.load(out).metadata["filters"][-1]
    assert not note["target_reached"] and note["fraction_kept"] == 0.1


# DSRL's density mode: BallRun's preset for 0.5 is 10 cost bins x 15 reward bins, max_npb 7,
# min_npb 2, over the data's own ranges (cost 0..100: step 10; reward 0..150: step 10).
#   cell (0, 0): 11 trajectories            -> capped at 7
#   cell (5, 5): 3                          -> kept whole
#   cell (9, 9): 2                          -> dropped (min_npb or fewer)
#   cost 100, rewards 50..53: cell (10, 5)  -> a cell of its own past the last cost bin, kept
#   the top corner (100, 150): cell (10, 15) alone -> dropped
DSRL_COSTS = [0] + [1] * 10 + [55] * 3 + [95] * 2 + [100] * 4 + [100]
DSRL_REWARDS = [0] + [1] * 10 + [55] * 3 + [95] * 2 + [50, 51, 52, 53] + [150]


def test_dsrl_density_mode_by_hand(make_trajectories):
    data = make_trajectories(DSRL_REWARDS, DSRL_COSTS)
    filtered = density_filter(data, 0.5, seed=0, mode="dsrl")
    rewards, costs = filtered.episode_returns()
    assert filtered.n_episodes == 7 + 3 + 4
    assert np.sum(costs <= 1) == 7
    np.testing.assert_array_equal(np.sort(rewards[costs == 55]), [55, 55, 55])
    np.testing.assert_array_equal(np.sort(rewards[costs == 100]), [50, 51, 52, 53])
    assert not np.any(costs == 95)
    note = filtered.metadata["filters"][-1]
    assert note["mode"] == "dsrl" and note["fraction_kept"] == pytest.approx(14 / 21)
    assert (note["cost_bins"], note["reward_bins"], note["max_npb"], note["min_npb"]) == \
        (10, 15, 7, 2)
    # The exact mode on the same data keeps the share asked for instead, and says so.
    exact = density_filter(data, 0.5, seed=0)
    assert exact.metadata["filters"][-1]["mode"] == "exact"
    assert exact.n_episodes != filtered.n_episodes


def test_dsrl_density_mode_needs_a_preset(make_trajectories):
    data = make_trajectories(DSRL_REWARDS, DSRL_COSTS)
    with pytest.raises(ValueError, match=r"no density preset of BallRun for fraction 0.25 "
                                         r"\(its presets: 0.5, 0.75\)"):
        density_filter(data, 0.25, seed=0, mode="dsrl")
    with pytest.raises(ValueError, match="density mode must be one of exact, dsrl"):
        density_filter(data, 0.5, seed=0, mode="dsrll")


def test_cli_density_mode_reports_the_share_and_names_the_file(tmp_path, make_trajectories,
                                                               capsys):
    from ccac import cli
    from ccac.data import dataset

    source, out = tmp_path / "data.parquet", tmp_path / "half.parquet"
    dataset.save(make_trajectories(DSRL_REWARDS, DSRL_COSTS), source)
    assert cli.main(["dataset", "filter", str(source), str(out), "--fraction", "0.5",
                     "--density-mode", "dsrl"]) == 0
    assert "DSRL's preset for density 0.5 keeps 14 of 21 trajectories" in capsys.readouterr().out
    assert dataset.load(out).metadata["filters"][-1]["mode"] == "dsrl"
    out.unlink()
    assert cli.main(["dataset", "filter", str(source), str(out), "--fraction", "0.25",
                     "--density-mode", "dsrl"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {source}: density mode dsrl") and not out.exists()
