"""TREBI: real-time budget constraints by trajectory diffusion (Lin et al., ICML 2023).

Read from the authors' fork of Diffuser (qianlin04/Safe-offline-RL-with-diffusion-model:
``config/locomotion.py``, ``diffuser/models/{diffusion,temporal,helpers}.py``,
``diffuser/datasets/sequence.py``, ``diffuser/sampling/{functions,guides,policies}.py``,
``scripts/plan_cost_guided.py`` and the shell scripts that run it), whose settings are the
defaults here:

* **Trajectory model.** Windows of 32 steps of [action, state], each dimension normalised to
  zero mean and unit variance over the dataset, starting at any step up to T - 32 (Diffuser's
  ``max_path_length`` is the episode length T: the task's horizon here), padded with zero
  rows past an episode that ended early. A temporal U-Net (``ccac.diffusion.TemporalUnet``, channels 32/64/128/256)
  predicts the clean window from a noisy one (20 steps of Diffuser's cosine schedule), the
  first state held at its clean value in both; the loss is the squared error, weighted 10 on
  the first action.
* **Values.** A reward and a cost value network (``TrajectoryValue``) regress, from noisy
  windows, the discounted sums (gamma 0.99) of reward and cost from the window's first step
  to its episode's end, with -100 on the reward and +100 on the cost of a step that ended its
  episode by termination.
* **Training.** Adam 2e-4, 32 windows with gradients accumulated over 2 (one step on 64
  here), EMA copies (decay 0.995, every 10 steps, a plain copy for the first 2000) that plan.
  The authors train the three models apart, 1e6 diffusion and 2e5 value steps; here one
  ``update`` is a diffusion step, and every 5th also a step of each value network, so the
  reference length (1e6 updates) keeps their ratio.
* **Planning**, at every environment step from scratch: 64 windows start as noise with the
  current state written into their first step; at each denoising step, twice, the window
  moves by 0.1 x the posterior variance x (grad V_r - 30 exp(clamp((V_c - b) / b, 0, 1))
  grad V_c for windows whose V_c exceeds b), no guidance in the last 2 steps. The window of
  highest V_r among those within b (of least V_c when none is) gives the first action.
* **The budget.** b_t = (B - sum_{k<t} gamma^k c_k) / gamma^t, the discounted budget still
  unspent, seen from step t. The authors' script turns an undiscounted budget kappa into B
  over a fixed length T as kappa (1 - gamma^T) / ((1 - gamma) T) (``test_cost_with_fixed_length``;
  their discounted budget tables are not in the repository); so does this port, with T the
  task's horizon. When the rollout changes the budget mid-episode, B follows the new total
  (one below the cost already spent reads as that spending: nothing left).
  So TREBI follows a budget given at deployment (budget-adaptive, stateful).

Departures: the value networks train on the diffusion model's batches (fresh noise), not on
their own; planned actions are clipped to the action box; a threshold b within 1e-6 of 0 is
taken as 1e-6 in the cost weight's denominator (the authors' divides by it). Sampling draws
from torch's global generator, which the rollout seeds per budget.

Cost: planning one action takes 20 U-Net passes and 80 value-network gradients on 64
windows, seconds per action on a CPU (``benchmarks/algorithm_speed.py``); the grids use
smaller settings and say so.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from ccac.algos.configs import TREBIConfig
from ccac.algos.base import Algorithm, adam_optimizers
from ccac.algos.lagrangian import q_threshold
from ccac.data.dataset import Dataset
from ccac.data.sampling import WindowBatch, WindowSampler
from ccac.diffusion import NoiseSchedule, TemporalUnet, TrajectoryValue, cosine_betas
from ccac.nets import polyak_update
from ccac.tasks import get_task

THRESHOLD_FLOOR = 1e-6  # |b| below this is taken as this in the cost weight's denominator
OVER_BUDGET_PENALTY = 1e8  # ranks a window over the budget below every window within it


# ---------------------------------------------------------------------------------------------
# Losses and planning rules (pure functions)


def trajectory_loss_weights(horizon: int, act_dim: int, obs_dim: int,
                            action_weight: float) -> torch.Tensor:
    """(H, act_dim + obs_dim) weights of the squared error: 1, and ``action_weight`` on the
    first step's action."""
    weights = torch.ones(horizon, act_dim + obs_dim)
    weights[0, :act_dim] = action_weight
    return weights


