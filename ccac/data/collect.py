"""Collect a DSRL-like offline dataset with an online PPO-Lagrangian learner (docs/reference/data.md).

DSRL ran one online Lagrangian learner per task whose cost limit moves linearly during training,
kept every finished episode of its stochastic policy in a trajectory buffer and thinned that buffer
on a grid over (reward return, cost return). The data therefore spans from safe-and-slow to
fast-and-unsafe, the cost-reward frontier that offline safe RL exploits. This module does the same
with a compact PPO-Lagrangian (separate reward and cost critics, GAE for both, a Lagrange multiplier
updated from the epoch's mean episode cost).

Why not Stable-Baselines3: its PPO needs gymnasium >= 0.29 while bullet-safety-gym pins 0.28, it
has one value head (a Lagrangian would have to live in a shaped reward whose scale jumps with the
multiplier), and we need the episode stream and our own seeded env pool anyway.
"""

from __future__ import annotations

import math
import random
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ccac.data import dataset as ds
from ccac.data.collect_config import CollectConfig
from ccac.data.filters import final_grid_filter, grid_cells
from ccac.envs import EnvPool
from ccac.io import write_csv
from ccac.tasks import Task


# ---------------------------------------------------------------------------------------------
# Online learner


class RunningMeanStd:
    """Streaming mean and variance (Chan et al. parallel update)."""

    def __init__(self, shape=()):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = 1e-4

    def update(self, batch: np.ndarray) -> None:
        batch_mean, batch_var, n = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var) + 1e-8


def _mlp(in_dim: int, out_dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, out_dim))


class ActorCritic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, config: CollectConfig):
        super().__init__()
        self.mean = _mlp(obs_dim, act_dim, config.hidden)
        self.log_std = nn.Parameter(torch.full((act_dim,), config.init_log_std))
        self.reward_value = _mlp(obs_dim, 1, config.hidden)
        self.cost_value = _mlp(obs_dim, 1, config.hidden)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp())

    def values(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.reward_value(obs).squeeze(-1), self.cost_value(obs).squeeze(-1)


def gae(rewards, values, next_values, dones, timeouts, gamma, lam):
    """Generalised advantage estimates over (steps, envs) arrays.

    ``dones`` ends the recursion; a timeout still bootstraps from ``next_values`` because the
    episode was cut by the horizon, not by the task.
    """
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1])
    for t in reversed(range(steps)):
        terminal = dones[t] & ~timeouts[t]
        delta = rewards[t] + gamma * next_values[t] * (~terminal) - values[t]
        running = delta + gamma * lam * (~dones[t]) * running
        advantages[t] = running
    return advantages, advantages + values


def cost_limit_at(progress: float, start: float, end: float, config: CollectConfig) -> float:
    span = max(config.schedule_end - config.schedule_start, 1e-9)
    share = min(max((progress - config.schedule_start) / span, 0.0), 1.0)
    return start + share * (end - start)


# ---------------------------------------------------------------------------------------------
# Coverage-balanced trajectory buffer


def thin_on_grid(reward_returns, cost_returns, capacity, rng, bins=None) -> np.ndarray:
    """Indices of ``capacity`` episodes spread over a grid on (reward return, cost return).

    One episode from every non-empty cell of a ceil(sqrt(capacity))^2 grid, then episodes from
    randomly chosen cells (among those with episodes left) until ``capacity`` are kept.
    """
    n = len(reward_returns)
    if n <= capacity:
        return np.arange(n)
    bins = bins or math.ceil(math.sqrt(capacity))
    cells = grid_cells(cost_returns, reward_returns, bins, bins)
    members: dict[int, list[int]] = {}
    for index in rng.permutation(n):
        members.setdefault(int(cells[index]), []).append(int(index))
    chosen = [episodes.pop() for episodes in members.values()]
    open_cells = [c for c, episodes in members.items() if episodes]
    while len(chosen) < capacity and open_cells:
        pick = int(rng.integers(len(open_cells)))
        episodes = members[open_cells[pick]]
        chosen.append(episodes.pop())
        if not episodes:
            open_cells[pick] = open_cells[-1]
            open_cells.pop()
    return np.sort(np.asarray(chosen))


