"""COptiDICE: offline constrained RL by stationary-distribution correction.

A fixed-threshold baseline. Instead of a Q function it learns the ratio w(s, a) = d_pi / d_D of
the optimal policy's discounted state-action distribution to the dataset's, from the dual of a
linear program regularised by a soft-chi^2 f-divergence:

    min_nu  (1 - gamma) E_s0[nu(s0)] + E_D[w(e) e - alpha f(w(e))],
    e = r - lambda c + gamma nu(s') - nu(s),   w(e) = max(0, (f')^-1(e / alpha)).

The cost constraint E_{d_pi}[c] <= c_hat is judged by an upper bound on that estimate
(COptiDICE's conservative variant): tau log E_D[exp(l_chi / tau)] + tau epsilon with
l_chi = (1 - gamma) chi(s0) + w (c + gamma chi(s') - chi(s)), minimised over chi and tau; lambda
rises while the bound exceeds c_hat. The policy is extracted by w-weighted behaviour cloning.
c_hat is the per-step Q threshold of ``ccac.algos.lagrangian`` times (1 - gamma), since the
distribution is normalised. As in OSRL's COptiDICE (osrl/algorithms/coptidice.py, the code
behind the paper's numbers), alpha is 0.5 and the behaviour cloning sees its states and actions
with Gaussian noise of 0.1 times the dataset's standard deviation per dimension.

``osrl_compat: true`` (the default; ``coptidice_fixed`` converts the units) compares the bound
with the undiscounted-scale threshold itself, as OSRL's code does: the bound estimates a per-step cost rate (at most 1 with 0/1 costs) and the
threshold is on the scale of a discounted sum (3.2 at budget 5 on a 100-step task), so the
constraint never binds and lambda decays to its floor.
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
from ccac.nets import LogScalar, SquashedGaussianActor, mlp

LOG_SCALAR_MIN, LOG_SCALAR_MAX = -10.0, 5.0


def soft_chi2(x: torch.Tensor) -> torch.Tensor:
    """f(x) = x log x - x + 1 for x < 1, (x - 1)^2 / 2 for x >= 1 (continuous at 1)."""
    small = x * torch.log(x.clamp(min=1e-10)) - x + 1.0
    return torch.where(x < 1.0, small, 0.5 * (x - 1.0).pow(2))


def soft_chi2_ratio(e_over_alpha: torch.Tensor) -> torch.Tensor:
    """w = max(0, (f')^-1(y)) with f'(x) = log x below 1 and x - 1 above: exp(y) for y < 0,
    y + 1 otherwise (always > 0, so the max is implicit)."""
    y = e_over_alpha
    return torch.where(y < 0.0, torch.exp(y.clamp(max=0.0)), y + 1.0)


def nu_loss(nu_init: torch.Tensor, e: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """(1 - gamma) E[nu(s0)] + E[w(e) e - alpha f(w(e))]."""
    w = soft_chi2_ratio(e / alpha)
    return (1.0 - gamma) * nu_init.mean() + (w * e - alpha * soft_chi2(w)).mean()


def log_mean_exp(x: torch.Tensor) -> torch.Tensor:
    return torch.logsumexp(x, dim=0) - math.log(x.numel())


class COptiDICE(FixedThresholdAlgorithm):
    name = "coptidice"
    Config = COptiDICEConfig

    def __init__(self, config: COptiDICEConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.nu = mlp(obs_dim, 1, hidden).to(self.device)
        self.chi = mlp(obs_dim, 1, hidden).to(self.device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.lagrangian = LogScalar().to(self.device)
        self.tau = LogScalar().to(self.device)
        self.nets = {"nu": self.nu, "chi": self.chi, "actor": self.actor,
                     "lagrangian": self.lagrangian, "tau": self.tau}
        self.optimizers = adam_optimizers({name: (net, c.lr) for name, net in self.nets.items()})
        self.initial_obs: torch.Tensor | None = None
        self.obs_std: torch.Tensor | None = None
        self.act_std: torch.Tensor | None = None

    @property
    def cost_limit(self) -> float:
        """c_hat: the Q threshold in the normalised distribution's units (OSRL: unscaled)."""
        if self.config.osrl_compat:
            return self.cost_threshold
        return (1.0 - self.config.gamma) * self.cost_threshold

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        data = super().prepare_data(data, source)
        self.initial_obs = torch.as_tensor(data.observations[data.episode_starts()],
                                           device=self.device)
        self.obs_std = torch.as_tensor(data.observations.std(0), device=self.device)
        self.act_std = torch.as_tensor(data.actions.std(0), device=self.device)
        return data

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        if self.initial_obs is None:
            raise RuntimeError("call prepare_data before update (it sets the initial states)")
        s0 = self.initial_obs[torch.randint(len(self.initial_obs), (len(batch),),
                                            device=self.device)]
        not_done = 1.0 - batch.done
        with torch.no_grad():  # keep exp(log_value) finite and the bound's softmax tame
            self.lagrangian.log_value.clamp_(LOG_SCALAR_MIN, LOG_SCALAR_MAX)
            self.tau.log_value.clamp_(LOG_SCALAR_MIN, LOG_SCALAR_MAX)
        lam = self.lagrangian().detach()

        nu_s, nu_next, nu_s0 = (self.nu(x).squeeze(-1)
                                for x in (batch.obs, batch.next_obs, s0))
        e = (c.reward_scale * batch.reward - lam * batch.cost + c.gamma * not_done * nu_next
             - nu_s)
        loss_nu = nu_loss(nu_s0, e, c.alpha, c.gamma)
        w = soft_chi2_ratio(e.detach() / c.alpha)

        chi_s, chi_next, chi_s0 = (self.chi(x).squeeze(-1)
                                   for x in (batch.obs, batch.next_obs, s0))
        ell = (1.0 - c.gamma) * chi_s0 + w * (batch.cost + c.gamma * not_done * chi_next - chi_s)
        tau = self.tau()
        loss_chi = tau.detach() * log_mean_exp(ell / tau.detach())
        cost_ub_of_tau = tau * log_mean_exp(ell.detach() / tau) + tau * c.cost_ub_epsilon
        cost_ub = cost_ub_of_tau.detach()
        # lambda rises while the upper bound on the policy's cost exceeds c_hat.
        loss_lagrangian = self.lagrangian() * (self.cost_limit - cost_ub)
        noisy_obs = batch.obs + c.bc_noise * self.obs_std * torch.randn_like(batch.obs)
        noisy_act = batch.act + c.bc_noise * self.act_std * torch.randn_like(batch.act)
        loss_policy = -(w * self.actor.log_prob(noisy_obs, noisy_act)).mean()
        self.step(tuple(self.optimizers),
                  loss_nu + loss_chi + cost_ub_of_tau + loss_lagrangian + loss_policy)
        return {"loss_nu": loss_nu.detach(), "loss_policy": loss_policy.detach(),
                "cost_ub": cost_ub, "lagrangian": lam, "w_mean": w.mean(),
                "w_max": w.max()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.actor.sample(self.as_tensor(obs), deterministic=True).cpu().numpy()


class COptiDICEFixed(COptiDICE):
    """COptiDICE with its threshold in its cost estimate's units (``osrl_compat: false``)."""

    name = "coptidice_fixed"
    Config = COptiDICEFixedConfig
