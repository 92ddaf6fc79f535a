"""Uniform minibatches of transitions, drawn on the training device.

The whole dataset lives on the device as tensors and a batch is one ``randint`` plus an index
per field: at batch 512 this is far cheaper than a DataLoader, which would collate on the CPU and
copy every batch over. The generator is the sampler's own, so the batch sequence depends only on
the seed and can be saved and restored with a checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from ccac.data.dataset import Dataset, discounted_to_go


@dataclass(frozen=True)
class Batch:
    """A minibatch; vectors are ``(B, dim)``, scalars ``(B,)``, all float32.

    ``done`` is 1.0 where the episode ended (terminal OR timeout, docs/reference/ccac.md), ``first``
    where it began (its first transition: COptiDICE's initial-state term); ``kappa`` and
    ``next_kappa`` are the cost-to-go labels before and after the step (docs/reference/data.md); ``next_act``
    is the data's action at ``next_obs`` (the episode's next row; where the episode ended,
    the row's own action, which a target masked by ``done`` never uses).
    """

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor
    cost: torch.Tensor
    next_obs: torch.Tensor
    next_act: torch.Tensor
    done: torch.Tensor
    kappa: torch.Tensor
    next_kappa: torch.Tensor
    first: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]

    def to(self, device: str | torch.device) -> Batch:
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(Batch)})


def stack_batches(batches: list[Batch]) -> Batch:
    """K runs' batches as one, each field with a leading run axis ``(K, B, ...)``."""
    return Batch(**{f.name: torch.stack([getattr(b, f.name) for b in batches])
                    for f in fields(Batch)})


def random_batch(n: int, obs_dim: int, act_dim: int, generator: torch.Generator,
                 kappa_high: int = 10, cost_rate: float = 0.3, done_rate: float = 0.2) -> Batch:
    """A synthetic batch for tests and benchmarks: integer cost-to-go labels in
    [0, kappa_high), 0/1 costs with probability ``cost_rate``, and next_kappa consistent with
    them."""
    g = generator
    kappa = torch.randint(0, kappa_high, (n,), generator=g).float()
    cost = (torch.rand(n, generator=g) < cost_rate).float()
    fields_ = dict(obs=torch.randn(n, obs_dim, generator=g),
                   act=torch.rand(n, act_dim, generator=g) * 2 - 1,
                   reward=torch.rand(n, generator=g), cost=cost,
                   next_obs=torch.randn(n, obs_dim, generator=g),
                   next_act=torch.rand(n, act_dim, generator=g) * 2 - 1,
                   done=(torch.rand(n, generator=g) < done_rate).float(),
                   kappa=kappa, next_kappa=(kappa - cost).clamp(min=0))
    # Drawn last, so the other fields are the draws they were before it existed.
    first = (torch.rand(n, generator=g) < done_rate).float()
    return Batch(**fields_, first=first)


class _SeededSampler:
    """The generator every sampler draws from, seeded once; its state is what makes a resumed
    run draw the same batches as an unbroken one."""

    def _seed(self, device: torch.device, seed: int) -> None:
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def get_state(self) -> torch.Tensor:
        return self.generator.get_state()

    def set_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state)


class TransitionSampler(_SeededSampler):
    def __init__(self, data: Dataset, device: str | torch.device = "cpu", seed: int = 0):
        if len(data) == 0:
            raise ValueError("cannot sample from an empty dataset")
        self.device = torch.device(device)
        rows = np.arange(len(data))
        continues = np.r_[data.episode[1:] == data.episode[:-1], False]
        arrays = {
            "obs": data.observations, "act": data.actions, "reward": data.rewards,
            "cost": data.costs, "next_obs": data.next_observations,
            "next_act": data.actions[np.where(continues, rows + 1, rows)], "done": data.dones,
            "kappa": data.kappa, "next_kappa": data.next_kappa,
            "first": np.r_[True, data.episode[1:] != data.episode[:-1]],
        }
        self.tensors = {name: torch.as_tensor(array, dtype=torch.float32).to(self.device)
                        for name, array in arrays.items()}
        self.size = len(data)
        self._seed(self.device, seed)

    def sample(self, batch_size: int) -> Batch:
        index = torch.randint(self.size, (batch_size,), generator=self.generator,
                              device=self.device)
        return Batch(**{f.name: self.tensors[f.name][index] for f in fields(Batch)})

    def reseeded(self, seed: int) -> TransitionSampler:
        """A sampler of the same transitions, drawing with its own generator seeded ``seed``:
        the draws of ``TransitionSampler(data, device, seed)`` without a second copy of the
        data on the device (K stacked runs on one dataset hold it once)."""
        other = object.__new__(TransitionSampler)
        other.device, other.tensors, other.size = self.device, self.tensors, self.size
        other._seed(self.device, seed)
        return other


