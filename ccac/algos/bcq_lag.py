"""BCQ-Lag: batch-constrained Q-learning with a PID Lagrangian on the cost critic.

A fixed-threshold baseline, one policy per training budget, in the form of OSRL's BCQ-L
(osrl/algorithms/bcql.py, the code behind the paper's BCQ-Lag numbers). The policy only
perturbs actions that a VAE of the dataset's actions proposes (by at most phi), so it stays
near the data; the reward and cost critics are OSRL's soft-clipped double Q ensembles
(``ccac.algos.lagrangian``), and the actor trades the least reward network against a cost
network with the PID multiplier. At deployment it perturbs one proposal of the VAE, as OSRL
does (``action_selection: best_of_samples`` takes the best of ``samples`` by Q_r instead, as
BCQ's own code does with 100).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import BCQLagConfig, BCQLagFixedConfig
from ccac.algos.lagrangian import (
    FixedThresholdAlgorithm, PIDLagrangian, actor_values, soft_clipped_targets)
from ccac.data.sampling import Batch
from ccac.nets import ActionVAE, mlp, polyak_update


class PerturbationActor(nn.Module):
    """xi(s, a): a <- clip(a + phi tanh(MLP([s, a])), -1, 1), tanh hidden layers (OSRL's)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], phi: float):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, act_dim, hidden, activation=nn.Tanh)
        self.phi = phi

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (a + self.phi * torch.tanh(self.net(torch.cat([s, a], dim=-1)))).clamp(-1.0, 1.0)


class BCQLag(FixedThresholdAlgorithm):
    name = "bcq_lag"
    Config = BCQLagConfig

    def __init__(self, config: BCQLagConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.vae = ActionVAE(obs_dim, act_dim, (c.vae_hidden_dim, c.vae_hidden_dim)).to(self.device)
        self.actor = PerturbationActor(obs_dim, act_dim, hidden, c.phi).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        critics = self.make_critics(obs_dim + act_dim, c.critics, hidden)
        self.nets = {"vae": self.vae, "actor": self.actor, "actor_target": self.actor_target,
                     **critics}
        self.optimizers = adam_optimizers({
            "vae": (self.vae, c.vae_lr), "actor": (self.actor, c.actor_lr),
            "critics": ((self.reward_critic, self.cost_critic), c.critic_lr)})
        self.pid = PIDLagrangian(c.kp, c.ki, c.kd, rectified_p=c.pid_rectified_p)
        self._targets = [(self.actor_target, self.actor),
                         (self.reward_critic_target, self.reward_critic),
                         (self.cost_critic_target, self.cost_critic)]

    def _propose(self, s: torch.Tensor, actor: nn.Module) -> torch.Tensor:
        return actor(s, self.vae.decode(s))

    def targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        return soft_clipped_targets(batch, lambda s: self._propose(s, self.actor_target),
                                    self.reward_critic_target, self.cost_critic_target,
                                    self.config)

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
        q_r_pi, q_c_pi = actor_values(self.reward_critic, self.cost_critic, sa_pi, c)
        multiplier = self.pid.update(q_c_pi.detach().mean().double() - self.cost_threshold)
        loss_actor = (-q_r_pi + multiplier * q_c_pi).mean()
        self.step("actor", loss_actor)

        polyak_update(self._targets, c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critic": loss_critic.detach(),
                "loss_actor": loss_actor.detach(), "q_reward_pi": q_r_pi.detach().mean(),
                "q_cost_pi": q_c_pi.detach().mean(), "lagrangian": multiplier}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """One perturbed proposal of the VAE (OSRL), or the best of ``samples`` by the least
        reward network (``best_of_samples``). The proposals come from the VAE's prior, so the
        draw is seeded by torch's RNG."""
        s = self.as_tensor(obs)
        if self.config.action_selection == "sample":
            return self._propose(s, self.actor).cpu().numpy()
        n, k = s.shape[0], self.config.samples
        s_rep = s.repeat_interleave(k, dim=0)
        a = self._propose(s_rep, self.actor)
        q = self.reward_critic(torch.cat([s_rep, a], dim=1)).min(0).values.view(n, k)
        best = q.argmax(1)
        return a.view(n, k, -1)[torch.arange(n, device=s.device), best].cpu().numpy()


class BCQLagFixed(BCQLag):
    """BCQ-Lag with the consistent cost critic (``osrl_compat: false``)."""

    name = "bcq_lag_fixed"
    Config = BCQLagFixedConfig