def condition(x: torch.Tensor, state: torch.Tensor, act_dim: int) -> torch.Tensor:
    """``x`` with its first step's state replaced by ``state`` (Diffuser's
    ``apply_conditioning``), out of place."""
    x = x.clone()
    x[:, 0, act_dim:] = state
    return x


def guidance_direction(reward_grad: torch.Tensor, cost_grad: torch.Tensor,
                       cost_value: torch.Tensor, threshold: torch.Tensor,
                       cost_grad_weight: float) -> torch.Tensor:
    """grad V_r - w exp(clamp((V_c - b) / b, 0, 1)) grad V_c where V_c > b, per window."""
    denominator = torch.where(threshold.abs() < THRESHOLD_FLOOR,
                              torch.full_like(threshold, THRESHOLD_FLOOR), threshold)
    weight = cost_grad_weight * ((cost_value - threshold) / denominator).clamp(0.0, 1.0).exp()
    over = (cost_value > threshold).to(weight.dtype)
    return reward_grad - (weight * over)[:, None, None] * cost_grad


def plan_scores(reward_value: torch.Tensor, cost_value: torch.Tensor,
                threshold: torch.Tensor) -> torch.Tensor:
    """The ranking of each environment's windows ``(n, P)``: V_r where V_c is within b and
    V_r - 1e8 where not; -V_c for every window of an environment none of whose is within."""
    within = cost_value <= threshold
    ranked = torch.where(within, reward_value, reward_value - OVER_BUDGET_PENALTY)
    return torch.where(within.any(1, keepdim=True), ranked, -cost_value)


def remaining_threshold(total_budget: np.ndarray, discounted_spent: np.ndarray, t: np.ndarray,
                        gamma: float, horizon: int) -> np.ndarray:
    """b_t = (B - sum_{k<t} gamma^k c_k) / gamma^t with B the discounted form of an
    undiscounted budget spread over the task's ``horizon``."""
    budget = np.array([q_threshold(b, gamma, horizon) for b in np.atleast_1d(total_budget)])
    return (budget - discounted_spent) / gamma ** np.asarray(t, dtype=np.float64)


# ---------------------------------------------------------------------------------------------


