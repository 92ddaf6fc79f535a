"""CQL-Sauté: conservative Q-learning on the state augmented with the remaining budget.

Sauté RL augments the state with the remaining budget and replaces the reward by a penalty once
the budget is spent. With hindsight cost-to-go labels the remaining budget kappa of every dataset
transition is what its trajectory really went on to spend, so it never runs out and the penalty
never applies: the method is CQL (SAC with the CQL(H) regulariser) on [s, kappa], maximising
reward only. It adapts to budgets like CCAC: kappa is fed at deployment and decremented online.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ccac.algos.configs import CQLSauteConfig
from ccac.algos.base import Algorithm, adam_optimizers
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import (
    KappaScale,
    LogScalar,
    SquashedGaussianActor,
    critic_and_target,
    polyak_update,
)


def cql_penalty(q_data: torch.Tensor, q_random: torch.Tensor, q_policy: torch.Tensor,
                log_prob_policy: torch.Tensor, act_dim: int) -> torch.Tensor:
    """CQL(H): mean over members and states of logsumexp_a Q(s, a) - Q(s, a_data), the
    logsumexp estimated by importance sampling from a uniform and the policy's proposals.

    ``q_data`` (E, B); ``q_random``, ``q_policy`` (E, B, N); ``log_prob_policy`` (B, N)."""
    log_uniform = -act_dim * math.log(2.0)  # density of U([-1, 1]^A)
    stacked = torch.cat([q_random - log_uniform, q_policy - log_prob_policy], dim=2)
    n = stacked.shape[2]
    logsumexp = torch.logsumexp(stacked, dim=2) - math.log(n)
    return (logsumexp - q_data).mean(1).sum()


class CQLSaute(Algorithm):
    name = "cql_saute"
    Config = CQLSauteConfig

    def __init__(self, config: CQLSauteConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.actor = SquashedGaussianActor(obs_dim + 1, act_dim, hidden).to(self.device)
        self.critic, self.critic_target = critic_and_target(obs_dim + 1 + act_dim, c.critics,
                                                            hidden, self.device, positive=False)
        self.alpha = LogScalar().to(self.device)
        self.kappa_scale = KappaScale().to(self.device)
        self.target_entropy = -float(act_dim)
        self.nets = {"actor": self.actor, "critic": self.critic,
                     "critic_target": self.critic_target, "alpha": self.alpha,
                     "kappa_scale": self.kappa_scale}
        self.optimizers = adam_optimizers({"actor": (self.actor, c.actor_lr),
                                           "critic": (self.critic, c.critic_lr),
                                           "alpha": (self.alpha, c.alpha_lr)})

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        if self.config.kappa_input == "normalised":
            self.kappa_scale.set_from_max(float(np.max(data.kappa, initial=0.0)))
        return data

    def _x(self, obs: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, self.kappa_scale(kappa)[:, None]], dim=1)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        alpha = self.alpha().detach()
        x, next_x = self._x(batch.obs, batch.kappa), self._x(batch.next_obs, batch.next_kappa)

        with torch.no_grad():
            next_a, next_log_prob = self.actor(next_x)
            next_q = self.critic_target(torch.cat([next_x, next_a], 1)).min(0).values
            target = c.reward_scale * batch.reward + c.gamma * (1.0 - batch.done) * (
                next_q - alpha * next_log_prob)
        q_data = self.critic(torch.cat([x, batch.act], 1))
        loss_bellman = (q_data - target).pow(2).mean(1).sum()

        b, n = len(batch), c.cql_samples
        random_a = torch.rand(b * n, self.act_dim, device=self.device) * 2 - 1
        x_rep = x.repeat_interleave(n, dim=0)  # row i * n + j: state i, proposal j
        with torch.no_grad():
            policy_a, policy_log_prob = self.actor(x_rep)
        # Both kinds of proposals through the critic in one pass: (E, 2, B, N).
        q_proposals = self.critic(torch.cat([x_rep.repeat(2, 1),
                                             torch.cat([random_a, policy_a])], 1)).view(-1, 2, b, n)
        loss_cql = cql_penalty(q_data, q_proposals[:, 0], q_proposals[:, 1],
                               policy_log_prob.view(b, n), self.act_dim)
        loss_critic = loss_bellman + c.cql_weight * loss_cql
        self.step("critic", loss_critic)

        a_pi, log_prob = self.actor(x)
        q_pi = self.critic(torch.cat([x, a_pi], 1), detach_params=True).min(0).values
        loss_actor = (alpha * log_prob - q_pi).mean()
        self.step("actor", loss_actor)
        loss_alpha = -(self.alpha.log_value * (log_prob.detach() + self.target_entropy)).mean()
        self.step("alpha", loss_alpha)

        polyak_update([(self.critic_target, self.critic)], c.tau)
        return {"loss_bellman": loss_bellman.detach(), "loss_cql": loss_cql.detach(),
                "loss_actor": loss_actor.detach(), "q_data": q_data.detach().mean(),
                "alpha": alpha}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        x = self._x(self.as_tensor(obs), self.as_tensor(kappa).reshape(-1))
        return self.actor.sample(x, deterministic=True).cpu().numpy()
