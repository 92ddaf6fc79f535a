"""Making and seeding environments.

Bullet-Safety-Gym ignores ``reset(seed=...)``: its tasks draw start states from the global numpy
and python ``random`` generators. :class:`EnvPool` therefore re-seeds those generators before
every reset with a seed derived from (pool seed, env index, episode index), so every episode is
reproducible no matter how many envs run side by side or in which order they finish. The MuJoCo
robots of the Velocity tasks draw from their own generator, so they also get that seed through
``reset(seed=...)``.
"""

from __future__ import annotations

import random
import sys
import warnings
from contextlib import contextmanager

import numpy as np

from ccac.tasks import Task


class _CStream:
    """A stand-in for a standard stream that carries the C name of its file descriptor."""

    def __init__(self, name: str, fd: int, python_stream):
        self.name, self.fd, self.python_stream = name, fd, python_stream

    def fileno(self) -> int:
        return self.fd

    def flush(self) -> None:
        self.python_stream.flush()


@contextmanager
def _c_named_streams():
    """Bullet-Safety-Gym silences pybullet by redirecting file descriptors and then flushing the
    C stream named after ``sys.stdout.name`` / ``sys.stderr.name``. Under captured streams
    (pytest) those names are no C symbols, so show it stand-ins that carry the C names."""
    saved = sys.stdout, sys.stderr
    sys.stdout = _CStream("<stdout>", 1, saved[0])
    sys.stderr = _CStream("<stderr>", 2, saved[1])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        sys.stdout, sys.stderr = saved


class VelocityCost:
    """Safety-Gymnasium's v1 velocity cost on a gymnasium MuJoCo robot: ``info["cost"]`` is 1
    for a step whose forward velocity (``info["x_velocity"]``, the torso's x displacement over
    the step's duration) exceeds ``threshold``, else 0; ``info["cost_velocity_violation"]``
    repeats it as the task's one cost term."""

    def __init__(self, env, threshold: float):
        self.env, self.threshold = env, float(threshold)
        self.observation_space, self.action_space = env.observation_space, env.action_space

    def reset(self, **kwargs):
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = velocity_cost(info["x_velocity"], self.threshold)
        info["cost"] = info["cost_velocity_violation"] = cost
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.env.close()


def velocity_cost(x_velocity: float, threshold: float) -> float:
    return float(x_velocity > threshold)


def make_env(task: Task):
    if task.family == "Velocity":
        import gymnasium as gym

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(task.mujoco_env_id, disable_env_checker=True,
                           max_episode_steps=task.horizon)
        return VelocityCost(env, task.velocity_threshold)
    with _c_named_streams():
        import bullet_safety_gym  # noqa: F401  (registers the Safety* env ids)
        import gymnasium as gym

        return gym.make(task.env_id, disable_env_checker=True)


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
        self.last_info: list[dict] = [{} for _ in range(n)]

    def __len__(self) -> int:
        return len(self.envs)

    def reset_env(self, i: int, episode_index: int | None = None) -> np.ndarray:
        """Reset env ``i`` to the start state of its next episode, or of ``episode_index``.

        Passing the same ``episode_index`` again replays that start state, which lets an
        evaluation give every condition (e.g. every budget) the same initial states.
        """
        if episode_index is None:
            episode_index = self.episodes_started[i]
        seed = episode_seed(self.seed, i, episode_index)
        seed_global_generators(seed)
        self.episodes_started[i] += 1
        # Bullet tasks read only the global generators seeded above; MuJoCo robots their own.
        obs, _ = (self.envs[i].reset(seed=seed) if self.task.family == "Velocity"
                  else self.envs[i].reset())
        return np.asarray(obs, dtype=np.float32)

    def reset(self) -> np.ndarray:
        return np.stack([self.reset_env(i) for i in range(len(self.envs))])

    def step_env(self, i: int, action: np.ndarray):
        """One env step; returns (obs, reward, cost, terminated, truncated) with float32 obs.
        The step's ``info`` (which of the task's ``cost_terms`` it tripped) is left in
        ``last_info[i]``, so only the callers that read it pay for it."""
        obs, reward, terminated, truncated, info = self.envs[i].step(action)
        self.last_info[i] = info
        return (np.asarray(obs, dtype=np.float32), float(reward), float(info.get("cost", 0.0)),
                bool(terminated), bool(truncated))

    def close(self) -> None:
        for env in self.envs:
            env.close()