@dataclass(frozen=True)
class SequenceBatch:
    """Windows of ``K`` consecutive steps of one episode each, ``(B, K, ...)``; a window that
    would run past its episode's end is padded at the end, where ``mask`` is 0.

    ``reward_to_go`` is the undiscounted reward still to come from each step (scaled by the
    sampler's ``reward_scale``), ``kappa`` the cost still to come (the cost-to-go label);
    ``timestep`` the step index within the episode; ``episode`` (B,) the window's episode."""

    obs: torch.Tensor
    act: torch.Tensor
    reward_to_go: torch.Tensor
    kappa: torch.Tensor
    cost: torch.Tensor
    timestep: torch.Tensor
    mask: torch.Tensor
    episode: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


@dataclass(frozen=True)
class RelabelledEpisodes:
    """Copies of dataset episodes whose reward-to-go and cost-to-go sequences are shifted by
    constants (CDT's return relabelling): copy j replays episode ``source[j]`` with
    ``reward_offset[j]`` (unscaled) added to every reward-to-go and ``cost_offset[j]`` to every
    cost-to-go."""

    source: np.ndarray
    reward_offset: np.ndarray
    cost_offset: np.ndarray


class SequenceSampler(_SeededSampler):
    """Windows of ``context`` steps for sequence models (CDT). Without ``episode_weights``
    each window starts at a transition drawn uniformly from the dataset, so every step is a
    window start equally often; with them (one non-negative weight per episode, then one per
    ``relabelled`` copy) an episode is drawn in proportion to its weight and the window starts
    uniformly within it, as OSRL's CDT samples. Relabelled copies are numbered after the
    dataset's episodes (``SequenceBatch.episode``). Same seeding and state interface as
    :class:`TransitionSampler`."""

    def __init__(self, data: Dataset, context: int, device: str | torch.device = "cpu",
                 seed: int = 0, reward_scale: float = 1.0,
                 episode_weights: np.ndarray | None = None,
                 relabelled: RelabelledEpisodes | None = None):
        if len(data) == 0:
            raise ValueError("cannot sample from an empty dataset")
        if context <= 0:
            raise ValueError(f"context must be positive, got {context}")
        self.device = torch.device(device)
        self.context = context
        starts = data.episode_starts()
        ends = np.r_[starts[1:], len(data)]
        n_episodes = len(starts)
        source = np.arange(n_episodes)
        reward_offset = cost_offset = np.zeros(n_episodes)
        if relabelled is not None:
            extra = np.asarray(relabelled.source, dtype=np.int64)
            if extra.size and (extra.min() < 0 or extra.max() >= n_episodes):
                raise ValueError(f"relabelled episodes must copy episodes 0..{n_episodes - 1}")
            source = np.r_[source, extra]
            reward_offset = np.r_[reward_offset, relabelled.reward_offset] * reward_scale
            cost_offset = np.r_[cost_offset, relabelled.cost_offset]
        if episode_weights is None and relabelled is not None:
            episode_weights = (ends - starts)[source]  # uniform over the steps of all copies
        self.relabelled = relabelled is not None
        self.episode_weights = None
        if episode_weights is not None:
            weights = np.asarray(episode_weights, dtype=np.float64)
            if weights.shape != source.shape or not np.all(np.isfinite(weights)) \
                    or np.any(weights < 0) or weights.sum() <= 0:
                raise ValueError(f"episode_weights must be {len(source)} finite non-negative "
                                 "numbers, not all 0")
            self.episode_weights = torch.as_tensor(weights / weights.sum(),
                                                   dtype=torch.float32).to(self.device)
            self.episode_source = torch.as_tensor(source, dtype=torch.long).to(self.device)
            self.episode_start = torch.as_tensor(starts, dtype=torch.long).to(self.device)
            self.episode_length = torch.as_tensor(ends - starts, dtype=torch.long).to(self.device)
            self.reward_offset = torch.as_tensor(reward_offset, dtype=torch.float32).to(self.device)
            self.cost_offset = torch.as_tensor(cost_offset, dtype=torch.float32).to(self.device)
        episode_of_row = np.repeat(np.arange(len(starts)), ends - starts)
        # Reward-to-go within each episode: a reversed cumulative sum restarted per episode.
        rewards = data.rewards.astype(np.float64)
        suffix = np.cumsum(rewards[::-1])[::-1]
        after_episode = np.r_[suffix, 0.0][ends[episode_of_row]]
        reward_to_go = (suffix - after_episode) * reward_scale

        def tensor(array, dtype=torch.float32):
            return torch.as_tensor(np.asarray(array), dtype=dtype).to(self.device)

        # One padding row at the end: windows index it past their episode's last step.
        pad = len(data)
        self.tensors = {
            "obs": tensor(np.r_[data.observations, np.zeros((1, data.obs_dim))]),
            "act": tensor(np.r_[data.actions, np.zeros((1, data.act_dim))]),
            "reward_to_go": tensor(np.r_[reward_to_go, 0.0]),
            "kappa": tensor(np.r_[data.kappa, 0.0]),
            "cost": tensor(np.r_[data.costs, 0.0]),
            "timestep": tensor(np.r_[data.step, 0], torch.long),
        }
        self.episode_end = tensor(ends[episode_of_row], torch.long)
        self.episode_of_row = tensor(episode_of_row, torch.long)
        self.pad = pad
        self.size = len(data)
        self._seed(self.device, seed)

    def sample(self, batch_size: int) -> SequenceBatch:
        if self.episode_weights is None:
            start = torch.randint(self.size, (batch_size,), generator=self.generator,
                                  device=self.device)
            episode = self.episode_of_row[start]
        else:
            episode = torch.multinomial(self.episode_weights, batch_size, replacement=True,
                                        generator=self.generator)
            source = self.episode_source[episode]
            offset = torch.rand(batch_size, generator=self.generator, device=self.device)
            start = self.episode_start[source] + (offset * self.episode_length[source]).long()
        index = start[:, None] + torch.arange(self.context, device=self.device)
        inside = index < self.episode_end[start][:, None]
        index = torch.where(inside, index, self.pad)
        fields_ = {name: values[index] for name, values in self.tensors.items()}
        mask = inside.float()
        if self.relabelled:
            fields_["reward_to_go"] = fields_["reward_to_go"] + self.reward_offset[episode, None] * mask
            fields_["kappa"] = fields_["kappa"] + self.cost_offset[episode, None] * mask
        return SequenceBatch(**fields_, mask=mask, episode=episode)


