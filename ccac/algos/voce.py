"""VOCE: variational optimisation with conservative estimation (Guan et al., NeurIPS 2023).

Read from the authors' torch code (guanjiayi/VOCE: ``safe_rl/policy/voce.py``,
``safe_rl/policy/model/mlp_ac.py``, ``script/config/config_voce.yaml``), whose settings are
the defaults here. A fixed-threshold method: trained for one budget, like BCQ-Lag.

* **Conservative values.** Two heads each for the reward and the cost critic, both read by
  their smaller head; targets bootstrap at an action the current policy samples at s'. Each
  head carries CQL(H)'s importance-sampled term, logsumexp over 10 uniform actions,
  10 policy actions at s and 10 at s' (all scored at s, less their log-densities), minus its
  value at the data's action, weighted by a multiplier tuned by its own Adam against a gap of
  10 (CQL's Lagrange form). The reward critic is pushed down off the data; the cost critic's
  term flips the sign of only the uniform actions (their Q_c is pushed up, the policy's down)
  and its backup runs through episode ends: both as the authors' code has them.
* **E-step.** 32 actions per state from the target actor. With A = Q_r - lambda Q_c (target
  critics), the temperature eta and the multiplier lambda minimise the dual
  ``eta eps + lambda q_thr + mean_s[max_a A + eta log mean_a exp((A - max_a A) / eta)]`` by
  SciPy's SLSQP (10 iterations, bounds [1e-6, 1e5], warm-started from the last solution, both
  starting at 0.1); q_thr is the budget's per-step Q_c threshold. The actions' weights are the
  softmax over a state's actions of A / eta.
* **M-step.** 6 passes of weighted maximum likelihood with MPO's decoupled mean and
  covariance: log N(a; mu, Sigma_target) + log N(a; mu_target, Sigma), a full-covariance
  Gaussian actor (a Cholesky head; the mean a sigmoid scaled to the action box). The authors
  compute the KL trust-region terms but leave them out of the loss; so does this port. The
  actor's gradient norm is clipped to 0.01.
* Polyak averaging (rate 0.005) of both critics and of the actor, whose copy is the E-step's.

Batch 600, actor lr 0.002, critic lr 0.001, gamma 0.99, two hidden layers of 256. The authors
train 3000 epochs of 10 updates: ``default_steps`` = 30 000.

Departures: the networks start from torch's default initialisation (the authors': Xavier-
normal). The actor acts with its mean, as the authors' evaluation does.

A variant beside the method: ``cost_cql: negated`` gives the cost critic CQL(H)'s term of
-Q_c, which raises Q_c at every sampled action (the uniform ones and the policy's) and lowers
it at the data's: the pessimistic cost estimate the paper's "conservative estimation" reads
as, where the authors' code lowers Q_c at the policy's own actions.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import minimize
from torch import nn
from torch.distributions import MultivariateNormal

from ccac.algos.base import adam_optimizers
from ccac.algos.configs import COST_CQL_FORMS, DUAL_BOUNDS, VOCEConfig
from ccac.algos.lagrangian import FixedThresholdAlgorithm
from ccac.data.sampling import Batch
from ccac.nets import LogScalar, mlp, polyak_update


# ---------------------------------------------------------------------------------------------
# The actor


class CholeskyGaussianActor(nn.Module):
    """N(mu(s), L(s) L(s)^T): mu a sigmoid of a head clamped to [-5, 5], scaled to [-1, 1];
    L lower-triangular with a softplus diagonal plus 1e-4 (the authors' head; entries clamped
    to [-5, 20] first)."""

    MEAN_CLAMP, ENTRY_CLAMP, DIAGONAL_FLOOR = 5.0, (-5.0, 20.0), 1e-4

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.act_dim = act_dim
        self.trunk = mlp(obs_dim, hidden[-1], hidden[:-1])
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.cholesky = nn.Linear(hidden[-1], act_dim * (act_dim + 1) // 2)
        rows, cols = torch.tril_indices(act_dim, act_dim)
        self.register_buffer("rows", rows, persistent=False)
        self.register_buffer("cols", cols, persistent=False)
        self.register_buffer("on_diagonal", rows == cols, persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean ``(B, act_dim)`` and the Cholesky factor ``(B, act_dim, act_dim)``."""
        h = torch.relu(self.trunk(obs))
        mean = 2.0 * torch.sigmoid(self.mean(h).clamp(-self.MEAN_CLAMP, self.MEAN_CLAMP)) - 1.0
        entries = self.cholesky(h).clamp(*self.ENTRY_CLAMP)
        entries = torch.where(self.on_diagonal,
                              nn.functional.softplus(entries) + self.DIAGONAL_FLOOR, entries)
        factor = entries.new_zeros(len(obs), self.act_dim, self.act_dim)
        factor[:, self.rows, self.cols] = entries
        return mean, factor

    def sample(self, obs: torch.Tensor, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``samples`` actions per state, state-major ``(B * samples, act_dim)`` (row
        i * samples + j is state i), and their log-densities ``(B, samples)``."""
        mean, factor = self(obs.repeat_interleave(samples, 0))
        dist = MultivariateNormal(mean, scale_tril=factor, validate_args=False)
        actions = dist.sample()
        return actions, dist.log_prob(actions).view(len(obs), samples)


# ---------------------------------------------------------------------------------------------
# Losses (pure functions)


def conservative_gap(q_uniform: torch.Tensor, q_policy: torch.Tensor,
                     log_prob_policy: torch.Tensor, q_data: torch.Tensor, act_dim: int,
                     temperature: float = 1.0, cost: str | None = None) -> torch.Tensor:
    """CQL(H)'s importance-sampled term of one head: the batch mean of
    ``temperature logsumexp([Q(s, a_u) - log p_u, Q(s, a_pi) - log pi(a_pi)] / temperature)``
    less the mean of ``Q(s, a_data)``, with p_u = 0.5^act_dim the uniform density on [-1, 1].
    Descending it lowers Q at the sampled actions and raises it at the data's.

    ``q_uniform`` ``(B, n_u)``, ``q_policy`` / ``log_prob_policy`` ``(B, n_pi)``, ``q_data``
    ``(B,)``. ``cost`` (a cost critic's form; None: a reward critic's):

    * ``"authors"``: VOCE's code flips the uniform terms only, -Q(s, a_u) + log p_u, so
      descending raises Q_c at the uniform actions and still lowers it at the policy's;
    * ``"negated"``: the same term of -Q_c (a cost is a negative reward): every sampled
      action's Q_c is raised and the data's lowered, a pessimistic cost critic."""
    log_uniform = act_dim * math.log(0.5)
    if cost is None:
        uniform, policy, data = q_uniform - log_uniform, q_policy - log_prob_policy, q_data
    elif cost == "authors":
        uniform, policy, data = -q_uniform + log_uniform, q_policy - log_prob_policy, q_data
    elif cost == "negated":
        uniform, policy, data = -q_uniform - log_uniform, -q_policy - log_prob_policy, -q_data
    else:
        raise ValueError(f"cost must be None or one of {COST_CQL_FORMS}, got {cost!r}")
    scores = torch.cat([uniform, policy], 1)
    return (temperature * torch.logsumexp(scores / temperature, 1)).mean() - data.mean()


def e_step_dual(x: np.ndarray, q_reward: np.ndarray, q_cost: np.ndarray, eps: float,
                threshold: float) -> float:
    """The E-step's dual g(eta, lambda) = eta eps + lambda q_thr + mean_s[max_a A
    + eta log mean_a exp((A - max_a A) / eta)] with A = Q_r - lambda Q_c; ``q_*`` ``(K, N)``:
    N actions of each of K states."""
    eta, lam = x
    advantage = q_reward - lam * q_cost
    top = advantage.max(1)
    spread = np.log(np.mean(np.exp((advantage - top[:, None]) / eta), 1))
    return float(eta * eps + lam * threshold + top.mean() + eta * spread.mean())


def solve_e_step(q_reward: np.ndarray, q_cost: np.ndarray, start: tuple[float, float],
                 eps: float, threshold: float, iterations: int) -> tuple[float, float]:
    """(eta, lambda) by SLSQP from ``start``, as the authors run it (tolerances 1e-3)."""
    result = minimize(e_step_dual, np.asarray(start, dtype=np.float64),
                      args=(q_reward.astype(np.float64), q_cost.astype(np.float64), eps,
                            threshold),
                      method="SLSQP", bounds=[DUAL_BOUNDS, DUAL_BOUNDS], tol=1e-3,
                      options={"ftol": 1e-3, "maxiter": iterations})
    eta, lam = (float(v) for v in result.x)
    return eta, lam


def action_weights(q_reward: torch.Tensor, q_cost: torch.Tensor, eta: float,
                   lam: float) -> torch.Tensor:
    """The E-step's non-parametric policy: softmax over each state's actions (axis 0 of
    ``(N, K)``) of (Q_r - lambda Q_c) / eta."""
    return torch.softmax((q_reward - lam * q_cost) / eta, 0)


def decoupled_likelihood(actions: torch.Tensor, weights: torch.Tensor, mean: torch.Tensor,
                         factor: torch.Tensor, target_mean: torch.Tensor,
                         target_factor: torch.Tensor) -> torch.Tensor:
    """MPO's decoupled weighted log-likelihood, mean over ``(N, K)``: the new mean with the
    target covariance plus the target mean with the new covariance, at the E-step's actions
    ``(N, K, act_dim)``."""
    with_new_mean = MultivariateNormal(mean, scale_tril=target_factor,
                                       validate_args=False).log_prob(actions)
    with_new_cov = MultivariateNormal(target_mean, scale_tril=factor,
                                      validate_args=False).log_prob(actions)
    return (weights * (with_new_mean + with_new_cov)).mean()


# ---------------------------------------------------------------------------------------------


class VOCE(FixedThresholdAlgorithm):
    name = "voce"
    Config = VOCEConfig

    def __init__(self, config: VOCEConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.actor = CholeskyGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.actor_target = CholeskyGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.actor_target.requires_grad_(False)
        critics = self.make_critics(obs_dim + act_dim, c.critics, hidden)
        # CQL's multipliers, both starting at 1 (the authors' log 0)
        self.reward_cql_weight = LogScalar().to(self.device)
        self.cost_cql_weight = LogScalar().to(self.device)
        self.nets = {"actor": self.actor, "actor_target": self.actor_target, **critics,
                     "reward_cql_weight": self.reward_cql_weight,
                     "cost_cql_weight": self.cost_cql_weight}
        self.optimizers = adam_optimizers({
            "actor": (self.actor, c.actor_lr), "reward_critic": (self.reward_critic, c.critic_lr),
            "cost_critic": (self.cost_critic, c.critic_lr),
            "cql_weights": ((self.reward_cql_weight, self.cost_cql_weight), c.critic_lr)})
        self.eta = self.lam = c.dual_init

    def extra_state(self) -> dict:
        return {"eta": self.eta, "lambda": self.lam}

    def load_extra_state(self, state: dict) -> None:
        self.eta = float(state.get("eta", self.config.dual_init))
        self.lam = float(state.get("lambda", self.config.dual_init))

    # -- critics ---------------------------------------------------------------------------------
    def _critic_loss(self, critic, target_critic, batch: Batch, signal: torch.Tensor,
                     not_done: torch.Tensor | float, cql_weight: LogScalar, cost: str | None):
        """One critic's TD loss plus its weighted conservative term, and the multiplier's
        loss (ascending while the term exceeds the target gap); the gaps for the log."""
        c = self.config
        n, k = len(batch), c.cql_samples
        with torch.no_grad():
            next_a, _ = self.actor.sample(batch.next_obs, 1)
            next_q = target_critic(torch.cat([batch.next_obs, next_a], 1)).min(0).values
            target = signal + c.gamma * not_done * next_q
            uniform_a = torch.empty(n * k, self.act_dim, device=self.device).uniform_(-1, 1)
            policy_a, log_prob = self.actor.sample(batch.obs, k)
            # The authors score the actions drawn at s' at s as well (CQL's code does so).
            next_policy_a, next_log_prob = self.actor.sample(batch.next_obs, k)
        s_rep = batch.obs.repeat_interleave(k, 0)
        q_all = critic(torch.cat([
            torch.cat([batch.obs, batch.act], 1),
            torch.cat([s_rep, uniform_a], 1),
            torch.cat([s_rep, next_policy_a], 1),
            torch.cat([s_rep, policy_a], 1)]))  # (E, n + 3 n k)
        q_data = q_all[:, :n]
        q_uniform, q_next_policy, q_policy = (part.reshape(-1, n, k)
                                              for part in q_all[:, n:].chunk(3, dim=1))
        log_prob_policy = torch.cat([next_log_prob, log_prob], 1)
        gaps = torch.stack([
            conservative_gap(q_uniform[e], torch.cat([q_next_policy[e], q_policy[e]], 1),
                             log_prob_policy, q_data[e], self.act_dim, c.cql_temperature, cost)
            for e in range(c.critics)])
        weight = cql_weight().clamp(0.0, 1e6)
        penalty = c.cql_weight * gaps - c.cql_target_gap
        loss = (q_data - target).pow(2).mean(1).sum() + weight.detach() * penalty.sum()
        loss_weight = -weight * penalty.detach().mean()
        return loss, loss_weight, gaps.detach().mean()

    # -- the update --------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One step. The E-step's dual is solved by SciPy's SLSQP on the host, as the authors
        do, so unlike the other algorithms VOCE waits for the device once per update."""
        c = self.config
        threshold = self.cost_threshold
        not_done = 1.0 - batch.done
        loss_reward, weight_reward, gap_reward = self._critic_loss(
            self.reward_critic, self.reward_critic_target, batch, batch.reward, not_done,
            self.reward_cql_weight, cost=None)
        loss_cost, weight_cost, gap_cost = self._critic_loss(
            self.cost_critic, self.cost_critic_target, batch, batch.cost, 1.0, self.cost_cql_weight,
            cost=c.cost_cql)
        self.step(("reward_critic", "cost_critic", "cql_weights"),
                  loss_reward + loss_cost + weight_reward + weight_cost)

        # E-step: weights on the target actor's actions
        n, k = c.action_samples, len(batch)
        with torch.no_grad():
            target_mean, target_factor = self.actor_target(batch.obs)
            actions = MultivariateNormal(target_mean, scale_tril=target_factor,
                                         validate_args=False).sample((n,))
            sa = torch.cat([batch.obs.expand(n, -1, -1), actions], 2).reshape(n * k, -1)
            q_r = self.reward_critic_target(sa).min(0).values.view(n, k)
            q_c = self.cost_critic_target(sa).min(0).values.view(n, k)
        self.eta, self.lam = solve_e_step(q_r.T.cpu().numpy(), q_c.T.cpu().numpy(),
                                          (self.eta, self.lam), c.dual_constraint, threshold,
                                          c.dual_iterations)
        weights = action_weights(q_r, q_c, self.eta, self.lam)

        # M-step
        optimizer = self.optimizers["actor"]
        for _ in range(c.mstep_iterations):
            mean, factor = self.actor(batch.obs)
            loss_actor = -decoupled_likelihood(actions, weights, mean, factor, target_mean,
                                               target_factor)
            optimizer.zero_grad(set_to_none=True)
            loss_actor.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), c.actor_grad_clip)
            optimizer.step()

        polyak_update([(self.reward_critic_target, self.reward_critic),
                       (self.cost_critic_target, self.cost_critic),
                       (self.actor_target, self.actor)], c.tau)
        q_c_weighted = (weights * q_c).sum(0).mean()
        return {"loss_reward_critic": loss_reward.detach(), "loss_cost_critic": loss_cost.detach(),
                "loss_actor": loss_actor.detach(), "cql_gap_reward": gap_reward,
                "cql_gap_cost": gap_cost, "cql_weight_reward": self.reward_cql_weight().detach(),
                "cql_weight_cost": self.cost_cql_weight().detach(),
                "eta": torch.tensor(self.eta, dtype=torch.float64),
                "lambda": torch.tensor(self.lam, dtype=torch.float64),
                "q_cost_e_step": q_c_weighted,
                "q_threshold": torch.tensor(threshold, dtype=torch.float64)}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        mean, _ = self.actor(self.as_tensor(obs))
        return mean.cpu().numpy().astype(np.float32)