class TrajectoryBuffer:
    """Every finished episode, thinned to ``capacity`` on a grid whenever it exceeds 1.5x that."""

    def __init__(self, capacity: int, rng: np.random.Generator):
        self.capacity = capacity
        self.rng = rng
        self.episodes: list[dict[str, np.ndarray]] = []
        self.returns: list[tuple[float, float]] = []
        self.seen = 0

    def add(self, episode: dict[str, np.ndarray]) -> None:
        self.episodes.append(episode)
        self.returns.append((float(episode["rewards"].sum()), float(episode["costs"].sum())))
        self.seen += 1
        if len(self.episodes) > 1.5 * self.capacity:
            self.thin(self.capacity)

    def thin(self, capacity: int) -> None:
        rewards, costs = np.asarray(self.returns).T
        keep = thin_on_grid(rewards, costs, capacity, self.rng)
        self.episodes = [self.episodes[i] for i in keep]
        self.returns = [self.returns[i] for i in keep]

    def to_dataset(self, metadata: dict) -> ds.Dataset:
        if not self.episodes:
            raise ValueError("no episode finished: collect more steps than one episode's horizon")
        def cat(key):
            return np.concatenate([episode[key] for episode in self.episodes])
        return ds.Dataset.from_transitions(
            cat("observations"), cat("next_observations"), cat("actions"), cat("rewards"),
            cat("costs"), cat("terminals"), cat("timeouts"), metadata)


# ---------------------------------------------------------------------------------------------
# The collection loop


