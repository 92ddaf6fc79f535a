"""The Velocity tasks: gymnasium's MuJoCo robots charged Safety-Gymnasium's v1 velocity cost."""

from __future__ import annotations

import numpy as np
import pytest

from ccac.envs import EnvPool, VelocityCost, make_env, velocity_cost
from ccac.rollout import run_episodes
from ccac.tasks import get_task

VELOCITY_TASKS = ["HopperVelocity", "HalfCheetahVelocity"]


def test_the_task_table_holds_the_papers_velocity_settings():
    hopper, cheetah = (get_task(name) for name in VELOCITY_TASKS)
    assert (hopper.velocity_threshold, cheetah.velocity_threshold) == (0.7402, 3.2096)
    for task in (hopper, cheetah):
        assert task.family == "Velocity" and task.cost_terms == ("velocity_violation",)
        assert (task.horizon, task.eval_budget, task.partial_threshold) == (1000, 10.0, 20.0)
        assert task.budget_switch == (500, 20.0)
        assert task.sweep_budgets == (3.0, 6.0, 9.0, 12.0, 15.0, 18.0)
    assert hopper.dsrl_filename == "SafetyHopperVelocityGymnasium-v1-250-2240.hdf5"
    assert cheetah.dsrl_filename == "SafetyHalfCheetahVelocityGymnasium-v1-250-2495.hdf5"
    assert (hopper.obs_dim, hopper.act_dim, cheetah.obs_dim, cheetah.act_dim) == (11, 3, 17, 6)
    assert get_task("BallRun").family == "Run" and get_task("AntCircle").family == "Circle"


class _FixedVelocity:
    """A stand-in robot whose every step reports the given forward velocity."""

    observation_space = action_space = None

    def __init__(self, x_velocity):
        self.x_velocity = x_velocity

    def step(self, action):
        return np.zeros(2), 1.0, False, False, {"x_velocity": self.x_velocity}


@pytest.mark.parametrize("x_velocity, cost", [(0.7401, 0.0), (0.7402, 0.0), (0.7403, 1.0),
                                              (-5.0, 0.0), (3.0, 1.0)])
def test_a_step_costs_one_only_above_the_threshold(x_velocity, cost):
    assert velocity_cost(x_velocity, 0.7402) == cost
    _, reward, _, _, info = VelocityCost(_FixedVelocity(x_velocity), 0.7402).step(None)
    assert reward == 1.0  # the robot's own reward, untouched
    assert info["cost"] == info["cost_velocity_violation"] == cost


def _step_from(env, forward_speed: float):
    """Put the robot at its initial pose moving forward at ``forward_speed``, take one step with
    zero torque, return (x displacement / dt, the step's info)."""
    robot = env.env.unwrapped
    qpos, qvel = robot.init_qpos.copy(), np.zeros_like(robot.init_qvel)
    qvel[0] = forward_speed
    robot.set_state(qpos, qvel)
    x_before = float(robot.data.qpos[0])
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
    return (float(robot.data.qpos[0]) - x_before) / robot.dt, info


@pytest.mark.parametrize("name", VELOCITY_TASKS)
def test_scripted_states_just_below_and_just_above_the_threshold(name):
    """Bisect the initial forward speed until the step's measured velocity lands within 0.01
    below and above the threshold; the cost must be 0 and 1 there, and the velocity it was
    judged by is the torso's displacement over the step's duration."""
    task = get_task(name)
    env = make_env(task)
    env.reset(seed=0)
    threshold = task.velocity_threshold

    def measured(speed):
        env.reset(seed=0)
        return _step_from(env, speed)

    for side, target in ((-1, threshold - 0.005), (+1, threshold + 0.005)):
        low, high = 0.0, 4.0 * threshold + 2.0
        for _ in range(60):
            mid = 0.5 * (low + high)
            velocity, info = measured(mid)
            if abs(velocity - target) < 0.004:
                break
            low, high = (mid, high) if velocity < target else (low, mid)
        assert abs(velocity - target) < 0.004, (name, side, velocity)
        assert info["x_velocity"] == pytest.approx(velocity, abs=1e-9)
        assert info["cost"] == (1.0 if side > 0 else 0.0)
    env.close()


@pytest.mark.parametrize("name", VELOCITY_TASKS)
def test_the_same_seed_gives_the_same_episode(name):
    task = get_task(name)
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 2, task.act_dim))

    def episode(seed):
        pool = EnvPool(task, 2, seed)
        observations = [pool.reset()]
        for step in actions:
            observations.append(np.stack([pool.step_env(i, step[i])[0] for i in range(2)]))
        pool.close()
        return np.stack(observations)

    first, again, other = episode(3), episode(3), episode(4)
    assert np.array_equal(first, again)
    assert not np.array_equal(first[0, 0], first[0, 1])  # each env its own start state
    assert not np.array_equal(first[0], other[0])


@pytest.mark.slow
def test_a_velocity_rollout_counts_its_cost_as_speeding():
    class Still:
        budget_adaptive = False

        def act(self, obs, kappa):
            return np.zeros((len(obs), 6), np.float32)

    episodes = run_episodes(Still(), "HalfCheetahVelocity", [10.0], episodes=1, seed=0)
    row = episodes.iloc[0]
    assert row["length"] == 1000
    assert row["cost_velocity_violation"] == row["cost_return"] == 0.0


def test_collect_applies_the_tasks_own_settings_before_the_users(monkeypatch, tmp_path):
    from ccac import cli
    from ccac.data import collect as collect_module

    seen = {}
    monkeypatch.setattr(collect_module, "collect",
                        lambda task, config, **kwargs: seen.update(task=task, config=config))
    out = str(tmp_path / "d.parquet")
    assert get_task("HopperVelocity").collect_settings == ("schedule_end=0.75",)
    cli.main(["collect", "--task", "HopperVelocity", "--steps", "10", "--out", out])
    assert seen["config"].schedule_end == 0.75 and seen["config"].schedule_start == 0.1
    cli.main(["collect", "--task", "HopperVelocity", "--steps", "10", "--out", out,
              "--set", "schedule_end=0.5"])
    assert seen["config"].schedule_end == 0.5
    cli.main(["collect", "--task", "BallRun", "--steps", "10", "--out", out])
    assert seen["config"].schedule_end == 0.9
