"""BC-safe: behaviour cloning on the trajectories that satisfy the training budget.

A fixed-threshold baseline: one policy per budget, and the budget enters only through the data
selection, so ``act`` ignores kappa.
"""

from __future__ import annotations


import numpy as np
import torch
import torch.nn.functional as F

from ccac.algos.configs import BCSafeConfig
from ccac.algos.base import Algorithm
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import DeterministicActor


class NoSafeTrajectoryError(ValueError):
    pass


def safe_episodes(data: Dataset, budget: float) -> np.ndarray:
    """One bool per episode: its cost return is within the budget."""
    _, cost_returns = data.episode_returns()
    return cost_returns <= budget


def bc_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return F.mse_loss(predicted, target)


class BCSafe(Algorithm):
    name = "bc_safe"
    Config = BCSafeConfig
    budget_adaptive = False

    def __init__(self, config: BCSafeConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        hidden = (config.hidden_dim,) * config.hidden_layers
        self.actor = DeterministicActor(obs_dim, act_dim, hidden).to(self.device)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=config.lr)
        self.nets = {"actor": self.actor}
        self.optimizers = {"actor": self.actor_optim}

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        keep = safe_episodes(data, self.budget)
        if not keep.any():
            _, cost_returns = data.episode_returns()
            raise NoSafeTrajectoryError(
                f"bc_safe: no trajectory of {source} has cost return <= budget {self.budget:g} "
                f"(lowest cost return: {cost_returns.min():g}); choose a larger --budget")
        return data.select_episodes(keep, note={"filter": "bc_safe", "budget": self.budget})

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        loss = bc_loss(self.actor(batch.obs), batch.act)
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        return {"loss": loss.detach()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor(self.as_tensor(obs)).cpu().numpy()
