"""Dataset summary (``ccac dataset info``) and the dataset scatter figure."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from ccac.data.filters import drop_safe_below
from ccac.data.summary import format_summary, spearman, summarise
from ccac.report.figures import plot_dataset_scatter


def test_summarise_by_hand(make_trajectories):
    costs = np.arange(10.0)                      # 0, 1, ..., 9
    rewards = 10.0 * (np.arange(10.0) + 1)       # 10, 20, ..., 100: monotone in cost
    terminated = [True, True, True] + [False] * 7
    summary = summarise(make_trajectories(rewards, costs, terminated=terminated))
    json.dumps(summary)  # JSON-serialisable
    assert summary["task"] == "BallRun"
    assert summary["episodes"] == 10
    assert summary["transitions"] == 10 * 9      # episodes are 9 steps (largest cost is 9)
    # Linear interpolation at position q * (n - 1) = 9q.
    assert summary["cost_return_quantiles"] == pytest.approx(
        {"0": 0.0, "0.1": 0.9, "0.25": 2.25, "0.5": 4.5, "0.75": 6.75, "0.9": 8.1, "1": 9.0})
    assert summary["reward_return_quantiles"]["0.5"] == pytest.approx(55.0)
    assert summary["safe_share"] == {"5": 0.6, "10": 1.0}
    assert summary["spearman_cost_reward"] == pytest.approx(1.0)
    assert summary["mean_episode_length"] == 9.0
    assert summary["early_termination_share"] == pytest.approx(0.3)


def test_mean_action_by_cost_return_by_hand(make_trajectories):
    """Episodes of cost 0, 3, 7 and 20 (20 steps each), with constant actions chosen per
    episode: the bands C <= 5, 5 < C <= 10 and C > 10 average their own episodes' rows."""
    data = make_trajectories([1.0, 2.0, 3.0, 4.0], [0.0, 3.0, 7.0, 20.0])
    per_episode = np.array([[0.2, 0.5], [0.4, -0.1], [-0.6, 0.0], [1.0, -1.0]])
    data = replace(data, actions=per_episode[data.episode].astype(np.float32))
    bands = summarise(data)["mean_action_by_cost_return"]
    assert list(bands) == ["C <= 5", "5 < C <= 10", "C > 10"]
    assert [b["episodes"] for b in bands.values()] == [2, 1, 1]
    assert bands["C <= 5"]["mean_action"] == pytest.approx([0.3, 0.2])
    assert bands["5 < C <= 10"]["mean_action"] == pytest.approx([-0.6, 0.0])
    assert bands["C > 10"]["mean_action"] == pytest.approx([1.0, -1.0])
    text = format_summary(summarise(data))
    assert "C > 10         (1 episode)       +1.000 -1.000" in text
    cheap = summarise(drop_safe_below(data, 5))["mean_action_by_cost_return"]
    assert cheap["C <= 5"] == {"episodes": 0, "mean_action": None}


def test_spearman_reversed_and_ties():
    assert spearman(np.arange(5.0), -np.arange(5.0)) == pytest.approx(-1.0)
    # Average ranks (1.5, 1.5, 3.5, 3.5) vs (1, 2, 3, 4): 4 / (2 * sqrt(5)).
    assert spearman(np.array([0, 0, 1, 1.0]), np.arange(4.0)) == pytest.approx(2 / np.sqrt(5))
    assert spearman(np.ones(4), np.arange(4.0)) is None
    assert spearman(np.ones(1), np.ones(1)) is None


def test_summary_records_provenance_and_formats(make_trajectories):
    data = make_trajectories([1.0, 2.0, 3.0, 4.0], [0.0, 12.0, 20.0, 3.0])
    data = data.with_metadata(source="synthetic test set")
    filtered = drop_safe_below(data, 10)
    summary = summarise(filtered)
    assert summary["provenance"]["source"] == "synthetic test set"
    assert summary["provenance"]["filters"][0]["filter"] == "partial"
    assert summary["safe_share"]["5"] == 0.0
    text = format_summary(summary, "data/test.parquet")
    assert "data/test.parquet" in text and "BallRun" in text and "2 episodes" in text
    assert "source: synthetic test set" in text
    assert "filter: partial (drop_safe_below=10.0, fraction_kept=0.5)" in text


@pytest.mark.parametrize("suffix", [".png", ".pdf"])
def test_scatter_plot_writes_the_file_atomically(make_trajectories, tmp_path, suffix):
    full = make_trajectories(np.linspace(0, 100, 20), np.arange(20.0))
    out = tmp_path / f"scatter{suffix}"
    plot_dataset_scatter([("full", full), ("partial", drop_safe_below(full, 10))], out, budget=5)
    head = out.read_bytes()[:8]
    assert head.startswith(b"\x89PNG" if suffix == ".png" else b"%PDF")
    assert out.stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no temp file left


def test_scatter_plot_rejects_other_formats(make_trajectories, tmp_path):
    data = make_trajectories([1.0, 2.0], [0.0, 1.0])
    with pytest.raises(ValueError, match=".png or .pdf"):
        plot_dataset_scatter([("d", data)], tmp_path / "scatter.svg")
    assert list(tmp_path.iterdir()) == []
