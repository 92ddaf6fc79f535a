"""BCQ-Lag (SPEC 6): batch-constrained Q-learning with a PID Lagrangian on the cost critic.

A fixed-threshold baseline, one policy per training budget. The policy only perturbs actions
that a VAE of the dataset's actions proposes (by at most phi), so it stays near the data; the
reward and cost critics are soft-clipped double Q ensembles bootstrapped on the best of ten such
proposals, and the actor trades reward against cost with the PID multiplier of
``ccac.algos.lagrangian``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ccac.algos.base import AlgoConfig
from ccac.algos.lagrangian import FixedThresholdAlgorithm, PIDLagrangian
from ccac.data.sampling import Batch
from ccac.nets import ActionVAE, critic_and_target, mlp, polyak_update


@dataclass(frozen=True)
class BCQLagConfig(AlgoConfig):
    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target networks
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-3  # Adam learning rate of the perturbation actor
    critic_lr: float = 1e-3  # Adam learning rate of both critic ensembles
    vae_lr: float = 1e-3  # Adam learning rate of the action VAE
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    vae_hidden_dim: int = 400  # width of the VAE's hidden layers (two of them)
    vae_beta: float = 0.5  # weight of the VAE's KL term
    phi: float = 0.05  # largest perturbation of a proposed action, per dimension
    clip_lambda: float = 0.75  # soft clipping: lambda min + (1 - lambda) max over the pair
    samples: int = 10  # proposals per next state in the Bellman targets
    critics: int = 2  # members of each critic ensemble
    kp: float = 0.1  # proportional gain of the PID Lagrangian
    ki: float = 0.003  # its integral gain
    kd: float = 0.001  # its derivative gain

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.clip_lambda <= 1.0:
            raise ValueError(f"clip_lambda must be in [0, 1], got {self.clip_lambda}")
        if self.samples <= 0 or self.critics < 2:
            raise ValueError("samples must be positive and critics at least 2")


def soft_clipped(q: torch.Tensor, weight: float, pessimistic_high: bool = False) -> torch.Tensor:
    """weight min_j Q^j + (1 - weight) max_j Q^j over the ensemble axis 0. For a cost, where
    high is pessimistic, ``pessimistic_high`` swaps the roles: weight max + (1 - weight) min."""
    low, high = q.min(0).values, q.max(0).values
    if pessimistic_high:
        low, high = high, low
    return weight * low + (1.0 - weight) * high


class PerturbationActor(nn.Module):
    """xi(s, a): a <- clip(a + phi tanh(MLP([s, a])), -1, 1)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], phi: float):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, act_dim, hidden)
        self.phi = phi

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (a + self.phi * torch.tanh(self.net(torch.cat([s, a], dim=-1)))).clamp(-1.0, 1.0)


class BCQLag(FixedThresholdAlgorithm):
    name = "bcq_lag"
    Config = BCQLagConfig
    default_steps = 100_000

    def __init__(self, config: BCQLagConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.vae = ActionVAE(obs_dim, act_dim, (c.vae_hidden_dim, c.vae_hidden_dim)).to(self.device)
        self.actor = PerturbationActor(obs_dim, act_dim, hidden, c.phi).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        critic_in = obs_dim + act_dim
        self.reward_critic, self.reward_critic_target = critic_and_target(
            critic_in, c.critics, hidden, self.device, positive=False)
        self.cost_critic, self.cost_critic_target = critic_and_target(
            critic_in, c.critics, hidden, self.device, positive=False)
        self.nets = {"vae": self.vae, "actor": self.actor, "actor_target": self.actor_target,
                     "reward_critic": self.reward_critic, "cost_critic": self.cost_critic,
                     "reward_critic_target": self.reward_critic_target,
                     "cost_critic_target": self.cost_critic_target}
        self.optimizers = {
            "vae": torch.optim.Adam(self.vae.parameters(), lr=c.vae_lr),
            "actor": torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr),
            "critics": torch.optim.Adam([*self.reward_critic.parameters(),
                                         *self.cost_critic.parameters()], lr=c.critic_lr)}
        self.pid = PIDLagrangian(c.kp, c.ki, c.kd)
        self._targets = [(self.actor_target, self.actor),
                         (self.reward_critic_target, self.reward_critic),
                         (self.cost_critic_target, self.cost_critic)]

    def _propose(self, s: torch.Tensor, actor: nn.Module) -> torch.Tensor:
        return actor(s, self.vae.decode(s))

    @torch.no_grad()
    def targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(y_r, y_c): soft-clipped double-Q values of the best of ``samples`` proposals at
        s' (best by reward; the cost target takes the same proposal)."""
        c = self.config
        n, k = len(batch), c.samples
        next_s = batch.next_obs.repeat_interleave(k, dim=0)
        next_sa = torch.cat([next_s, self._propose(next_s, self.actor_target)], dim=1)
        q_r = soft_clipped(self.reward_critic_target(next_sa), c.clip_lambda).view(n, k)
        q_c = soft_clipped(self.cost_critic_target(next_sa), c.clip_lambda,
                           pessimistic_high=True).view(n, k)
        best = q_r.argmax(1, keepdim=True)
        not_done = 1.0 - batch.done
        y_r = c.reward_scale * batch.reward + c.gamma * not_done * q_r.gather(1, best).squeeze(1)
        y_c = batch.cost + c.gamma * not_done * q_c.gather(1, best).squeeze(1)
        return y_r, y_c

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        loss_vae = self.vae.loss(batch.obs, batch.act, c.vae_beta)
        self.step("vae", loss_vae)

        y_r, y_c = self.targets(batch)
        sa = torch.cat([batch.obs, batch.act], dim=1)
        q_r, q_c = self.reward_critic(sa), self.cost_critic(sa)
        loss_critic = ((q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum())
        self.step("critics", loss_critic)

        with torch.no_grad():
            proposal = self.vae.decode(batch.obs)
        sa_pi = torch.cat([batch.obs, self.actor(batch.obs, proposal)], dim=1)
        q_r_pi = self.reward_critic(sa_pi, detach_params=True)[0]
        q_c_pi = self.cost_critic(sa_pi, detach_params=True)[0]
        multiplier = self.pid.update(float(q_c_pi.detach().mean()) - self.cost_threshold)
        loss_actor = (-q_r_pi + multiplier * q_c_pi).mean()
        self.step("actor", loss_actor)

        polyak_update(self._targets, c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critic": loss_critic.detach(),
                "loss_actor": loss_actor.detach(), "q_reward_pi": q_r_pi.detach().mean(),
                "q_cost_pi": q_c_pi.detach().mean(), "lagrangian": multiplier}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """The best of ``samples`` perturbed proposals by Q_r (BCQ's deterministic choice;
        the proposals come from the VAE's prior, so the draw is seeded by torch's RNG)."""
        s = self.as_tensor(obs)
        n, k = s.shape[0], self.config.samples
        s_rep = s.repeat_interleave(k, dim=0)
        a = self._propose(s_rep, self.actor)
        q = self.reward_critic(torch.cat([s_rep, a], dim=1))[0].view(n, k)
        best = q.argmax(1)
        return a.view(n, k, -1)[torch.arange(n, device=s.device), best].cpu().numpy()
