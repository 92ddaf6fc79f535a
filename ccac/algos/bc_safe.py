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
from ccac.nets import DeterministicActor, EnsembleMLP, merge_adam_states, split_adam_state


class NoSafeTrajectoryError(ValueError):
    pass


def safe_episodes(data: Dataset, budget: float) -> np.ndarray:
    """One bool per episode: its cost return is within the budget."""
    _, cost_returns = data.episode_returns()
    return cost_returns <= budget


def bc_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return F.mse_loss(predicted, target)


class StackedBCSafe:
    """K BC-safe runs trained as one: their actors are the members of one ensemble MLP and
    one Adam steps them all, so a step is one batched matmul per layer instead of K. Each
    run's loss is its own batch's mean, and the sum's gradient in a member is that run's
    gradient, so the K runs are the runs trained apart (to rounding; tests/test_stacked.py).

    ``update(batch)`` takes a :class:`Batch` whose fields carry a leading run axis and returns
    each run's metrics; ``unstack()`` writes weights and optimiser states back into the K
    agents (whose files are then a single run's), ``restack()`` reads them from there."""

    def __init__(self, agents: list[BCSafe], generators: list[torch.Generator] | None = None):
        # BC-safe's update draws nothing: the runs' generators are not needed.
        self.agents = agents
        self.actor = EnsembleMLP.stack([agent.actor.net for agent in agents])
        self.optimizer = torch.optim.Adam(self.actor.parameters(), lr=agents[0].config.lr)
        self.restack()  # the agents' optimiser states too (a resumed run's)

    def update(self, batch: Batch) -> list[dict[str, torch.Tensor]]:
        predicted = torch.tanh(self.actor(batch.obs))
        losses = (predicted - batch.act).pow(2).mean(dim=(1, 2))
        self.optimizer.zero_grad(set_to_none=True)
        losses.sum().backward()
        self.optimizer.step()
        return [{"loss": loss} for loss in losses.detach()]

    def unstack(self) -> None:
        stacked = list(self.actor.parameters())
        state = self.optimizer.state_dict()
        for index, agent in enumerate(self.agents):
            with torch.no_grad():
                agent.actor.net.load_state_dict(dict(zip(
                    agent.actor.net.state_dict(), self.actor.member_tensors(stacked, index))))
            if state["state"]:
                agent.actor_optim.load_state_dict(split_adam_state(
                    state, index, self.actor.member_tensors,
                    agent.actor_optim.state_dict()["param_groups"]))

    def restack(self) -> None:
        stacked = list(self.actor.parameters())
        for index, agent in enumerate(self.agents):
            self.actor.set_member_tensors(stacked, index, list(agent.actor.net.parameters()))
        merge_adam_states(self.optimizer, [a.actor_optim.state_dict() for a in self.agents],
                          self.actor.set_member_tensors)


class BCSafe(Algorithm):
    name = "bc_safe"
    Config = BCSafeConfig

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
