"""CPQ (SPEC 6): constraints penalised Q-learning.

A fixed-threshold baseline. Actions the policy proposes that a VAE of the dataset's actions
finds unlikely (their KL above the batch's 0.75 quantile of the dataset pairs' KL) are treated
as unsafe: the cost critic is pushed up on them by a multiplier tuned until their Q_c reaches
the threshold. The reward critic bootstraps only through next actions whose Q_c is within the
threshold, and the actor (SAC-style, with an entropy temperature) maximises Q_r where Q_c is
within it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ccac.algos.base import AlgoConfig
from ccac.algos.lagrangian import FixedThresholdAlgorithm
from ccac.data.sampling import Batch
from ccac.nets import (
    ActionVAE,
    LogScalar,
    SquashedGaussianActor,
    critic_and_target,
    polyak_update,
)


@dataclass(frozen=True)
class CPQConfig(AlgoConfig):
    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-4  # Adam learning rate of the actor
    critic_lr: float = 1e-3  # Adam learning rate of both critic ensembles
    vae_lr: float = 1e-3  # Adam learning rate of the action VAE
    alpha_lr: float = 1e-4  # Adam learning rate of the entropy temperature and the OOD weight
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    vae_hidden_dim: int = 400  # width of the VAE's hidden layers (two of them)
    vae_beta: float = 0.5  # weight of the VAE's KL term in its own loss
    ood_quantile: float = 0.75  # actions with a VAE KL above this quantile are OOD
    critics: int = 2  # members of each critic ensemble

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 < self.ood_quantile < 1.0:
            raise ValueError(f"ood_quantile must be in (0, 1), got {self.ood_quantile}")


def ood_mask(kl_policy: torch.Tensor, kl_data: torch.Tensor, quantile: float) -> torch.Tensor:
    """True where a policy action's VAE KL exceeds the given quantile of the data pairs' KL."""
    return kl_policy > torch.quantile(kl_data, quantile)


def safe_mask(q_cost: torch.Tensor, threshold: float) -> torch.Tensor:
    """1.0 where Q_c is within the threshold, else 0.0 (CPQ's masked reward backup)."""
    return (q_cost <= threshold).to(q_cost.dtype)


class CPQ(FixedThresholdAlgorithm):
    name = "cpq"
    Config = CPQConfig
    default_steps = 100_000

    def __init__(self, config: CPQConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.vae = ActionVAE(obs_dim, act_dim, (c.vae_hidden_dim, c.vae_hidden_dim)).to(self.device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        critic_in = obs_dim + act_dim
        self.reward_critic, self.reward_critic_target = critic_and_target(
            critic_in, c.critics, hidden, self.device, positive=False)
        self.cost_critic, self.cost_critic_target = critic_and_target(
            critic_in, c.critics, hidden, self.device, positive=False)
        self.entropy = LogScalar().to(self.device)
        self.ood_weight = LogScalar().to(self.device)
        self.target_entropy = -float(act_dim)
        self.nets = {"vae": self.vae, "actor": self.actor, "reward_critic": self.reward_critic,
                     "cost_critic": self.cost_critic,
                     "reward_critic_target": self.reward_critic_target,
                     "cost_critic_target": self.cost_critic_target,
                     "entropy": self.entropy, "ood_weight": self.ood_weight}
        self.optimizers = {
            "vae": torch.optim.Adam(self.vae.parameters(), lr=c.vae_lr),
            "actor": torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr),
            "critics": torch.optim.Adam([*self.reward_critic.parameters(),
                                         *self.cost_critic.parameters()], lr=c.critic_lr),
            "entropy": torch.optim.Adam(self.entropy.parameters(), lr=c.alpha_lr),
            "ood_weight": torch.optim.Adam(self.ood_weight.parameters(), lr=c.alpha_lr)}

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        threshold = self.cost_threshold
        loss_vae = self.vae.loss(batch.obs, batch.act, c.vae_beta)
        self.step(("vae",), loss_vae)

        entropy = self.entropy().detach()
        with torch.no_grad():
            next_a, next_log_prob = self.actor(batch.next_obs)
            next_sa = torch.cat([batch.next_obs, next_a], 1)
            next_q_c = self.cost_critic_target(next_sa).max(0).values
            next_q_r = self.reward_critic_target(next_sa).min(0).values
            not_done = 1.0 - batch.done
            y_r = c.reward_scale * batch.reward + c.gamma * not_done * safe_mask(
                next_q_c, threshold) * (next_q_r - entropy * next_log_prob)
            y_c = batch.cost + c.gamma * not_done * next_q_c
            policy_a = self.actor.sample(batch.obs)
            ood = ood_mask(self.vae.kl(batch.obs, policy_a), self.vae.kl(batch.obs, batch.act),
                           c.ood_quantile)
        sa = torch.cat([batch.obs, batch.act], 1)
        q_r = self.reward_critic(sa)
        q_c_all = self.cost_critic(torch.cat([sa, torch.cat([batch.obs, policy_a], 1)]))
        n = len(batch)
        q_c, q_c_ood = q_c_all[:, :n], q_c_all[:, n:].min(0).values
        ood_q = torch.where(ood, q_c_ood, 0.0).sum() / ood.sum().clamp(min=1)
        ood_weight = self.ood_weight()
        loss_critics = ((q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum()
                        - ood_weight.detach() * ood_q)
        # The OOD weight grows while the OOD actions' Q_c is still below the threshold.
        loss_ood_weight = ood_weight * (ood_q.detach() - threshold)
        self.step(("critics", "ood_weight"), loss_critics + loss_ood_weight)

        a_pi, log_prob = self.actor(batch.obs)
        sa_pi = torch.cat([batch.obs, a_pi], 1)
        q_r_pi = self.reward_critic(sa_pi, detach_params=True).min(0).values
        with torch.no_grad():
            safe = safe_mask(self.cost_critic(sa_pi).max(0).values, threshold)
        loss_actor = (entropy * log_prob - safe * q_r_pi).mean()
        loss_entropy = -(self.entropy.log_value * (log_prob.detach() + self.target_entropy)).mean()
        self.step(("actor", "entropy"), loss_actor + loss_entropy)

        polyak_update([(self.reward_critic_target, self.reward_critic),
                       (self.cost_critic_target, self.cost_critic)], c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critics": loss_critics.detach(),
                "loss_actor": loss_actor.detach(), "ood_share": ood.float().mean(),
                "ood_q_cost": ood_q.detach(), "ood_weight": ood_weight.detach(),
                "safe_share": safe.mean(), "q_reward_pi": q_r_pi.detach().mean()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()
