import numpy as np
import pytest

from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.collect import (CollectConfig, TrajectoryBuffer, collect, cost_limit_at, gae,
                               thin_on_grid)
from ccac.tasks import collection_steps, get_task


def test_gae_bootstraps_through_timeouts_but_not_terminals():
    rewards = np.array([[1.0], [1.0]])
    values = np.zeros((2, 1))
    next_values = np.array([[0.0], [5.0]])
    dones = np.array([[False], [True]])
    # Timeout at t=1: delta_1 = 1 + 0.9 * 5 = 5.5; A_0 = 1 + 0.9 * 0.5 * 5.5 = 3.475.
    adv, returns = gae(rewards, values, next_values, dones, np.array([[False], [True]]), 0.9, 0.5)
    np.testing.assert_allclose(adv[:, 0], [3.475, 5.5])
    np.testing.assert_allclose(returns, adv)
    # Terminal at t=1: no bootstrap, A_1 = 1, A_0 = 1 + 0.45 * 1.
    adv, _ = gae(rewards, values, next_values, dones, np.array([[False], [False]]), 0.9, 0.5)
    np.testing.assert_allclose(adv[:, 0], [1.45, 1.0])


def test_gae_does_not_leak_across_episode_boundaries():
    rewards = np.array([[0.0], [10.0]])
    dones = np.array([[True], [True]])
    adv, _ = gae(rewards, np.zeros((2, 1)), np.zeros((2, 1)), dones, np.zeros((2, 1), bool), 0.99, 0.95)
    np.testing.assert_allclose(adv[:, 0], [0.0, 10.0])


def test_cost_limit_schedule_is_linear_between_the_schedule_points():
    config = CollectConfig(schedule_start=0.1, schedule_end=0.9)
    assert cost_limit_at(0.0, 5, 100, config) == 5
    assert cost_limit_at(0.1, 5, 100, config) == 5
    assert cost_limit_at(0.5, 5, 100, config) == pytest.approx(52.5)
    assert cost_limit_at(0.95, 5, 100, config) == 100
    assert cost_limit_at(0.5, 100, 5, config) == pytest.approx(52.5)  # DroneRun goes down


def test_thin_on_grid_keeps_one_episode_from_every_occupied_cell():
    rng = np.random.default_rng(0)
    # capacity 4 -> a 2 x 2 grid. 20 episodes crowd the low-low cell, one sits in each other cell.
    rewards = np.r_[np.zeros(20), [10.0, 0.0, 10.0]]
    costs = np.r_[np.zeros(20), [0.0, 10.0, 10.0]]
    keep = thin_on_grid(rewards, costs, 4, rng)
    assert len(keep) == 4
    assert {20, 21, 22} <= set(keep.tolist())  # the three sparse cells survive
    assert sum(k < 20 for k in keep) == 1


def test_thin_on_grid_fills_capacity_from_random_cells():
    rng = np.random.default_rng(1)
    rewards = np.r_[np.zeros(10), np.full(10, 5.0)]
    costs = np.zeros(20)
    keep = thin_on_grid(rewards, costs, 9, rng)  # 3 x 3 grid, two occupied cells
    assert len(keep) == 9 and len(set(keep.tolist())) == 9
    assert (keep < 10).any() and (keep >= 10).any()


def test_trajectory_buffer_thins_when_half_again_over_capacity():
    buffer = TrajectoryBuffer(capacity=4, rng=np.random.default_rng(0))
    for i in range(7):
        buffer.add({"rewards": np.array([float(i)]), "costs": np.array([float(i % 3)])})
    assert len(buffer.episodes) == 4  # the 7th episode (> 1.5 * 4) triggered a thinning
    assert buffer.seen == 7


