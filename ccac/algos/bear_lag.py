"""BEAR-Lag: bootstrapping error reduction with a PID Lagrangian on the cost critic.

A fixed-threshold baseline in the form of OSRL's BEAR-L (osrl/algorithms/bearl.py, the code
behind the paper's BEAR-Lag numbers). The actor is kept on the support of the dataset's actions
by a constraint MMD(pi(s), beta(s)) <= epsilon between its samples and a VAE's of the dataset's
actions, compared before the tanh that puts them in the action box (BEAR's choice: saturated
actions would leave the kernel no gradient); the constraint's weight is tuned by dual ascent on
its log, and reward and cost trade off through the PID multiplier. Critics and targets are
BCQ-Lag's (``ccac.algos.lagrangian``) with the target actor as proposer.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import BEARLagConfig, BEARLagFixedConfig, LOG_MMD_WEIGHT_RANGE
from ccac.algos.lagrangian import (
    FixedThresholdAlgorithm, PIDLagrangian, actor_values, soft_clipped_targets)
from ccac.data.sampling import Batch
from ccac.nets import ActionVAE, LogScalar, SquashedGaussianActor, dual_step, polyak_update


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

    def __init__(self, config: BEARLagConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.vae = ActionVAE(obs_dim, act_dim, (c.vae_hidden_dim, c.vae_hidden_dim)).to(self.device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        critics = self.make_critics(obs_dim + act_dim, c.critics, hidden)
        self.mmd_weight = LogScalar().to(self.device)
        self.nets = {"vae": self.vae, "actor": self.actor, "actor_target": self.actor_target,
                     **critics, "mmd_weight": self.mmd_weight}
        self.optimizers = adam_optimizers({
            "vae": (self.vae, c.vae_lr), "actor": (self.actor, c.actor_lr),
            "critics": ((self.reward_critic, self.cost_critic), c.critic_lr),
            **({"mmd_weight": (self.mmd_weight, c.mmd_weight_lr)}
               if c.mmd_weight_update == "adam" else {})})
        self.pid = PIDLagrangian(c.kp, c.ki, c.kd, rectified_p=c.pid_rectified_p)
        self._targets = [(self.actor_target, self.actor),
                         (self.reward_critic_target, self.reward_critic),
                         (self.cost_critic_target, self.cost_critic)]

    def targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        return soft_clipped_targets(batch, self.actor_target.sample, self.reward_critic_target,
                                    self.cost_critic_target, self.config)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        loss_vae = self.vae.loss(batch.obs, batch.act, c.vae_beta)
        self.step(("vae",), loss_vae)

        y_r, y_c = self.targets(batch)
        sa = torch.cat([batch.obs, batch.act], dim=1)
        q_r, q_c = self.reward_critic(sa), self.cost_critic(sa)
        loss_critics = (q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum()
        self.step(("critics",), loss_critics)

        n, k = len(batch), c.mmd_samples
        s_rep = batch.obs.repeat_interleave(k, dim=0)
        with torch.no_grad():
            behaviour = self.vae.decode_pre_tanh(s_rep).view(n, k, -1)
        u_pi = self.actor.sample_pre_tanh(s_rep).view(n, k, -1)
        mmd = gaussian_mmd(u_pi, behaviour, c.mmd_sigma)
        # OSRL's actor reads the critics at the first of the MMD's samples of each state.
        sa_pi = torch.cat([batch.obs, torch.tanh(u_pi[:, 0])], dim=1)
        q_r_pi, q_c_pi = actor_values(self.reward_critic, self.cost_critic, sa_pi, c)
        multiplier = self.pid.update(q_c_pi.detach().mean().double() - self.cost_threshold)
        if c.mmd_weight_update == "adam":
            with torch.no_grad():
                self.mmd_weight.log_value.clamp_(*LOG_MMD_WEIGHT_RANGE["adam"])
        mmd_weight = self.mmd_weight()
        loss_actor = (-q_r_pi + multiplier * q_c_pi
                      + mmd_weight.detach() * (mmd - c.mmd_threshold)).mean()
        if c.mmd_weight_update == "adam":
            # Dual ascent: the weight grows while the MMD exceeds its threshold.
            loss_mmd_weight = -mmd_weight * (mmd.detach().mean() - c.mmd_threshold)
            self.step(("actor", "mmd_weight"), loss_actor + loss_mmd_weight)
        else:
            self.step(("actor",), loss_actor)
            dual_step(self.mmd_weight.log_value, mmd.detach().mean().double() - c.mmd_threshold,
                      c.mmd_weight_lr, LOG_MMD_WEIGHT_RANGE["step"])

        polyak_update(self._targets, c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critics": loss_critics.detach(),
                "loss_actor": loss_actor.detach(), "mmd": mmd.detach().mean(),
                "mmd_weight": mmd_weight.detach(), "q_cost_pi": q_c_pi.detach().mean(),
                "lagrangian": multiplier}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()


class BEARLagFixed(BEARLag):
    """BEAR-Lag with the consistent cost critic (``osrl_compat: false``)."""

    name = "bear_lag_fixed"
    Config = BEARLagFixedConfig
