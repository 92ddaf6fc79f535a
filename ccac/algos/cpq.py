"""CPQ: constraints penalised Q-learning.

A fixed-threshold baseline in the form of OSRL's CPQ (osrl/algorithms/cpq.py, the code behind
the paper's CPQ numbers). Of the ``samples`` actions the policy draws per state, those a VAE of
the dataset's actions finds least likely (VAE KL above the 0.75 quantile over all of the
batch's draws, so a quarter of them) are treated as unsafe: the cost critic is pushed up on
them, ``w (Q_c(OOD) - 1.5 threshold)``, with a weight w tuned by a plain dual step until their
Q_c reaches 1.5 times the threshold. The reward critic bootstraps only through next actions
whose Q_c is within the threshold, and the actor maximises Q_r where Q_c is within it.

``osrl_compat: true`` (the default) is OSRL's code where it departs from CPQ's paper: the OOD
term read from the target cost critic under no gradient (so the cost critic gets no OOD push at
all and w is only logged), a cost backup that does not stop at episode ends, and the least cost
network; ``cpq_fixed`` (``osrl_compat: false``) pushes the online critic, stops the backup and
reads the largest. OSRL draws the OOD actions before the policy's tanh; ours scores
the actions the policy takes.
"""

from __future__ import annotations


import numpy as np
import torch

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import CPQConfig, CPQFixedConfig
from ccac.algos.lagrangian import FixedThresholdAlgorithm, cost_member
from ccac.data.sampling import Batch
from ccac.nets import ActionVAE, LogScalar, SquashedGaussianActor, dual_step, polyak_update

LOG_OOD_WEIGHT_RANGE = (-5.0, 5.0)


def ood_mask(kl_policy: torch.Tensor, quantile: float) -> torch.Tensor:
    """True where a policy action's VAE KL reaches the given quantile of all of them."""
    return kl_policy >= torch.quantile(kl_policy, quantile)


def ood_cost_value(q_cost: torch.Tensor, ood: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of each state's mean over its sampled actions of Q_c where OOD and
    0 elsewhere (OSRL's qc_ood.mean()): ``q_cost``, ``ood`` (samples, B)."""
    return torch.where(ood, q_cost, 0.0).mean()


def safe_mask(q_cost: torch.Tensor, threshold: float) -> torch.Tensor:
    """1.0 where Q_c is within the threshold, else 0.0 (CPQ's masked reward backup)."""
    return (q_cost <= threshold).to(q_cost.dtype)


class CPQ(FixedThresholdAlgorithm):
    name = "cpq"
    Config = CPQConfig

    def __init__(self, config: CPQConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.vae = ActionVAE(obs_dim, act_dim, (c.vae_hidden_dim, c.vae_hidden_dim)).to(self.device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        critics = self.make_critics(obs_dim + act_dim, c.critics, hidden)
        self.entropy = LogScalar().to(self.device)
        self.ood_weight = LogScalar().to(self.device)
        self.target_entropy = -float(act_dim)
        self.nets = {"vae": self.vae, "actor": self.actor, **critics, "entropy": self.entropy,
                     "ood_weight": self.ood_weight}
        self.optimizers = adam_optimizers({
            "vae": (self.vae, c.vae_lr), "actor": (self.actor, c.actor_lr),
            "critics": ((self.reward_critic, self.cost_critic), c.critic_lr),
            **({"entropy": (self.entropy, c.alpha_lr)} if c.entropy else {})})

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        threshold = self.cost_threshold
        ood_threshold = c.ood_threshold_scale * threshold
        loss_vae = self.vae.loss(batch.obs, batch.act, c.vae_beta)
        self.step(("vae",), loss_vae)

        entropy = self.entropy().detach() if c.entropy else 0.0
        with torch.no_grad():
            next_a, next_log_prob = self.actor(batch.next_obs)
            next_sa = torch.cat([batch.next_obs, next_a], 1)
            next_q_c = cost_member(self.cost_critic_target(next_sa), c.osrl_compat)
            next_q_r = self.reward_critic_target(next_sa).min(0).values
            not_done = 1.0 - batch.done
            y_r = c.reward_scale * batch.reward + c.gamma * not_done * safe_mask(
                next_q_c, threshold) * (next_q_r - entropy * next_log_prob)
            cost_not_done = 1.0 if c.osrl_compat else not_done
            y_c = batch.cost + c.gamma * cost_not_done * next_q_c
            n, k = len(batch), c.samples
            s_rep = batch.obs.repeat(k, 1)  # (samples * B, obs): row j * B + i is state i
            policy_a = self.actor.sample(s_rep)
            ood = ood_mask(self.vae.kl(s_rep, policy_a), c.ood_quantile).view(k, n)
        sa = torch.cat([batch.obs, batch.act], 1)
        sa_ood = torch.cat([s_rep, policy_a], 1)
        q_r = self.reward_critic(sa)
        if c.osrl_compat:
            q_c = self.cost_critic(sa)
            with torch.no_grad():
                q_c_ood = self.cost_critic_target(sa_ood).min(0).values.view(k, n)
        else:
            q_c_all = self.cost_critic(torch.cat([sa, sa_ood]))
            q_c, q_c_ood = q_c_all[:, :n], q_c_all[:, n:].min(0).values.view(k, n)
        ood_q = ood_cost_value(q_c_ood, ood)
        ood_weight = self.ood_weight().detach()
        loss_critics = ((q_r - y_r).pow(2).mean(1).sum() + (q_c - y_c).pow(2).mean(1).sum()
                        - ood_weight * (ood_q - ood_threshold))
        self.step(("critics",), loss_critics)
        # OSRL's dual step: w grows while the OOD actions' Q_c is below 1.5 x the threshold.
        dual_step(self.ood_weight.log_value, ood_threshold - ood_q.detach().double(), c.alpha_lr,
                  LOG_OOD_WEIGHT_RANGE)

        a_pi, log_prob = self.actor(batch.obs)
        sa_pi = torch.cat([batch.obs, a_pi], 1)
        q_r_pi = self.reward_critic(sa_pi, detach_params=True).min(0).values
        with torch.no_grad():
            safe = safe_mask(cost_member(self.cost_critic(sa_pi), c.osrl_compat), threshold)
        loss_actor = (entropy * log_prob - safe * q_r_pi).mean()
        if c.entropy:
            loss_entropy = -(self.entropy.log_value
                             * (log_prob.detach() + self.target_entropy)).mean()
            self.step(("actor", "entropy"), loss_actor + loss_entropy)
        else:
            self.step(("actor",), loss_actor)

        polyak_update([(self.reward_critic_target, self.reward_critic),
                       (self.cost_critic_target, self.cost_critic)], c.tau)
        return {"loss_vae": loss_vae.detach(), "loss_critics": loss_critics.detach(),
                "loss_actor": loss_actor.detach(), "ood_share": ood.float().mean(),
                "ood_q_cost": ood_q.detach(), "ood_weight": self.ood_weight().detach(),
                "safe_share": safe.mean(), "q_reward_pi": q_r_pi.detach().mean()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()


class CPQFixed(CPQ):
    """CPQ as its paper defines it where OSRL's code departs (``osrl_compat: false``)."""

    name = "cpq_fixed"
    Config = CPQFixedConfig
