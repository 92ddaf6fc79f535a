"""COptiDICE: offline constrained RL by stationary-distribution correction, as OSRL runs it.

A fixed-threshold baseline. Instead of a Q function it learns the ratio w(s, a) = d_pi / d_D of
the optimal policy's discounted state-action distribution to the dataset's, from the dual of a
linear program regularised by a soft-chi^2 f-divergence:

    min_nu  (1 - gamma) E_s0[nu(s0)] + E_D[w(e) e - alpha f(w(e))],
    e = r - lambda c + gamma nu(s') - nu(s),   w(e) = max(0, (f')^-1(e / alpha)).

The policy's cost is judged under the worst distribution within a KL ball of radius epsilon
around the data's (COptiDICE's conservative variant): with
l = (1 - gamma) chi(s0) + w (c + gamma chi(s') - chi(s)) the tilted weights
q = B softmax(l / tau) give that distribution, chi minimises E[q l], tau moves q's KL towards
epsilon, and lambda rises while E[q w c] exceeds the threshold. The policy is extracted by
w-weighted behaviour cloning, its states and actions seen with Gaussian noise of 0.1 times the
data's standard deviation per dimension.

Every step is OSRL's (osrl/algorithms/coptidice.py, the code behind the paper's numbers):
nu and chi are each the minimum of ``value_members`` networks; E_s0[nu(s0)] is estimated from
the batch's own first transitions, weighted by the inverse of their share in the data;
lambda and tau are softplus(raw) with raw starting at 1; chi's loss differentiates through the
softmax weights too; the four steps (chi, tau, nu, lambda) share one batch, and the actor's
weights are recomputed with the stepped nu. Its two departures from the method, kept by
``osrl_compat: true`` (the default) and corrected by ``coptidice_fixed``:

- the threshold: OSRL compares E[q w c], a per-step cost (at most 1 with 0/1 costs), with the
  Q threshold of ``ccac.algos.lagrangian``, the scale of a discounted sum (3.2 at budget 5 on
  a 100-step task), so the constraint never binds and lambda only falls; the fix multiplies
  the threshold by (1 - gamma), the normalised distribution's units;
- the behaviour cloning: OSRL scores the data's action a itself under the pre-tanh Gaussian
  N(u; mean, std) of a policy that acts tanh(u); the fix scores it by the squashed policy's
  likelihood, at u = atanh(a) with the change of variables.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import COptiDICEConfig, COptiDICEFixedConfig
from ccac.algos.lagrangian import FixedThresholdAlgorithm
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import EnsembleCritic, SoftplusScalar, SquashedGaussianActor


def soft_chi2(x: torch.Tensor) -> torch.Tensor:
    """f(x) = x log x - x + 1 for x < 1, (x - 1)^2 / 2 for x >= 1 (continuous at 1)."""
    small = x * (torch.log(x + 1e-10) - 1.0) + 1.0
    return torch.where(x < 1.0, small, 0.5 * (x - 1.0).pow(2))


def soft_chi2_ratio(e_over_alpha: torch.Tensor) -> torch.Tensor:
    """w = max(0, (f')^-1(y)) with f'(x) = log x below 1 and x - 1 above: exp(y) for y < 0,
    y + 1 otherwise (always > 0, so the max is implicit)."""
    y = e_over_alpha
    return torch.where(y < 0.0, torch.exp(y.clamp(max=0.0)), y + 1.0)


def nu_loss(nu_init: torch.Tensor, e: torch.Tensor, w: torch.Tensor, alpha: float,
            gamma: float) -> torch.Tensor:
    """(1 - gamma) E[nu(s0)] + E[w e - alpha f(w)]; ``nu_init`` is the per-row estimate of
    nu(s0) (zero off the first transitions)."""
    return (1.0 - gamma) * nu_init.mean() + (w * e - alpha * soft_chi2(w)).mean()


def tilted_weights(ell: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """q = B softmax(l / tau), the batch's weights under the worst distribution of temperature
    tau, and KL(q || uniform) = E[q log q - q + 1]."""
    logits = ell / tau
    weights = torch.softmax(logits, dim=0) * ell.numel()
    log_weights = torch.log_softmax(logits, dim=0) + math.log(ell.numel())
    return weights, (weights * log_weights - weights + 1.0).mean()


class COptiDICE(FixedThresholdAlgorithm):
    name = "coptidice"
    Config = COptiDICEConfig

    def __init__(self, config: COptiDICEConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.nu = EnsembleCritic(obs_dim, c.value_members, hidden, positive=False).to(self.device)
        self.chi = EnsembleCritic(obs_dim, c.value_members, hidden, positive=False).to(self.device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.lagrangian = SoftplusScalar().to(self.device)
        self.tau = SoftplusScalar().to(self.device)
        self.nets = {"nu": self.nu, "chi": self.chi, "actor": self.actor,
                     "lagrangian": self.lagrangian, "tau": self.tau}
        self.optimizers = adam_optimizers({name: (net, c.lr) for name, net in self.nets.items()})
        self.first_share: float | None = None
        self.obs_std: torch.Tensor | None = None
        self.act_std: torch.Tensor | None = None

    @property
    def cost_limit(self) -> float:
        """The threshold E[q w c] is held to (OSRL's: the Q threshold itself)."""
        if self.config.osrl_compat:
            return self.cost_threshold
        return (1.0 - self.config.gamma) * self.cost_threshold

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        data = super().prepare_data(data, source)
        self.first_share = len(data.episode_starts()) / len(data)
        self.obs_std = torch.as_tensor(data.observations.std(0), device=self.device)
        self.act_std = torch.as_tensor(data.actions.std(0), device=self.device)
        return data

    def ratio(self, batch: Batch, lam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(nu(s), e) and w(e) at the given lambda; nu is its members' minimum."""
        c = self.config
        nu_s, nu_next = (self.nu(x).min(0).values for x in (batch.obs, batch.next_obs))
        e = (c.reward_scale * batch.reward - lam * batch.cost
             + c.gamma * (1.0 - batch.done) * nu_next - nu_s)
        return nu_s, e, soft_chi2_ratio(e / c.alpha)

    def bc_log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if self.config.osrl_compat:
            return self.actor.pre_tanh_log_prob(obs, act)
        return self.actor.log_prob(obs, act)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        if self.first_share is None:
            raise RuntimeError("call prepare_data before update (it sets the initial share)")
        lam = self.lagrangian()
        nu_s, e, w = self.ratio(batch, lam.detach())
        w_fixed = w.detach()
        init_weight = batch.first / self.first_share  # E[nu(s0)] from the batch's first rows

        # The worst distribution near the data's, and chi and tau on it.
        tau = self.tau()
        chi_s, chi_next = (self.chi(x).min(0).values for x in (batch.obs, batch.next_obs))
        ell = ((1.0 - c.gamma) * chi_s * init_weight
               + w_fixed * (batch.cost + c.gamma * (1.0 - batch.done) * chi_next - chi_s))
        weights, kl = tilted_weights(ell, tau.detach())
        cost_estimate = (weights * w_fixed * batch.cost).mean().detach()
        loss_chi = (weights * ell).mean()
        loss_tau = tau * (c.cost_ub_epsilon - kl.detach())
        loss_nu = nu_loss(nu_s * init_weight, e, w, c.alpha, c.gamma)
        # lambda rises while the policy's cost under that distribution exceeds the threshold.
        loss_lagrangian = lam * (self.cost_limit - cost_estimate)
        # Disjoint parameters, every cross term detached: one pass is OSRL's four steps.
        self.step(("chi", "tau", "nu", "lagrangian"),
                  loss_chi + loss_tau + loss_nu + loss_lagrangian)

        noisy_obs = batch.obs + c.bc_noise * self.obs_std * torch.randn_like(batch.obs)
        noisy_act = batch.act + c.bc_noise * self.act_std * torch.randn_like(batch.act)
        with torch.no_grad():  # the weights of the stepped nu, at the same lambda
            w_policy = self.ratio(batch, lam.detach())[2]
        loss_policy = -(w_policy * self.bc_log_prob(noisy_obs, noisy_act)).mean()
        self.step("actor", loss_policy)
        return {"loss_nu": loss_nu.detach(), "loss_chi": loss_chi.detach(),
                "loss_policy": loss_policy.detach(), "cost_estimate": cost_estimate,
                "kl": kl.detach(), "lagrangian": lam.detach(), "tau": tau.detach(),
                "w_mean": w_fixed.mean(), "w_max": w_fixed.max()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()


class COptiDICEFixed(COptiDICE):
    """COptiDICE with the threshold in its cost estimate's units and the squashed policy's
    likelihood in the behaviour cloning (``osrl_compat: false``)."""

    name = "coptidice_fixed"
    Config = COptiDICEFixedConfig
