"""Shared test helpers. Each is a plainly named fixture so more can be added beside them."""

from __future__ import annotations

import numpy as np
import pytest

from ccac.data.dataset import Dataset
from ccac.data.dataset import save as save_dataset
from ccac.tasks import get_task


# Small sizes of every algorithm, so each trains in a moment; CCAC takes its OOD pairs from the
# batch so it needs no generator file. tests/test_characterisation.py's fixture was computed
# with these: changing one means writing that fixture again.
TINY_SETTINGS = {
    "bc_safe": ["hidden_dim=16"],
    "bcq_lag": ["hidden_dim=16", "vae_hidden_dim=16"],
    "bcq_lag_fixed": ["hidden_dim=16", "vae_hidden_dim=16"],
    "bear_lag": ["hidden_dim=16", "vae_hidden_dim=16", "samples=3", "mmd_samples=3"],
    "bear_lag_fixed": ["hidden_dim=16", "vae_hidden_dim=16", "samples=3", "mmd_samples=3"],
    "ccac": ["hidden_dim=16", "multiplier_hidden_dim=16", "ood_source=offline"],
    "ccac_variant": ["hidden_dim=16", "multiplier_hidden_dim=16", "ood_source=offline"],
    "ccac_tuned": ["hidden_dim=16", "multiplier_hidden_dim=16", "ood_source=offline",
                   "policy_ood=false"],
    "cdt": ["embed_dim=16", "heads=2", "layers=1", "context=3", "warmup_steps=2"],
    "coptidice": ["hidden_dim=16"],
    "coptidice_fixed": ["hidden_dim=16"],
    "cpq": ["hidden_dim=16", "vae_hidden_dim=16", "samples=3"],
    "cpq_fixed": ["hidden_dim=16", "vae_hidden_dim=16", "samples=3"],
    "cql_saute": ["hidden_dim=16", "cql_samples=2"],
    "fisor": ["hidden_dim=16", "blocks=1", "critic_batch=16", "samples=4"],
    "trebi": ["horizon=4", "width=16", "levels=2", "diffusion_steps=3", "plan_samples=2",
              "guide_steps=1", "value_every=2"],
    "voce": ["hidden_dim=16", "action_samples=4", "cql_samples=2", "mstep_iterations=2"],
}


def build_dataset(costs: list[list[float]], rewards: list[list[float]] | None = None,
                  task: str = "BallRun", terminated: list[bool] | None = None,
                  seed: int = 0) -> Dataset:
    """A tiny dataset of len(costs) episodes with the given per-step costs (and rewards).

    Every episode ends with a timeout unless ``terminated[i]`` is true, in which case it ends
    with a terminal flag (an early termination). Observations and actions are seeded random
    values of the task's dimensions, actions inside [-1, 1].
    """
    spec = get_task(task)
    if rewards is None:
        rewards = [[float(t + 1) for t in range(len(episode))] for episode in costs]
    if terminated is None:
        terminated = [False] * len(costs)
    assert [len(r) for r in rewards] == [len(c) for c in costs], "rewards and costs must align"
    n = sum(len(episode) for episode in costs)
    rng = np.random.default_rng(seed)
    observations = rng.normal(size=(n, spec.obs_dim))
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    last = np.cumsum([len(episode) for episode in costs]) - 1
    for index, early in zip(last, terminated):
        (terminals if early else timeouts)[index] = True
    return Dataset.from_transitions(
        observations=observations,
        next_observations=observations + 0.1,
        actions=rng.uniform(-1.0, 1.0, size=(n, spec.act_dim)),
        rewards=np.concatenate([np.asarray(r, dtype=float) for r in rewards]),
        costs=np.concatenate([np.asarray(c, dtype=float) for c in costs]),
        terminals=terminals,
        timeouts=timeouts,
        metadata={"task": spec.name, "obs_dim": spec.obs_dim, "act_dim": spec.act_dim},
    )


@pytest.fixture
def make_dataset():
    """The ``build_dataset`` factory: ``make_dataset([[0, 1], [1]], task="BallRun")``."""
    return build_dataset


def build_trajectory_set(reward_returns, cost_returns, task: str = "BallRun",
                         terminated=None) -> Dataset:
    """A dataset with one episode per (reward return, cost return) pair, returns exact.

    Filters and summaries only look at episode returns, so each episode carries its whole
    reward on the first step (no float32 rounding from spreading it) and its cost as unit
    costs on the first steps (a fractional remainder on the next one). Episodes are as long
    as the largest cost return needs, at least 2 steps.
    """
    rewards = np.asarray(reward_returns, dtype=float)
    costs = np.asarray(cost_returns, dtype=float)
    assert rewards.shape == costs.shape and rewards.ndim == 1
    length = max(2, int(np.ceil(costs.max())) if len(costs) else 2)
    step_costs, step_rewards = [], []
    for reward, cost in zip(rewards, costs):
        per_step = np.zeros(length)
        whole = int(np.floor(cost))
        per_step[:whole] = 1.0
        if cost > whole:
            per_step[whole] = cost - whole
        step_costs.append(list(per_step))
        step_rewards.append([reward] + [0.0] * (length - 1))
    return build_dataset(step_costs, step_rewards, task=task, terminated=terminated)


@pytest.fixture
def make_trajectories():
    """The ``build_trajectory_set`` factory: ``make_trajectories([10, 20], [0, 3])``."""
    return build_trajectory_set


@pytest.fixture
def data_file(tmp_path, make_dataset):
    """A saved dataset of six 20-step episodes with cost returns 0, 2, ..., 10 (budget 5 keeps
    three). Test modules that need other data define their own ``data_file``."""
    costs = [[1.0] * (2 * k) + [0.0] * (20 - 2 * k) for k in range(6)]
    path = tmp_path / "data.parquet"
    save_dataset(build_dataset(costs), path)
    return path


@pytest.fixture
def generator_file(tmp_path, data_file):
    """A tiny CCAC generator file (untrained) for the dataset of ``data_file``."""
    import torch
    from ccac_support import TINY_GENERATOR

    from ccac.algos.ccac.generator import Generator
    from ccac.algos.ccac.generator_file import save_generator
    from ccac.data import dataset

    path = tmp_path / "G.pt"
    torch.manual_seed(0)
    save_generator(Generator.for_dataset(dataset.load(data_file), TINY_GENERATOR), path,
                   data_path=data_file)
    return path
