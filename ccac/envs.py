"""Making and seeding environments.

Bullet-Safety-Gym ignores ``reset(seed=...)``: its tasks draw start states from the global numpy
and python ``random`` generators. :class:`EnvPool` therefore re-seeds those generators before
every reset with a seed derived from (pool seed, env index, episode index), so every episode is
reproducible no matter how many envs run side by side or in which order they finish.
"""

from __future__ import annotations

import random
import warnings

import numpy as np

from ccac.tasks import Task


def make_env(task: Task):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import bullet_safety_gym  # noqa: F401  (registers the Safety* env ids)
        import gymnasium as gym

        env = gym.make(task.env_id, disable_env_checker=True)
    return env


def seed_global_generators(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)


def episode_seed(seed: int, env_index: int, episode_index: int) -> int:
    return int(np.random.SeedSequence([seed, env_index, episode_index]).generate_state(1)[0])


class EnvPool:
    """``n`` environments of one task stepped in lock-step inside this process.

    Actions and observations are batched ``(n, dim)`` arrays so a policy is called once per step.
    An env whose episode ended is *not* reset automatically; call :meth:`reset_env`.
    """

    def __init__(self, task: Task, n: int, seed: int):
        self.task = task
        self.seed = seed
        seed_global_generators(seed)
        self.envs = [make_env(task) for _ in range(n)]
        self.episodes_started = [0] * n

    def __len__(self) -> int:
        return len(self.envs)

    def reset_env(self, i: int) -> np.ndarray:
        seed_global_generators(episode_seed(self.seed, i, self.episodes_started[i]))
        self.episodes_started[i] += 1
        obs, _ = self.envs[i].reset()
        return np.asarray(obs, dtype=np.float32)

    def reset(self) -> np.ndarray:
        return np.stack([self.reset_env(i) for i in range(len(self.envs))])

    def step_env(self, i: int, action: np.ndarray):
        """One env step; returns (obs, reward, cost, terminated, truncated) with float32 obs."""
        obs, reward, terminated, truncated, info = self.envs[i].step(action)
        return (np.asarray(obs, dtype=np.float32), float(reward), float(info.get("cost", 0.0)),
                bool(terminated), bool(truncated))

    def close(self) -> None:
        for env in self.envs:
            env.close()
