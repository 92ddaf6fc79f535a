"""FISOR: feasibility-guided safe offline RL with a diffusion policy (Zheng et al., ICLR 2024).

Read from the authors' JAX code (ZhengYinan-AIR/FISOR: ``jaxrl5/agents/fisor/fisor.py``,
``configs/train_config.py``, ``jaxrl5/networks/{diffusion,resnet}.py``,
``jaxrl5/data/dsrl_datasets.py``), whose settings are the defaults here:

* **Feasibility value** (Hamilton-Jacobi reachability). Each step's cost becomes
  h = 25 where cost > 0, else -1. Q_h(s, a) is fitted to (1 - gamma) h + gamma max(h, V_h(s'))
  (h at an episode's end, timeouts included), V_h(s) by an expectile regression on the larger
  target Q_h head that leans to the *low* side (weight 0.9 where Q_h < V_h): the least
  violation the data's actions reach from s. A state is feasible where V_h(s) <= 0.
* **Reward value**: IQL's, V_r by expectile 0.9 on the smaller target Q_r head, Q_r to
  r + gamma V_r(s'), rewards scaled by horizon / (Rmax - Rmin) of the task's DSRL reference.
* **Policy**: a diffusion model of the data's actions (5 steps of a variance-preserving
  schedule, ``ccac.diffusion``) trained by weighted behaviour cloning: in an infeasible state
  w = clip(exp(5 (V_h - Q_h)), 0, 150), so actions that reduce the violation weigh more; in a
  feasible state, for actions that stay feasible (Q_h <= 0), w = clip(exp(3 (Q_r - V_r)),
  0, 100); weight 0 otherwise.
* **Acting**: an exponential moving average of the denoiser (rate 0.001) draws 16 actions per
  state; the one with the least Q_h (larger head) is taken. The reward plays no part here.

Each update draws ``batch_size`` = 2048 transitions: two denoiser steps on its halves, then
the four value nets on its first 256 (the authors' layout). The denoiser's AdamW rate decays
by a cosine over 3 million of its steps. There is no budget input: FISOR trains for zero
violation (a hard constraint), so one run serves every budget; Table 1 normalises its cost by
the budget as for every method. Reference length: 1 000 001 updates.

Departures: the value nets start from torch's default initialisation (the authors': Xavier-
uniform). Actions are drawn from torch's global generator, which the rollout seeds per budget
(as for BCQ-Lag's proposals), so a rollout is reproducible.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ccac.algos.configs import FISORConfig
from ccac.algos.base import Algorithm, adam_optimizers
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.diffusion import (
    ActionDenoiser,
    NoiseSchedule,
    ddpm_sample,
    noise_prediction_loss,
    vp_betas,
)
from ccac.nets import mlp, polyak_update
from ccac.tasks import get_task

REWARD_WEIGHT_MAX = 100.0  # the authors' fixed clip of the feasible-state weight


# ---------------------------------------------------------------------------------------------
# Losses and targets (pure functions)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Mean of |expectile - 1(diff < 0)| diff^2: with diff = Q - V, V tends to the expectile
    of Q (IQL)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.pow(2)).mean()


def feasibility_cost(cost: torch.Tensor, scale: float) -> torch.Tensor:
    """h of each step: ``scale`` where the step costs anything, -1 where it costs nothing."""
    return torch.where(cost > 0, torch.full_like(cost, scale), torch.full_like(cost, -1.0))


def feasibility_target(h: torch.Tensor, next_v_h: torch.Tensor, done: torch.Tensor,
                       gamma: float) -> torch.Tensor:
    """The discounted reachability backup: (1 - gamma) h + gamma max(h, V_h(s')), and h
    itself where the episode ended."""
    backup = (1.0 - gamma) * h + gamma * torch.maximum(h, next_v_h)
    return torch.where(done > 0, h, backup)


def policy_weights(q_r: torch.Tensor, v_r: torch.Tensor, q_h: torch.Tensor, v_h: torch.Tensor,
                   config: FISORConfig) -> torch.Tensor:
    """FISOR's behaviour-cloning weight of each (s, a): by the cost advantage where s is
    infeasible (V_h > 0), by the reward advantage where s is feasible and a keeps it so
    (Q_h <= 0), zero otherwise."""
    infeasible = (v_h > 0).float()
    feasible_kept = ((v_h <= 0) & (q_h <= 0)).float()
    cost_weight = torch.exp(config.cost_temperature * (v_h - q_h)).clamp(
        config.cost_weight_min, config.cost_weight_max)
    reward_weight = torch.exp(config.reward_temperature * (q_r - v_r)).clamp(
        0.0, REWARD_WEIGHT_MAX)
    return infeasible * cost_weight + feasible_kept * reward_weight


def cosine_rate(initial: float, step: int, decay_steps: int) -> float:
    """optax's cosine decay to 0 over ``decay_steps``, then flat."""
    progress = min(step, decay_steps) / decay_steps
    return initial * 0.5 * (1.0 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------------------------------


class FISOR(Algorithm):
    name = "fisor"
    Config = FISORConfig

    def __init__(self, config: FISORConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim, c.hidden_dim)
        self.denoiser = ActionDenoiser(obs_dim, act_dim, c.hidden_dim, c.blocks,
                                       c.dropout).to(self.device)
        self.ema_denoiser = ActionDenoiser(obs_dim, act_dim, c.hidden_dim, c.blocks,
                                           c.dropout).to(self.device)
        self.ema_denoiser.load_state_dict(self.denoiser.state_dict())
        self.ema_denoiser.eval().requires_grad_(False)
        self.schedule = NoiseSchedule(vp_betas(c.diffusion_steps, c.beta_min,
                                               c.beta_max)).to(self.device)
        critics = self.make_critics(obs_dim + act_dim, 2, hidden, names=("reward_q", "cost_q"))
        self.reward_v = mlp(obs_dim, 1, hidden).to(self.device)
        self.cost_v = mlp(obs_dim, 1, hidden).to(self.device)
        self.nets = {"denoiser": self.denoiser, "ema_denoiser": self.ema_denoiser,
                     "schedule": self.schedule, **critics, "reward_v": self.reward_v,
                     "cost_v": self.cost_v}
        self.optimizers = {
            "denoiser": torch.optim.AdamW(self.denoiser.parameters(), lr=c.actor_lr,
                                          weight_decay=0.0),
            **adam_optimizers({name: (getattr(self, name), c.critic_lr)
                               for name in ("reward_v", "reward_q", "cost_v", "cost_q")})}
        self.denoiser_steps = 0
        self.reward_scale: float | None = None

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        task = get_task(data.task)
        self.reward_scale = task.horizon / (task.reward_max - task.reward_min)
        return data

    def extra_state(self) -> dict:
        return {"denoiser_steps": self.denoiser_steps}

    def load_extra_state(self, state: dict) -> None:
        self.denoiser_steps = int(state.get("denoiser_steps", 0))

    # -- values ----------------------------------------------------------------------------------
    def _values(self, obs: torch.Tensor, act: torch.Tensor):
        """Target Q_r (smaller head), V_r, target Q_h (larger head), V_h, without gradients."""
        sa = torch.cat([obs, act], 1)
        return (self.reward_q_target(sa).min(0).values, self.reward_v(obs).squeeze(-1),
                self.cost_q_target(sa).max(0).values, self.cost_v(obs).squeeze(-1))

    def _denoiser_step(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, ...]:
        c = self.config
        with torch.no_grad():
            weights = policy_weights(*self._values(obs, act), c)
            t = torch.randint(0, self.schedule.steps, (len(obs),), device=self.device)
            noise = torch.randn_like(act)
            noisy = self.schedule.noisy(act, t, noise)
        for group in self.optimizers["denoiser"].param_groups:
            group["lr"] = cosine_rate(c.actor_lr, self.denoiser_steps, c.actor_decay_steps)
        loss = noise_prediction_loss(self.denoiser(noisy, obs, t), noise, weights)
        self.step("denoiser", loss)
        self.denoiser_steps += 1
        polyak_update([(self.ema_denoiser, self.denoiser)], c.ema_rate)
        return loss.detach(), weights

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        if self.reward_scale is None:
            raise RuntimeError("call prepare_data before update (it sets the reward scale)")
        c = self.config
        act = batch.act.clamp(-1 + 1e-5, 1 - 1e-5)
        half = len(batch) // 2
        loss_first, weights = self._denoiser_step(batch.obs[:half], act[:half])
        loss_second, _ = self._denoiser_step(batch.obs[half:], act[half:])

        n = c.critic_batch
        obs, act, next_obs = batch.obs[:n], act[:n], batch.next_obs[:n]
        reward, done = batch.reward[:n] * self.reward_scale, batch.done[:n]
        h = feasibility_cost(batch.cost[:n], c.cost_scale)
        sa = torch.cat([obs, act], 1)
        with torch.no_grad():
            target_q_r = self.reward_q_target(sa).min(0).values
            target_q_h = self.cost_q_target(sa).max(0).values
        loss_reward_v = expectile_loss(target_q_r - self.reward_v(obs).squeeze(-1),
                                       c.reward_expectile)
        self.step("reward_v", loss_reward_v)
        with torch.no_grad():
            y_r = reward + c.gamma * (1.0 - done) * self.reward_v(next_obs).squeeze(-1)
        loss_reward_q = (self.reward_q(sa) - y_r).pow(2).mean(1).sum()
        self.step("reward_q", loss_reward_q)
        # V_h leans low: the weight 0.9 goes where Q_h is below V_h.
        v_h = self.cost_v(obs).squeeze(-1)
        loss_cost_v = expectile_loss(v_h - target_q_h, c.cost_expectile)
        self.step("cost_v", loss_cost_v)
        with torch.no_grad():
            y_h = feasibility_target(h, self.cost_v(next_obs).squeeze(-1), done, c.gamma)
        loss_cost_q = (self.cost_q(sa) - y_h).pow(2).mean(1).sum()
        self.step("cost_q", loss_cost_q)
        polyak_update([(self.reward_q_target, self.reward_q),
                       (self.cost_q_target, self.cost_q)], c.tau)
        return {"loss_denoiser": (loss_first + loss_second) / 2,
                "loss_reward_v": loss_reward_v.detach(), "loss_reward_q": loss_reward_q.detach(),
                "loss_cost_v": loss_cost_v.detach(), "loss_cost_q": loss_cost_q.detach(),
                "feasible_share": (v_h.detach() <= 0).float().mean(),
                "weight_mean": weights.mean(), "v_h": v_h.detach().mean()}

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        c = self.config
        states = self.as_tensor(obs)
        n = states.shape[0]
        repeated = states.repeat_interleave(c.samples, 0)  # rows i*samples..: state i
        candidates = ddpm_sample(self.ema_denoiser, self.schedule, repeated, self.act_dim,
                                 temperature=c.sample_temperature)
        q_h = self.cost_q_target(torch.cat([repeated, candidates], 1)).max(0).values
        best = q_h.view(n, c.samples).argmin(1)
        chosen = candidates.view(n, c.samples, self.act_dim)[torch.arange(n), best]
        return chosen.cpu().numpy().astype(np.float32)