class Normaliser(nn.Module):
    """Per-dimension mean and standard deviation of observations and actions (Diffuser's
    GaussianNormalizer), buffers saved with the weights."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        for name, dim in (("obs", obs_dim), ("act", act_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def fit(self, data: Dataset) -> None:
        for name, array in (("obs", data.observations), ("act", data.actions)):
            std = array.std(0)
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(array.mean(0)))
            getattr(self, f"{name}_std").copy_(torch.as_tensor(np.where(std > 0, std, 1.0)))

    def window(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """[normalised action, normalised state] per step."""
        return torch.cat([(act - self.act_mean) / self.act_std,
                          (obs - self.obs_mean) / self.obs_std], -1)

    def state(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def action(self, normalised: torch.Tensor) -> torch.Tensor:
        return normalised * self.act_std + self.act_mean


class TREBI(Algorithm):
    name = "trebi"
    Config = TREBIConfig
    stateful = True

    def __init__(self, config: TREBIConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        dim = obs_dim + act_dim
        self.normaliser = Normaliser(obs_dim, act_dim).to(self.device)
        self.schedule = NoiseSchedule(cosine_betas(c.diffusion_steps)).to(self.device)
        self.model = TemporalUnet(dim, c.width, c.levels).to(self.device)
        self.reward_value = TrajectoryValue(dim, c.horizon, c.width, c.levels).to(self.device)
        self.cost_value = TrajectoryValue(dim, c.horizon, c.width, c.levels).to(self.device)
        self.ema = {name: copy.deepcopy(net).requires_grad_(False)
                    for name, net in (("model", self.model), ("reward_value", self.reward_value),
                                      ("cost_value", self.cost_value))}
        self.loss_weights = trajectory_loss_weights(c.horizon, act_dim, obs_dim,
                                                               c.action_weight).to(self.device)
        self.nets = {"normaliser": self.normaliser, "schedule": self.schedule,
                     "model": self.model, "reward_value": self.reward_value,
                     "cost_value": self.cost_value,
                     **{f"ema_{name}": net for name, net in self.ema.items()}}
        self.optimizers = adam_optimizers({name: (getattr(self, name), c.lr)
                                           for name in ("model", "reward_value", "cost_value")})
        self.model_steps = self.value_steps = 0
        self.task_horizon: int | None = None
        self._last_value_losses = (torch.tensor(float("nan")), torch.tensor(float("nan")))

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        self.normaliser.fit(data)
        self.task_horizon = get_task(data.task).horizon
        return data

    def make_sampler(self, data: Dataset, device: torch.device, seed: int) -> WindowSampler:
        c = self.config
        # Diffuser's max_path_length is the environment's episode length: the task's horizon.
        return WindowSampler(data, c.horizon, c.gamma, c.reward_termination_penalty,
                             c.cost_termination_penalty, device, seed,
                             max_path_length=get_task(data.task).horizon)

    def extra_state(self) -> dict:
        return {"model_steps": self.model_steps, "value_steps": self.value_steps,
                "task_horizon": self.task_horizon}

    def load_extra_state(self, state: dict) -> None:
        self.model_steps = int(state.get("model_steps", 0))
        self.value_steps = int(state.get("value_steps", 0))
        self.task_horizon = state.get("task_horizon", self.task_horizon)

    # -- training ---------------------------------------------------------------------------------
    def _noisy(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.randint(0, self.schedule.steps, (len(x0),), device=self.device)
        noisy = self.schedule.noisy(x0, t, torch.randn_like(x0))
        return condition(noisy, x0[:, 0, self.act_dim:], self.act_dim), t

    def _ema_step(self, names: tuple[str, ...], step: int) -> None:
        """Diffuser's trainer after its optimiser step number ``step`` (0-based): every
        ``ema_every`` steps from the first, a plain copy before ``ema_start``."""
        c = self.config
        if step % c.ema_every:
            return
        for name in names:
            online = getattr(self, name)
            if step < c.ema_start:
                self.ema[name].load_state_dict(online.state_dict())
            else:
                polyak_update([(self.ema[name], online)], 1.0 - c.ema_decay)

    def update(self, batch: WindowBatch) -> dict[str, torch.Tensor]:
        if self.task_horizon is None:
            raise RuntimeError("call prepare_data before update (it fits the normaliser)")
        c = self.config
        x0 = self.normaliser.window(batch.obs, batch.act)
        noisy, t = self._noisy(x0)
        recon = condition(self.model(noisy, t), x0[:, 0, self.act_dim:], self.act_dim)
        squared = (recon - x0).pow(2)
        loss = (squared * self.loss_weights).mean()
        self.step("model", loss)
        self._ema_step(("model",), self.model_steps)
        self.model_steps += 1
        # value steps at updates 1, 1 + k, 1 + 2k, ...: a loss to log from the first
        if (self.model_steps - 1) % c.value_every == 0:
            losses = []
            for name, target in (("reward_value", batch.reward_value),
                                 ("cost_value", batch.cost_value)):
                noisy_v, t_v = self._noisy(x0)
                value_loss = (getattr(self, name)(noisy_v, t_v) - target).pow(2).mean()
                self.step(name, value_loss)
                losses.append(value_loss.detach())
            self._ema_step(("reward_value", "cost_value"), self.value_steps)
            self.value_steps += 1
            self._last_value_losses = tuple(losses)
        return {"loss_diffusion": loss.detach(),
                "loss_first_action": squared[:, 0, :self.act_dim].mean().detach(),
                "loss_reward_value": self._last_value_losses[0],
                "loss_cost_value": self._last_value_losses[1]}

    # -- planning ---------------------------------------------------------------------------------
    def _guided(self, x: torch.Tensor, state: torch.Tensor, t: torch.Tensor,
                threshold: torch.Tensor, guide: bool):
        """Guidance steps at denoising step ``t``; returns x and the last V_r, V_c."""
        c = self.config
        reward_net, cost_net = self.ema["reward_value"], self.ema["cost_value"]
        if not guide:  # the gradient would be zeroed: x stays, so the values are one pass
            with torch.no_grad():
                return x, reward_net(x, t), cost_net(x, t)
        log_variance = self.schedule.posterior_log_variance(t, x)
        for _ in range(c.guide_steps):
            with torch.enable_grad():
                leaf = x.detach().requires_grad_()
                cost = cost_net(leaf, t)
                cost_grad, = torch.autograd.grad(cost.sum(), leaf)
                leaf = x.detach().requires_grad_()
                reward = reward_net(leaf, t)
                reward_grad, = torch.autograd.grad(reward.sum(), leaf)
            direction = guidance_direction(reward_grad, cost_grad, cost.detach(), threshold,
                                           c.cost_grad_weight)
            x = condition(x + c.guide_scale * log_variance.exp() * direction, state, self.act_dim)
        return x, reward.detach(), cost.detach()

    @torch.no_grad()
    def plan(self, obs: np.ndarray, threshold: np.ndarray) -> np.ndarray:
        """The first action of the best of ``plan_samples`` guided windows per state, each
        state with its own discounted threshold b."""
        c = self.config
        n, samples = len(obs), c.plan_samples
        state = self.normaliser.state(self.as_tensor(obs)).repeat_interleave(samples, 0)
        limit = self.as_tensor(threshold).repeat_interleave(samples)
        x = torch.randn(n * samples, c.horizon, self.obs_dim + self.act_dim, device=self.device)
        x = condition(x, state, self.act_dim)
        for step in reversed(range(self.schedule.steps)):
            t = torch.full((n * samples,), step, device=self.device, dtype=torch.long)
            x, reward, cost = self._guided(x, state, t, limit, guide=step >= c.guide_stop)
            mean, log_variance = self.schedule.posterior(self.ema["model"](x, t), x, t)
            noise = torch.randn_like(x) if step > 0 else torch.zeros_like(x)
            x = condition(mean + (0.5 * log_variance).exp() * noise, state, self.act_dim)
        scores = plan_scores(reward.view(n, samples), cost.view(n, samples),
                             limit.view(n, samples))
        best = x.view(n, samples, c.horizon, -1)[torch.arange(n), scores.argmax(1)]
        action = self.normaliser.action(best[:, 0, :self.act_dim])
        return action.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)

    # -- the budget through an episode -------------------------------------------------------------
    def reset(self, n: int, budget: float) -> None:
        self._episodes = {"t": np.zeros(n, np.int64), "spent": np.zeros(n),
                          "discounted": np.zeros(n), "total": np.full(n, float(budget))}

    def act(self, obs: np.ndarray, kappa: np.ndarray, env_ids=None) -> np.ndarray:
        if env_ids is None:  # a single step without history: the episode's first
            self.reset(len(obs), self.budget)
            env_ids = np.arange(len(obs))
        e, env_ids = self._episodes, np.asarray(env_ids)
        kappa = np.asarray(kappa, dtype=np.float64)
        # kappa is the budget still unspent: while positive, kappa + spent is the episode's
        # total (the rollout may change it mid-episode); at 0 the total is at most what has
        # been spent (a new budget below the spending reads as spent, b_t < 0 from then).
        spent = e["spent"][env_ids]
        e["total"][env_ids] = np.where(kappa > 0, kappa + spent,
                                       np.minimum(e["total"][env_ids], spent))
        horizon = self.task_horizon or 1
        threshold = remaining_threshold(e["total"][env_ids], e["discounted"][env_ids],
                                        e["t"][env_ids], self.config.gamma, horizon)
        return self.plan(obs, threshold)

    def observe(self, env_ids, rewards, costs) -> None:
        e, env_ids = self._episodes, np.asarray(env_ids)
        costs = np.asarray(costs, dtype=np.float64)
        e["discounted"][env_ids] += self.config.gamma ** e["t"][env_ids] * costs
        e["spent"][env_ids] += costs
        e["t"][env_ids] += 1
