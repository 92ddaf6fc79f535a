"""Uniform minibatches of transitions, drawn on the training device.

The whole dataset lives on the device as tensors and a batch is one ``randint`` plus an index
per field: at batch 512 this is far cheaper than a DataLoader, which would collate on the CPU and
copy every batch over. The generator is the sampler's own, so the batch sequence depends only on
the seed and can be saved and restored with a checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ccac.data.dataset import Dataset


@dataclass(frozen=True)
class Batch:
    """A minibatch; vectors are ``(B, dim)``, scalars ``(B,)``, all float32.

    ``done`` is 1.0 where the episode ended (terminal OR timeout, SPEC 5.2); ``kappa`` and
    ``next_kappa`` are the cost-to-go labels before and after the step (SPEC 1).
    """

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor
    cost: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor
    kappa: torch.Tensor
    next_kappa: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


def random_batch(n: int, obs_dim: int, act_dim: int, generator: torch.Generator,
                 kappa_high: int = 10, cost_rate: float = 0.3, done_rate: float = 0.2) -> Batch:
    """A synthetic batch for tests and benchmarks: integer cost-to-go labels in
    [0, kappa_high), 0/1 costs with probability ``cost_rate``, and next_kappa consistent with
    them."""
    g = generator
    kappa = torch.randint(0, kappa_high, (n,), generator=g).float()
    cost = (torch.rand(n, generator=g) < cost_rate).float()
    return Batch(obs=torch.randn(n, obs_dim, generator=g),
                 act=torch.rand(n, act_dim, generator=g) * 2 - 1,
                 reward=torch.rand(n, generator=g), cost=cost,
                 next_obs=torch.randn(n, obs_dim, generator=g),
                 done=(torch.rand(n, generator=g) < done_rate).float(),
                 kappa=kappa, next_kappa=(kappa - cost).clamp(min=0))


class TransitionSampler:
    def __init__(self, data: Dataset, device: str | torch.device = "cpu", seed: int = 0):
        if len(data) == 0:
            raise ValueError("cannot sample from an empty dataset")
        self.device = torch.device(device)
        arrays = {
            "obs": data.observations, "act": data.actions, "reward": data.rewards,
            "cost": data.costs, "next_obs": data.next_observations, "done": data.dones,
            "kappa": data.kappa, "next_kappa": data.next_kappa,
        }
        self.tensors = {name: torch.as_tensor(array, dtype=torch.float32).to(self.device)
                        for name, array in arrays.items()}
        self.size = len(data)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def sample(self, batch_size: int) -> Batch:
        index = torch.randint(self.size, (batch_size,), generator=self.generator,
                              device=self.device)
        return Batch(**{f.name: self.tensors[f.name][index] for f in fields(Batch)})

    # The generator's state is what makes a resumed run draw the same batches as an unbroken one.
    def get_state(self) -> torch.Tensor:
        return self.generator.get_state()

    def set_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state)