def test_a_grid_collects_its_own_length_else_its_default_else_dsrls():
    listed = {"steps": {"BallRun": 1000}, "default_steps": 500}
    assert collection_steps(listed, "BallRun") == 1000
    assert collection_steps(listed, "AntCircle") == 500
    # No length of the grid's own: as long as DSRL's TRPO-Lagrangian learner ran on the task
    # (epochs x 10000 steps of its collection script).
    assert collection_steps({"steps": {}}, "BallRun") == 1000 * 10000
    assert collection_steps({}, "AntRun") == 2600 * 10000
    assert collection_steps({}, "AntCircle") == 5400 * 10000
    assert collection_steps({}, "HopperVelocity") == 3000 * 10000


def test_overrides_are_typed_and_checked():
    config = apply_overrides(CollectConfig(), ["n_envs=3", "actor_lr=1e-3", "cost_limit_end=50"])
    assert config.n_envs == 3 and config.actor_lr == 1e-3 and config.cost_limit_end == 50.0
    with pytest.raises(ValueError, match="unknown setting 'n_env'"):
        apply_overrides(CollectConfig(), ["n_env=3"])
    with pytest.raises(ValueError, match="'n_envs'"):
        apply_overrides(CollectConfig(), ["n_envs=three"])
    for text in ("nan", "inf", "-Infinity"):
        with pytest.raises(ValueError, match=f"setting 'actor_lr': '{text}' is not a finite"):
            apply_overrides(CollectConfig(), [f"actor_lr={text}"])
    # An optional float takes null, and a finite value.
    assert apply_overrides(CollectConfig(), ["cost_limit_end=none"]).cost_limit_end is None


TINY = CollectConfig(n_envs=2, steps_per_epoch=400, minibatch_size=200, update_epochs=2,
                     buffer_capacity=8)


@pytest.mark.slow
def test_collect_writes_a_valid_reproducible_dataset(tmp_path, capsys):
    task = get_task("BallRun")
    first = collect(task, steps=1200, seed=3, out=tmp_path / "a.parquet", config=TINY, progress=False)
    # A quiet collection (the workflow's, into its log) still reports how far it has got.
    progress = [line for line in capsys.readouterr().out.splitlines()
                if line.startswith("collect BallRun: ")]
    assert progress and progress[-1].startswith("collect BallRun: 1200/1200 steps (100%)")
    again = collect(task, steps=1200, seed=3, out=tmp_path / "b.parquet", config=TINY, progress=False)
    loaded = dataset.load(tmp_path / "a.parquet")
    assert loaded.n_episodes == 12  # 1200 steps of 100-step episodes, below 1.5 x capacity
    assert loaded.metadata["source"]["kind"] == "collect"
    assert loaded.metadata["source"]["seed"] == 3
    np.testing.assert_array_equal(loaded.kappa[loaded.step == 0], first.episode_returns()[1])
    for name in ("observations", "actions", "rewards", "costs"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert np.abs(loaded.actions).max() <= 1.0
    assert (tmp_path / "a.collect_log.csv").exists()
    assert "asked for" not in capsys.readouterr().out  # 1200 is three whole epochs of 400


def test_steps_rounded_up_to_whole_epochs_are_said(tmp_path, capsys):
    collect(get_task("BallRun"), steps=500, seed=0, out=tmp_path / "a.parquet", config=TINY,
            progress=False)
    assert ("collect BallRun: 500 steps asked for, 800 collected (whole epochs of 400 steps: "
            "2 envs x 200" in capsys.readouterr().out)


def test_collected_observations_are_the_states_the_actions_were_taken_in(tmp_path):
    # Within an episode each step starts where the last one ended, and the ball moves, so the
    # observations change from step to step (a regression: they were once all the episode's
    # last state, which hid the state from every method trained on the data).
    data = collect(get_task("BallRun"), steps=600, seed=1, out=tmp_path / "d.parquet",
                   config=TINY, progress=False)
    continuing = ~data.dones[:-1].astype(bool)
    np.testing.assert_array_equal(data.observations[1:][continuing],
                                  data.next_observations[:-1][continuing])
    assert np.abs(np.diff(data.observations, axis=0)[continuing]).max() > 0.01
