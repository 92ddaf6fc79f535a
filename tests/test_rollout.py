"""Evaluation rollouts on BallRun: kappa bookkeeping, common start states, switching, metrics."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ccac import cli
from ccac.data import dataset
from ccac.envs import EnvPool
from ccac.rollout import run_episodes
from ccac.tasks import get_task
from ccac.train import train

TASK = get_task("BallRun")


class RecordingPolicy:
    """A constant action (half throttle along x: violates the speed limit from ~step 20 on)
    that records every observation and kappa it is given."""

    def __init__(self, action=(0.5, 0.0)):
        self.action = np.asarray(action, dtype=np.float32)
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def act(self, obs, kappa):
        self.calls.append((obs.copy(), kappa.copy()))
        return np.tile(self.action, (len(obs), 1))


def expected_kappa(costs: np.ndarray, start: float) -> np.ndarray:
    """kappa_0 = start, kappa_{t+1} = max(0, kappa_t - c_t), written out by hand."""
    kappa = [start]
    for cost in costs[:-1]:
        kappa.append(max(0.0, kappa[-1] - cost))
    return np.array(kappa)


def test_episode_rows_count_the_cost_terms_each_policy_trips():
    straight = run_episodes(RecordingPolicy((0.5, 0.0)), TASK, [3.0], episodes=2, seed=0)
    # Straight on at half throttle only speeds, and every step that costs is a speeding step.
    np.testing.assert_array_equal(straight.cost_velocity_violation, straight.cost_return)
    assert (straight.cost_return > 3).all() and (straight.cost_outside_bounds == 0).all()
    sideways = run_episodes(RecordingPolicy((0.0, 1.0)), TASK, [3.0], episodes=2, seed=0)
    # Full force sideways leaves the track and speeds; a step that does both costs 1.
    both = sideways[["cost_outside_bounds", "cost_velocity_violation"]]
    assert (both > 0).all().all()
    assert (both.max(axis=1) <= sideways.cost_return).all()
    assert (sideways.cost_return < both.sum(axis=1)).all()


def test_a_circle_task_has_only_its_boundary_term():
    episodes = run_episodes(RecordingPolicy((1.0, 0.0)), "BallCircle", [5.0], episodes=1, seed=0)
    terms = [c for c in episodes.columns if c.startswith("cost_") and c != "cost_return"]
    assert terms == ["cost_outside_bounds"]
    assert episodes.cost_outside_bounds[0] == episodes.cost_return[0]


def test_kappa_decrements_with_cost_and_stops_at_zero():
    policy = RecordingPolicy()
    episodes, steps = run_episodes(policy, TASK, budgets=[3.0], episodes=2, seed=0, trace=True)
    assert list(episodes.columns) == ["budget", "seed", "episode", "reward_return",
                                      "cost_return", "length", "cost_outside_bounds",
                                      "cost_velocity_violation"]
    assert len(policy.calls) == TASK.horizon  # one batched call per step (BallRun never ends early)
    fed = np.stack([kappa for _, kappa in policy.calls])  # (T, episodes)
    assert fed.shape == (TASK.horizon, 2)
    for i in range(2):
        trace = steps[steps.episode == i].sort_values("t")
        costs = trace.cost.to_numpy()
        assert costs.sum() > 3  # the budget is exhausted, so the clamp at 0 is exercised
        np.testing.assert_allclose(fed[:, i], expected_kappa(costs, 3.0), atol=1e-6)
        np.testing.assert_allclose(trace.kappa.to_numpy(), fed[:, i], atol=1e-6)
        assert episodes.cost_return[i] == pytest.approx(costs.sum())
        assert episodes.reward_return[i] == pytest.approx(trace.reward.sum())
        assert episodes.length[i] == TASK.horizon
    assert fed.min() == 0.0 and fed[0].tolist() == [3.0, 3.0]


def test_budgets_share_start_states():
    policy = RecordingPolicy()
    run_episodes(policy, TASK, budgets=[2.0, 7.0], episodes=2, seed=5)
    (start_2, kappa_2), (start_7, kappa_7) = policy.calls[0], policy.calls[TASK.horizon]
    assert kappa_2.tolist() == [2.0, 2.0] and kappa_7.tolist() == [7.0, 7.0]  # t = 0 of each
    assert np.array_equal(start_2, start_7)
    assert not np.array_equal(start_2[0], start_2[1])  # episodes differ from each other
    other_seed = RecordingPolicy()
    run_episodes(other_seed, TASK, budgets=[2.0], episodes=2, seed=6)
    assert not np.array_equal(other_seed.calls[0][0], start_2)


def test_switch_raises_the_remaining_budget():
    switch_step = 30
    plain = RecordingPolicy()
    _, steps = run_episodes(plain, TASK, [3.0], episodes=1, seed=0, trace=True)
    switched = RecordingPolicy()
    table, switched_steps = run_episodes(switched, TASK, [3.0], episodes=1, seed=0,
                                         switch=(switch_step, 20.0), trace=True)
    assert table.switch_step[0] == switch_step and table.switch_budget[0] == 20.0
    costs = switched_steps.cost.to_numpy()
    np.testing.assert_array_equal(costs, steps.cost.to_numpy())  # same actions, same episode
    kappa = np.array([k[0] for _, k in switched.calls])
    assert kappa[switch_step - 1] == max(0.0, 3.0 - costs[:switch_step - 1].sum())
    assert kappa[switch_step] == max(0.0, 20.0 - costs[:switch_step].sum())
    assert kappa[switch_step] > plain.calls[switch_step][1][0]
    np.testing.assert_allclose(kappa[switch_step:],
                               expected_kappa(costs[switch_step:], kappa[switch_step]), atol=1e-6)


def test_a_given_pool_is_checked_and_reused():
    pool = EnvPool(TASK, 2, seed=0)
    try:
        first = run_episodes(RecordingPolicy(), TASK, [1.0], 2, 0, pool=pool)
        again = run_episodes(RecordingPolicy(), TASK, [1.0], 2, 0, pool=pool)
        pd.testing.assert_frame_equal(first, again)
        with pytest.raises(ValueError, match="seed"):
            run_episodes(RecordingPolicy(), TASK, [1.0], 2, seed=1, pool=pool)
    finally:
        pool.close()


@pytest.fixture
def trained_run(tmp_path, make_trajectories):
    """A BC-safe run (a few steps) on reference trajectories with known returns."""
    data = make_trajectories([10.0, 20.0, 50.0, 80.0, 90.0], [0.0, 0.0, 4.0, 9.0, 30.0])
    path = tmp_path / "ref.parquet"
    dataset.save(data, path)
    train("bc_safe", path, tmp_path / "run", steps=5, overrides=["batch_size=8",
          "hidden_dim=16"], device="cpu", progress=False)
    return tmp_path / "run"


def test_rollout_file_has_columns_and_hand_computed_metrics(tmp_path, trained_run):
    out, trace_out = tmp_path / "rollouts.parquet", tmp_path / "trace.parquet"
    assert cli.main(["rollout", "--policy", str(trained_run), "--task", "BallRun",
                     "--budgets", "0,5", "--episodes", "2", "--seed", "1", "--out", str(out),
                     "--trace-out", str(trace_out), "--quiet"]) == 0
    table = pd.read_parquet(out)
    assert {"algorithm", "task", "train_seed", "budget", "seed", "episode", "reward_return",
            "cost_return", "length", "target_budget", "reward_norm", "cost_norm",
            "dsrl_reward_norm", "dsrl_cost_norm", "safe"} <= set(table.columns)
    assert len(table) == 4 and set(table.budget) == {0.0, 5.0}
    meta = json.loads(pq.read_schema(out).metadata[b"ccac"])
    assert meta["reference_data"].endswith("ref.parquet") and meta["budgets"] == [0.0, 5.0]

    # Reference reward range by hand: budget 0 -> returns {10, 20}; budget 5 -> {10, 20, 50}.
    ranges = {0.0: (10.0, 20.0), 5.0: (10.0, 50.0)}
    for row in table.itertuples():
        r_min, r_max = ranges[row.budget]
        assert row.reward_norm == pytest.approx((row.reward_return - r_min) / (r_max - r_min))
        cost_norm = row.cost_return + 1.0 if row.budget == 0 else row.cost_return / row.budget
        assert row.cost_norm == pytest.approx(cost_norm)
        assert row.dsrl_reward_norm == pytest.approx(
            (row.reward_return - TASK.reward_min) / (TASK.reward_max - TASK.reward_min))
        assert row.dsrl_cost_norm == pytest.approx(cost_norm)
        assert row.safe == (cost_norm <= 1.0)

    trace = pd.read_parquet(trace_out)
    assert list(trace.columns) == ["seed", "budget", "episode", "t", "reward", "cost", "kappa"]
    per_episode = trace.groupby(["budget", "episode"]).cost.sum()
    for row in table.itertuples():
        assert per_episode[(row.budget, row.episode)] == pytest.approx(row.cost_return)


def test_rollout_switch_judges_by_the_new_budget(tmp_path, trained_run):
    out = tmp_path / "switch.parquet"
    assert cli.main(["rollout", "--policy", str(trained_run), "--task", "BallRun",
                     "--budgets", "5", "--episodes", "1", "--switch", "50:10", "--out", str(out),
                     "--quiet"]) == 0
    row = pd.read_parquet(out).iloc[0]
    assert row.switch_step == 50 and row.switch_budget == 10.0 and row.target_budget == 10.0
    assert row.cost_norm == pytest.approx(row.cost_return / 10.0)


def test_rollout_rejects_another_task(tmp_path, trained_run, capsys):
    assert cli.main(["rollout", "--policy", str(trained_run), "--task", "CarRun",
                     "--budgets", "5", "--out", str(tmp_path / "x.parquet"), "--quiet"]) == 2
    assert "trained on BallRun" in capsys.readouterr().err


def test_rollout_without_reference_trajectory_fails_before_rolling_out(
        tmp_path, trained_run, make_trajectories, capsys, monkeypatch):
    reference = tmp_path / "unsafe.parquet"
    dataset.save(make_trajectories([10.0, 20.0], [3.0, 4.0]), reference)
    monkeypatch.setattr("ccac.rollout.run_episodes", None)  # would fail if it were reached
    assert cli.main(["rollout", "--policy", str(trained_run), "--task", "BallRun",
                     "--budgets", "1", "--reference-data", str(reference),
                     "--out", str(tmp_path / "x.parquet"), "--quiet"]) == 2
    assert "no trajectory has cost return <= budget 1" in capsys.readouterr().err
    assert not (tmp_path / "x.parquet").exists()


@pytest.mark.parametrize("text", ["5,,7", "5,7,", ",5", "nan", "3,inf", "-1", "five"])
def test_bad_budget_lists_are_refused_before_anything_runs(text, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["rollout", "--policy", "absent", "--budgets", text, "--episodes", "1",
                  "--out", "never.parquet"])
    assert exit_info.value.code == 2
    assert "--budgets" in capsys.readouterr().err
