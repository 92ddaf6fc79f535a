"""BEAR-Lag (SPEC 6): bootstrapping error reduction with a PID Lagrangian on the cost critic.

A fixed-threshold baseline. The actor is kept on the support of the dataset's actions by a
constraint MMD(pi(s), beta(s)) <= epsilon, where beta is a VAE of the dataset's actions and the
constraint's weight is tuned by dual ascent; reward and cost trade off through the PID
multiplier of ``ccac.algos.lagrangian``. Critic targets are soft-clipped double Q values at the
best of ten actions sampled from the policy (BCQ-Lag's targets, with the policy as proposer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ccac.algos.base import AlgoConfig
from ccac.algos.bcq_lag import soft_clipped
from ccac.algos.lagrangian import FixedThresholdAlgorithm, PIDLagrangian
from ccac.data.sampling import Batch
from ccac.nets import (
    ActionVAE,
    LogScalar,
    SquashedGaussianActor,
    critic_and_target,
    polyak_update,
)

LOG_MMD_WEIGHT_MIN, LOG_MMD_WEIGHT_MAX = -5.0, 10.0


@dataclass(frozen=True)
class BEARLagConfig(AlgoConfig):
    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-4  # Adam learning rate of the actor
    critic_lr: float = 1e-3  # Adam learning rate of both critic ensembles
    vae_lr: float = 1e-3  # Adam learning rate of the action VAE
    mmd_weight_lr: float = 1e-3  # Adam learning rate of the MMD constraint's weight
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    vae_hidden_dim: int = 400  # width of the VAE's hidden layers (two of them)
    vae_beta: float = 0.5  # weight of the VAE's KL term
    mmd_sigma: float = 50.0  # bandwidth of the Gaussian MMD kernel
    mmd_threshold: float = 0.05  # epsilon of the support constraint MMD <= epsilon
    samples: int = 10  # actions per state for the MMD and the Bellman targets
    clip_lambda: float = 0.75  # soft clipping: lambda min + (1 - lambda) max over the pair
    critics: int = 2  # members of each critic ensemble
    kp: float = 0.1  # proportional gain of the PID Lagrangian
    ki: float = 0.003  # its integral gain
    kd: float = 0.001  # its derivative gain


def gaussian_mmd(x: torch.Tensor, y: torch.Tensor, sigma: float) -> torch.Tensor:
    """MMD between sample sets per state, kernel exp(-||u - v||^2 / (2 sigma)) (BEAR's form).

    ``x`` (B, N, A), ``y`` (B, M, A) -> (B,): sqrt(E k(x, x') + E k(y, y') - 2 E k(x, y))."""

    def kernel_mean(u, v):
        return torch.exp(-torch.cdist(u, v).pow(2) / (2.0 * sigma)).mean(dim=(1, 2))

    squared = kernel_mean(x, x) + kernel_mean(y, y) - 2.0 * kernel_mean(x, y)
    return (squared.clamp(min=0.0) + 1e-6).sqrt()


class BEARLag(FixedThresholdAlgorithm):
    name = "bear_lag"
    Config = BEARLagConfig
    default_steps = 300_000

    def __init__(self, config: BEARLagConfig, obs_dim: int, act_dim: int, budget: float,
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
        self.mmd_weight = LogScalar().to(self.device)
        self.nets = {"vae": self.vae, "actor": self.actor, "reward_critic": self.reward_critic,
                     "cost_critic": self.cost_critic,
                     "reward_critic_target": self.reward_critic_target,
                     "cost_critic_target": self.cost_critic_target, "mmd_weight": self.mmd_weight}
        self.optimizers = {
            "vae": torch.optim.Adam(self.vae.parameters(), lr=c.vae_lr),
            "actor": torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr),
            "critics": torch.optim.Adam([*self.reward_critic.parameters(),
                                         *self.cost_critic.parameters()], lr=c.critic_lr),
            "mmd_weight": torch.optim.Adam(self.mmd_weight.parameters(), lr=c.mmd_weight_lr)}
        self.pid = PIDLagrangian(c.kp, c.ki, c.kd)

    @torch.no_grad()
    def targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        n, k = len(batch), c.samples
        next_s = batch.next_obs.repeat_interleave(k, dim=0)
        next_sa = torch.cat([next_s, self.actor.sample(next_s)], dim=1)
        q_r = soft_clipped(self.reward_critic_target(next_sa), c.clip_lambda).view(n, k)
        q_c = soft_clipped(self.cost_critic_target(next_sa), c.clip_lambda,
                           pessimistic_high=True).view(n, k)
        best = q_r.argmax(1, keepdim=True)
        not_done = 1.0 - batch.done
        return (c.reward_scale * batch.reward + c.gamma * not_done * q_r.gather(1, best)[:, 0],
                batch.cost + c.gamma * not_done * q_c.gather(1, best)[:, 0])

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        loss_vae = self.vae.loss(batch.obs, batch.act, c.vae_beta)
        self.step(("vae",), loss_vae)

        y_r, y_c = self.targets(batch)
        sa = torch.cat([batch.obs, batch.act], dim=1)
        q_r, q_c = self.reward_critic(sa), self.cost_critic(sa)
        loss_critics = (q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum()
        self.step(("critics",), loss_critics)

        n, k = len(batch), c.samples
        s_rep = batch.obs.repeat_interleave(k, dim=0)
        with torch.no_grad():
            behaviour = self.vae.decode(s_rep).view(n, k, -1)
        a_pi = self.actor.sample(s_rep)
        mmd = gaussian_mmd(a_pi.view(n, k, -1), behaviour, c.mmd_sigma)
        sa_pi = torch.cat([s_rep, a_pi], dim=1)
        q_r_pi = self.reward_critic(sa_pi, detach_params=True).min(0).values.view(n, k).mean(1)
        q_c_pi = self.cost_critic(sa_pi, detach_params=True).max(0).values.view(n, k).mean(1)
        multiplier = self.pid.update(float(q_c_pi.detach().mean()) - self.cost_threshold)
        with torch.no_grad():
            self.mmd_weight.log_value.clamp_(LOG_MMD_WEIGHT_MIN, LOG_MMD_WEIGHT_MAX)
        mmd_weight = self.mmd_weight()
        loss_actor = (-q_r_pi + multiplier * q_c_pi
                      + mmd_weight.detach() * (mmd - c.mmd_threshold)).mean()
        # Dual ascent: the weight grows while the MMD exceeds its threshold.
        loss_mmd_weight = -mmd_weight * (mmd.detach().mean() - c.mmd_threshold)
        self.step(("actor", "mmd_weight"), loss_actor + loss_mmd_weight)

        polyak_update([(self.reward_critic_target, self.reward_critic),
                       (self.cost_critic_target, self.cost_critic)], c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critics": loss_critics.detach(),
                "loss_actor": loss_actor.detach(), "mmd": mmd.detach().mean(),
                "mmd_weight": mmd_weight.detach(), "q_cost_pi": q_c_pi.detach().mean(),
                "lagrangian": multiplier}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()