@dataclass(frozen=True)
class WindowBatch:
    """Windows of ``H`` steps ``(B, H, ...)`` for trajectory diffusion (TREBI), padded past
    their episode's end with zero rows, as Diffuser pads; ``reward_value`` / ``cost_value``
    (B,) the discounted sums from each window's first step to its episode's end."""

    obs: torch.Tensor
    act: torch.Tensor
    reward_value: torch.Tensor
    cost_value: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


class WindowSampler(_SeededSampler):
    """Windows drawn uniformly from Diffuser's index of (episode, start) pairs, padding on:
    a window may start at any step of its episode up to ``max_path_length - horizon``
    (Diffuser's ``max_start = min(path_length - 1, max_path_length - horizon)``), so in an
    episode of full length the last ``horizon - 1`` steps start no window; None: no cap. The
    value targets add a termination penalty to the last step of each episode that ended by
    termination, not by timeout (Diffuser's ``termination_penalty``: -100 on rewards, +100
    on costs in TREBI's configs)."""

    def __init__(self, data: Dataset, horizon: int, gamma: float,
                 reward_termination_penalty: float = 0.0, cost_termination_penalty: float = 0.0,
                 device: str | torch.device = "cpu", seed: int = 0,
                 max_path_length: int | None = None):
        if len(data) == 0:
            raise ValueError("cannot sample from an empty dataset")
        if horizon <= 0:
            raise ValueError(f"horizon must be positive, got {horizon}")
        self.device = torch.device(device)
        self.horizon = horizon
        rewards = data.rewards.astype(np.float64).copy()
        costs = data.costs.astype(np.float64).copy()
        terminated = data.terminals & ~data.timeouts
        rewards[terminated] += reward_termination_penalty
        costs[terminated] += cost_termination_penalty
        starts = data.episode_starts()
        ends = np.r_[starts[1:], len(data)]
        episode_of_row = np.repeat(np.arange(len(starts)), ends - starts)
        window_starts = np.arange(len(data))
        if max_path_length is not None:
            window_starts = window_starts[window_starts - starts[episode_of_row]
                                          <= max_path_length - horizon]
            if window_starts.size == 0:
                raise ValueError(f"no window of {horizon} steps fits episodes of at most "
                                 f"{max_path_length} steps")

        def tensor(array, dtype=torch.float32):
            return torch.as_tensor(np.asarray(array), dtype=dtype).to(self.device)

        self.tensors = {"obs": tensor(np.r_[data.observations, np.zeros((1, data.obs_dim))]),
                        "act": tensor(np.r_[data.actions, np.zeros((1, data.act_dim))])}
        self.reward_value = tensor(discounted_to_go(rewards, episode_of_row, gamma))
        self.cost_value = tensor(discounted_to_go(costs, episode_of_row, gamma))
        self.episode_end = tensor(ends[episode_of_row], torch.long)
        self.window_starts = tensor(window_starts, torch.long)
        self.pad = len(data)
        self.size = len(window_starts)
        self._seed(self.device, seed)

    def sample(self, batch_size: int) -> WindowBatch:
        start = self.window_starts[torch.randint(self.size, (batch_size,),
                                                 generator=self.generator, device=self.device)]
        index = start[:, None] + torch.arange(self.horizon, device=self.device)
        index = torch.where(index < self.episode_end[start][:, None], index, self.pad)
        return WindowBatch(obs=self.tensors["obs"][index], act=self.tensors["act"][index],
                           reward_value=self.reward_value[start],
                           cost_value=self.cost_value[start])