def collect(task: Task, steps: int, seed: int, out: str | Path, config: CollectConfig | None = None,
            progress: bool = True, log_path: str | Path | None = None) -> ds.Dataset:
    config = config or CollectConfig()
    out = Path(out)
    log_path = Path(log_path) if log_path else out.with_name(out.stem + ".collect_log.csv")
    limit_start = task.cost_limit_start if config.cost_limit_start is None else config.cost_limit_start
    limit_end = task.cost_limit_end if config.cost_limit_end is None else config.cost_limit_end

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(1)  # tiny networks: more threads only add synchronisation
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    pool = EnvPool(task, config.n_envs, seed)
    n_envs = len(pool)
    horizon_steps = max(1, min(config.steps_per_epoch, steps) // n_envs)
    epochs = max(1, math.ceil(steps / (horizon_steps * n_envs)))

    model = ActorCritic(task.obs_dim, task.act_dim, config)
    actor_opt = torch.optim.Adam([*model.mean.parameters(), model.log_std], lr=config.actor_lr)
    critic_opt = torch.optim.Adam([*model.reward_value.parameters(), *model.cost_value.parameters()],
                                  lr=config.critic_lr)
    obs_stats = RunningMeanStd((task.obs_dim,))
    # Critics learn returns scaled by the running std of discounted returns (VecNormalize-style),
    # so one learning rate works for tasks whose returns differ by orders of magnitude.
    reward_scale, cost_scale = RunningMeanStd(), RunningMeanStd()
    discounted_r, discounted_c = np.zeros(n_envs), np.zeros(n_envs)
    buffer = TrajectoryBuffer(config.buffer_capacity, rng)
    multiplier = config.lagrangian_init

    obs = pool.reset()
    current = [_new_episode() for _ in range(n_envs)]
    shape = (horizon_steps, n_envs)
    log_rows = []
    started = time.time()
    total_steps = epochs * horizon_steps * n_envs
    if total_steps != steps:
        # The learner updates once per epoch of horizon_steps x n_envs steps: whole epochs only.
        message = (f"collect {task.name}: {steps} steps asked for, {total_steps} collected "
                   f"(whole epochs of {horizon_steps * n_envs} steps: {n_envs} envs x "
                   f"{horizon_steps}; collect's steps_per_epoch sets it)")
        print(message, flush=True)  # before the progress bar starts
    report_every = max(1, epochs // 20)
    bar = _progress_bar(total_steps, progress, task.name)
    try:
        for epoch in range(epochs):
            limit = cost_limit_at((epoch + 0.5) / epochs, limit_start, limit_end, config)
            batch_obs = np.zeros((*shape, task.obs_dim), dtype=np.float32)
            batch_next_obs = np.zeros_like(batch_obs)
            batch_raw_act = np.zeros((*shape, task.act_dim), dtype=np.float32)
            batch_logp = np.zeros(shape, dtype=np.float32)
            rewards, costs = np.zeros(shape), np.zeros(shape)
            dones, timeouts = np.zeros(shape, bool), np.zeros(shape, bool)
            mean, std = obs_stats.mean.astype(np.float32), obs_stats.std.astype(np.float32)
            normalise = lambda o: np.clip((o - mean) / std, -10, 10)  # noqa: E731
            finished_returns = []
            for t in range(horizon_steps):
                with torch.no_grad():
                    dist = model.distribution(torch.as_tensor(normalise(obs)))
                    raw = dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=generator)
                    logp = dist.log_prob(raw).sum(-1)
                raw_np = raw.numpy()
                action = np.clip(raw_np, -1.0, 1.0)
                batch_obs[t], batch_raw_act[t], batch_logp[t] = obs, raw_np, logp.numpy()
                for i in range(n_envs):
                    next_obs, r, c, terminated, truncated = pool.step_env(i, action[i])
                    episode = current[i]
                    # obs[i] is a view into the array this loop overwrites below: copy it, or
                    # every stored observation of the episode becomes its last one.
                    for key, value in (("observations", obs[i].copy()),
                                       ("next_observations", next_obs),
                                       ("actions", action[i]), ("rewards", r), ("costs", c),
                                       ("terminals", terminated), ("timeouts", truncated)):
                        episode[key].append(value)
                    rewards[t, i], costs[t, i] = r, c
                    batch_next_obs[t, i] = next_obs
                    if terminated or truncated:
                        dones[t, i], timeouts[t, i] = True, truncated and not terminated
                        finished = {k: np.asarray(v) for k, v in episode.items()}
                        finished["terminals"] = finished["terminals"].astype(bool)
                        finished["timeouts"] = finished["timeouts"].astype(bool)
                        buffer.add(finished)
                        finished_returns.append((finished["rewards"].sum(), finished["costs"].sum()))
                        current[i] = _new_episode()
                        next_obs = pool.reset_env(i)
                    obs[i] = next_obs
                bar.update(n_envs)
            # Update the return scales from this epoch's discounted returns.
            for t in range(horizon_steps):
                discounted_r = discounted_r * config.gamma + rewards[t]
                discounted_c = discounted_c * config.gamma + costs[t]
                reward_scale.update(discounted_r)
                cost_scale.update(discounted_c)
                discounted_r[dones[t]] = 0.0
                discounted_c[dones[t]] = 0.0

            # The epoch's mean episode cost drives the multiplier (projected gradient ascent).
            if finished_returns:
                episode_cost = float(np.mean([c for _, c in finished_returns]))
                episode_reward = float(np.mean([r for r, _ in finished_returns]))
                multiplier = max(0.0, multiplier + config.lagrangian_lr * (episode_cost - limit))
            else:
                episode_cost = episode_reward = float("nan")

            metrics = _ppo_update(model, actor_opt, critic_opt, config, generator,
                                  normalise(batch_obs), normalise(batch_next_obs), batch_raw_act, batch_logp,
                                  rewards / reward_scale.std, costs / cost_scale.std, dones,
                                  timeouts, multiplier)
            obs_stats.update(batch_obs.reshape(-1, task.obs_dim))
            row = {"epoch": epoch, "env_steps": (epoch + 1) * horizon_steps * n_envs,
                   "cost_limit": limit, "multiplier": multiplier, "episode_reward": episode_reward,
                   "episode_cost": episode_cost, "episodes_seen": buffer.seen,
                   "buffer_size": len(buffer.episodes), "seconds": time.time() - started, **metrics}
            log_rows.append(row)
            if not progress and ((epoch + 1) % report_every == 0 or epoch + 1 == epochs):
                # A quiet run (the workflow's, into a log file) says how far it is, ~20 times.
                print(f"collect {task.name}: {row['env_steps']}/{total_steps} steps "
                      f"({100 * (epoch + 1) / epochs:.0f}%), {row['seconds'] / 60:.1f} min; "
                      f"cost limit {limit:.0f}, lambda {multiplier:.2f}, episode reward "
                      f"{episode_reward:.0f}, cost {episode_cost:.1f}; "
                      f"{len(buffer.episodes)} episodes kept", flush=True)
            bar.set_postfix(limit=f"{limit:.0f}", lam=f"{multiplier:.2f}", R=f"{episode_reward:.0f}",
                            C=f"{episode_cost:.1f}", kept=len(buffer.episodes))
    finally:
        bar.close()
        pool.close()

    metadata = {
        "task": task.name, "obs_dim": task.obs_dim, "act_dim": task.act_dim,
        "source": {"kind": "collect", "learner": "ppo-lagrangian", "env_id": task.env_id,
                   "steps": epochs * horizon_steps * n_envs, "seed": seed,
                   "cost_limit_schedule": [limit_start, limit_end],
                   "episodes_seen": buffer.seen, "config": asdict(config)},
    }
    data = buffer.to_dataset(metadata)
    if config.max_per_cell > 0:
        data = final_grid_filter(data, config.max_per_cell, rng)
    ds.save(data, out)
    write_csv(log_path, log_rows)
    return data


def _new_episode() -> dict[str, list]:
    keys = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")
    return {key: [] for key in keys}


def _ppo_update(model, actor_opt, critic_opt, config, generator, obs, next_obs, raw_actions,
                old_logp, rewards, costs, dones, timeouts, multiplier) -> dict[str, float]:
    steps, n_envs = rewards.shape
    with torch.no_grad():
        flat_obs = torch.as_tensor(obs.reshape(steps * n_envs, -1))
        flat_next = torch.as_tensor(next_obs.reshape(steps * n_envs, -1))
        v_r, v_c = (v.numpy().reshape(steps, n_envs) for v in model.values(flat_obs))
        nv_r, nv_c = (v.numpy().reshape(steps, n_envs) for v in model.values(flat_next))
    adv_r, ret_r = gae(rewards, v_r, nv_r, dones, timeouts, config.gamma, config.gae_lambda)
    adv_c, ret_c = gae(costs, v_c, nv_c, dones, timeouts, config.gamma, config.gae_lambda)
    # Standard PPO-Lagrangian: penalised advantage, rescaled so its size does not grow with lambda.
    adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
    adv_c = adv_c - adv_c.mean()
    advantages = (adv_r - multiplier * adv_c) / (1.0 + multiplier)
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

    tensors = [torch.as_tensor(a.reshape(steps * n_envs, *a.shape[2:]), dtype=torch.float32)
               for a in (obs, raw_actions, old_logp, advantages, ret_r, ret_c)]
    obs_t, act_t, logp_t, adv_t, ret_r_t, ret_c_t = tensors
    n = steps * n_envs
    kl = 0.0
    policy_updates = 0
    stop_policy = False
    for _ in range(config.update_epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, config.minibatch_size):
            idx = order[start:start + config.minibatch_size]
            if not stop_policy:
                dist = model.distribution(obs_t[idx])
                logp = dist.log_prob(act_t[idx]).sum(-1)
                ratio = torch.exp(logp - logp_t[idx])
                clipped = torch.clamp(ratio, 1 - config.clip_ratio, 1 + config.clip_ratio)
                actor_loss = -torch.min(ratio * adv_t[idx], clipped * adv_t[idx]).mean()
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                policy_updates += 1
                kl = float((logp_t[idx] - logp).mean().detach())
                stop_policy = kl > 1.5 * config.target_kl
            value_r, value_c = model.values(obs_t[idx])
            critic_loss = ((value_r - ret_r_t[idx]) ** 2).mean() + ((value_c - ret_c_t[idx]) ** 2).mean()
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
    return {"approx_kl": kl, "policy_updates": policy_updates, "critic_loss": critic_loss.item(),
            "action_std": model.log_std.exp().mean().item()}


def _progress_bar(total: int, enabled: bool, label: str):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=f"collect {label}", unit="step",
                unit_scale=True, dynamic_ncols=True, mininterval=1.0 if sys.stderr.isatty() else 30.0)
