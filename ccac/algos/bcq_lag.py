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
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.func import vmap

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import BCQLagConfig, BCQLagFixedConfig
from ccac.algos.lagrangian import (
    FixedThresholdAlgorithm, PIDLagrangian, actor_values, soft_clipped_targets)
from ccac.algos.stacking import StackedRuns
from ccac.data.sampling import Batch
from ccac.nets import ActionVAE, mlp, polyak_update


class Latents(NamedTuple):
    """One update's latent draws (a pytree, so the stacked form passes K of them through vmap)."""

    vae: torch.Tensor          # (B, latent): the VAE loss's reparameterisation noise
    reward_next: torch.Tensor  # (B * samples, latent): the reward target's proposals at s'
    cost_next: torch.Tensor    # (B * samples, latent): the cost target's own proposals
    actor: torch.Tensor        # (B, latent): the proposal the actor perturbs


def lagrangian_actor_loss(q_reward: torch.Tensor, q_cost: torch.Tensor,
                          multiplier: torch.Tensor) -> torch.Tensor:
    """mean[-Q_r + lambda Q_c] at the actor's actions (OSRL's BCQ-L actor loss)."""
    return (-q_reward + multiplier * q_cost).mean()


def update_metrics(loss_vae, loss_critic, loss_actor, q_reward_pi, q_cost_pi, multiplier
                   ) -> dict[str, torch.Tensor]:
    return {"loss_vae": loss_vae.detach(), "loss_critic": loss_critic.detach(),
            "loss_actor": loss_actor.detach(), "q_reward_pi": q_reward_pi.detach().mean(),
            "q_cost_pi": q_cost_pi.detach().mean(), "lagrangian": multiplier}


class PerturbationActor(nn.Module):
    """xi(s, a): a <- clip(a + phi tanh(MLP([s, a])), -1, 1), tanh hidden layers (OSRL's)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], phi: float):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, act_dim, hidden, activation=nn.Tanh)
        self.phi = phi

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (a + self.phi * torch.tanh(self.net(torch.cat([s, a], dim=-1)))).clamp(-1.0, 1.0)


class StackedBCQLag:
    """K BCQ-Lag runs stepped as one (``ccac.algos.stacking``): the update below in the order
    of ``BCQLag.update``, each run's latents drawn from its own generator as it draws them
    alone, each run's PID multiplier its own."""

    def __init__(self, agents: list[BCQLag], generators: list[torch.Generator]):
        self.agents, self.generators = agents, generators
        self.runs = StackedRuns(agents)
        self._targets = [(self.runs.tensors(target.parameters()),
                          self.runs.tensors(online.parameters()))
                         for target, online in agents[0]._targets]

    def update(self, batch: Batch) -> list[dict[str, torch.Tensor]]:
        first, runs = self.agents[0], self.runs
        n = batch.obs.shape[1]
        z = Latents(*(torch.stack(draws) for draws in zip(
            *(agent.draw_latents(n, g) for agent, g in zip(self.agents, self.generators)))))
        loss_vae = runs.call(first.vae_loss, batch, z)
        runs.step("vae", loss_vae.sum())
        loss_critic = runs.call(first.critic_loss, batch, z)
        runs.step("critics", loss_critic.sum())
        q_r_pi, q_c_pi = runs.call(first.policy_values, batch, z)
        multipliers = torch.stack([
            agent.pid.update(q.detach().mean().double() - agent.cost_threshold)
            for agent, q in zip(self.agents, q_c_pi)])
        # Each run's float64 multiplier enters its float32 loss as a float32 0-d value.
        loss_actor = vmap(lagrangian_actor_loss)(q_r_pi, q_c_pi, multipliers.to(q_c_pi.dtype))
        runs.step("actor", loss_actor.sum())
        with torch.no_grad():
            for targets, onlines in self._targets:
                torch._foreach_lerp_(targets, onlines, first.config.tau)
        return [update_metrics(*values, multiplier) for *values, multiplier in zip(
            loss_vae, loss_critic, loss_actor, q_r_pi, q_c_pi, multipliers)]

    def unstack(self) -> None:
        self.runs.unstack()

    def restack(self) -> None:
        self.runs.restack()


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

    def _propose(self, s: torch.Tensor, actor: nn.Module, z: torch.Tensor | None = None
                 ) -> torch.Tensor:
        return actor(s, self.vae.decode(s, z))

    # -- one gradient step: the latents drawn first, then pieces StackedBCQLag shares ---------
    def draw_latents(self, n: int, generator: torch.Generator | None = None) -> Latents:
        """The update's draws for a batch of ``n``, in the order it uses them (torch's global
        generator, or ``generator``)."""
        d, k = self.device, self.config.samples
        return Latents(
            vae=torch.randn(n, self.vae.latent_dim, device=d, generator=generator),
            reward_next=self.vae.prior_latents((n * k,), d, generator),
            cost_next=self.vae.prior_latents((n * k,), d, generator),
            actor=self.vae.prior_latents((n,), d, generator))

    def vae_loss(self, batch: Batch, z: Latents) -> torch.Tensor:
        return self.vae.loss(batch.obs, batch.act, self.config.vae_beta, z.vae)

    def targets(self, batch: Batch, z: Latents | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(y_r, y_c) with the target actor perturbing the VAE's proposals at s' (latents
        drawn here if ``z`` is None)."""
        reward_z, cost_z = (None, None) if z is None else (z.reward_next, z.cost_next)
        return soft_clipped_targets(
            batch, lambda s: self._propose(s, self.actor_target, reward_z),
            self.reward_critic_target, self.cost_critic_target, self.config,
            propose_cost=lambda s: self._propose(s, self.actor_target, cost_z))

    def critic_loss(self, batch: Batch, z: Latents) -> torch.Tensor:
        y_r, y_c = self.targets(batch, z)
        sa = torch.cat([batch.obs, batch.act], dim=1)
        q_r, q_c = self.reward_critic(sa), self.cost_critic(sa)
        return (q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum()

    def policy_values(self, batch: Batch, z: Latents) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q_r, Q_c) the actor and the PID read at the actor's perturbation of a proposal."""
        with torch.no_grad():
            proposal = self.vae.decode(batch.obs, z.actor)
        sa_pi = torch.cat([batch.obs, self.actor(batch.obs, proposal)], dim=1)
        return actor_values(self.reward_critic, self.cost_critic, sa_pi, self.config)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        z = self.draw_latents(len(batch))
        loss_vae = self.vae_loss(batch, z)
        self.step("vae", loss_vae)
        loss_critic = self.critic_loss(batch, z)
        self.step("critics", loss_critic)
        q_r_pi, q_c_pi = self.policy_values(batch, z)
        multiplier = self.pid.update(q_c_pi.detach().mean().double() - self.cost_threshold)
        loss_actor = lagrangian_actor_loss(q_r_pi, q_c_pi, multiplier)
        self.step("actor", loss_actor)
        polyak_update(self._targets, self.config.tau)
        return update_metrics(loss_vae, loss_critic, loss_actor, q_r_pi, q_c_pi, multiplier)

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
