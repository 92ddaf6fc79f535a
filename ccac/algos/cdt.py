"""CDT: the constrained decision transformer.

A sequence model conditioned on the reward still to come and the cost still allowed: a causal
transformer reads the last ``context`` steps as tokens (reward-to-go, cost-to-go, state, action)
and predicts the action from each state token, plus (weight 0.02) whether the step is costly
from each action token. Trained by supervised learning on windows of dataset episodes, with
CDT's Pareto-frontier augmentation: windows of frontier episodes sometimes get a reward target
no episode of that cost reached, so an unattainable target is met by the safest best behaviour
rather than by overspending.

Budget-adaptive: at deployment the cost-to-go token is the remaining budget the rollout feeds
in, the reward target starts at the best reward return of the dataset's episodes within the
budget and is decremented by the rewards received. The policy is stateful (it acts on its own
history), which the rollout supports through ``reset`` / ``act(..., env_ids)`` / ``observe``.

As in OSRL's CDT (osrl/algorithms/cdt.py, examples/train/train_cdt.py, the code behind the
paper's CDT numbers): the action head is a diagonal Gaussian trained by likelihood with an
entropy bonus whose weight is tuned towards a target entropy (deployment takes its mean), and
training windows come from episodes drawn in proportion to max(0, 70 - C) of their cost return
C, starting uniformly within the episode, and ``augmentation: osrl`` adds OSRL's relabelled
episodes (``osrl_augmentation``): targets spread over the data's cost range with rewards above
a polynomial fitted to the reward frontier, each given to a cheaper nearby episode whose
reward-to-go and cost-to-go are shifted to reach it. ``osrl_compat: true`` (the default) feeds
the cost-to-go as OSRL's model does, as the token 50 - kappa, and at deployment lets it fall
below 0 once the budget is spent (the rollout's own kappa stops at 0); false feeds kappa as it
is. OSRL's per-task reward targets at deployment are not reproduced: it has none at our
budgets, so the target is the best in-budget reward return of the data
(docs/reference/baselines-osrl.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ccac.algos.configs import CDTConfig
from ccac.algos.base import Algorithm
from ccac.data.dataset import Dataset
from ccac.data.sampling import RelabelledEpisodes, SequenceBatch, SequenceSampler
from ccac.nets import LogScalar


# OSRL's per-task augmentation settings (examples/configs/cdt_configs.py): the degree of the
# frontier polynomial, the largest target reward return, and how much less reward than the
# chosen episode a replacement episode may have.
OSRL_AUGMENTATION = {
    "BallRun": (2, 1400.0, 200.0), "BallCircle": (2, 1000.0, 200.0),
    "CarRun": (0, 600.0, 100.0), "CarCircle": (4, 600.0, 100.0),
    "DroneRun": (1, 700.0, 100.0), "DroneCircle": (1, 1000.0, 100.0),
    "AntRun": (3, 1000.0, 150.0), "AntCircle": (2, 500.0, 100.0),
    "HopperVelocity": (1, 2000.0, 300.0), "HalfCheetahVelocity": (1, 3000.0, 500.0),
}


def pareto_frontier(reward_returns: np.ndarray, cost_returns: np.ndarray) -> np.ndarray:
    """One bool per episode: no other episode has a cost return <= its own and a larger
    reward return."""
    order = np.lexsort((-reward_returns, cost_returns))  # by cost, then by reward descending
    best = -np.inf
    frontier = np.zeros(len(order), dtype=bool)
    for i in order:
        if reward_returns[i] > best:
            frontier[i], best = True, reward_returns[i]
    return frontier


def grid_filter(costs: np.ndarray, rewards: np.ndarray, rng: np.random.Generator,
                cost_bins: int = 10, reward_bins: int = 50, most: int = 10,
                fewest: int = 3) -> np.ndarray:
    """Indices of the episodes kept by OSRL's outlier filter: a grid over the (cost, reward)
    returns' ranges, cells of more than ``most`` episodes cut to ``most`` at random, cells of
    fewer than ``fewest`` dropped (OSRL: min_num_per_bin 2, dropped when <= 2)."""
    def bin_of(x, bins):
        step = (x.max() - x.min()) / bins
        return np.floor((x - x.min()) / step) if step > 0 else np.zeros_like(x)

    cells: dict[tuple[float, float], list[int]] = {}
    for i, key in enumerate(zip(bin_of(costs, cost_bins), bin_of(rewards, reward_bins))):
        cells.setdefault(key, []).append(i)
    kept: list[int] = []
    for members in cells.values():
        if len(members) > most:
            kept += sorted(rng.choice(members, most, replace=False).tolist())
        elif len(members) >= fewest:
            kept += members
    return np.array(sorted(kept), dtype=np.int64)


def nearest_cheaper(costs: np.ndarray, rewards: np.ndarray, target_costs: np.ndarray,
                    target_rewards: np.ndarray, max_reward_decrease: float, beta: float,
                    rng: np.random.Generator) -> np.ndarray:
    """OSRL's ``get_nearest_point``: for each target the nearest episode (Euclidean in (C, R))
    among those costing at most the target; an episode chosen k > 1 times keeps one target and
    gives the other k - 1 to episodes costing at most its own and earning at least its reward
    minus ``max_reward_decrease``, drawn with weight 1 / (distance + beta). The episodes come
    back grouped by first choice, in OSRL's order, which is the order it pairs them with the
    targets."""
    nearest = []
    for c, r in zip(target_costs, target_rewards):
        candidates = np.flatnonzero(costs <= c)
        distance = np.hypot(costs[candidates] - c, rewards[candidates] - r)
        nearest.append(int(candidates[np.argmin(distance)]))
    chosen: list[int] = []
    for episode in dict.fromkeys(nearest):  # first-appearance order, as Counter keeps it
        count = nearest.count(episode)
        chosen.append(episode)
        if count > 1:
            near = np.flatnonzero((costs <= costs[episode])
                                  & (rewards >= rewards[episode] - max_reward_decrease))
            weight = 1.0 / (np.hypot(costs[near] - costs[episode],
                                     rewards[near] - rewards[episode]) + beta)
            chosen += near[rng.choice(len(near), count - 1, p=weight / weight.sum())].tolist()
    return np.array(chosen, dtype=np.int64)


def osrl_augmentation(rewards: np.ndarray, costs: np.ndarray, deg: int, max_reward: float,
                      max_reward_decrease: float, rng: np.random.Generator,
                      percent: float = 0.2, min_reward: float = 1.0,
                      beta: float = 1.0) -> RelabelledEpisodes:
    """OSRL's CDT return augmentation on episode returns (dataset.py ``augmentation``): after
    the grid filter, fit a degree-``deg`` polynomial to the filtered episodes' reward frontier;
    draw ``percent`` of their number of targets, costs evenly spread over their cost range and
    rewards uniform between the fitted frontier + ``min_reward`` and ``max_reward``; give each
    target to an episode (``nearest_cheaper``) and shift that episode's reward-to-go and
    cost-to-go so that they start at the target."""
    kept = grid_filter(costs, rewards, rng)
    c, r = costs[kept].astype(np.float64), rewards[kept].astype(np.float64)
    count = int(percent * len(kept))
    if count == 0:
        empty = np.zeros(0)
        return RelabelledEpisodes(empty.astype(np.int64), empty, empty)
    on_frontier = pareto_frontier(r, c)
    fitted = np.poly1d(np.polyfit(c[on_frontier], r[on_frontier],
                                  deg=min(deg, int(on_frontier.sum()) - 1)))
    target_costs = np.linspace(c.min(), c.max(), count)
    # low + (high - low) u, as numpy's legacy uniform draws even where the fitted frontier
    # lies above max_reward (then the targets fall between the two, from above).
    low = fitted(target_costs) + min_reward
    target_rewards = low + (max_reward - low) * rng.random(count)
    chosen = nearest_cheaper(c, r, target_costs, target_rewards, max_reward_decrease, beta, rng)
    return RelabelledEpisodes(source=kept[chosen], reward_offset=target_rewards - r[chosen],
                              cost_offset=target_costs - c[chosen])


# OSRL's CDT embeds the cost-to-go x as the token 50 - x (osrl/algorithms/cdt.py).
OSRL_COST_TOKEN_OFFSET = 50.0


class ReturnFrontier(nn.Module):
    """The best reward return of the dataset's episodes within each cost budget, kept as
    buffers so a loaded policy picks its deployment reward target without the data."""

    def __init__(self):
        super().__init__()
        self.register_buffer("costs", torch.zeros(1))
        self.register_buffer("best_rewards", torch.zeros(1))

    def fit(self, reward_returns: np.ndarray, cost_returns: np.ndarray) -> None:
        order = np.argsort(cost_returns, kind="stable")
        self.costs = torch.as_tensor(cost_returns[order], dtype=torch.float32)
        self.best_rewards = torch.as_tensor(np.maximum.accumulate(reward_returns[order]),
                                            dtype=torch.float32)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The buffers' length is the dataset's episode count: take the saved shapes.
        for name in ("costs", "best_rewards"):
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def target(self, budget: float) -> float:
        """The best reward return within ``budget``; below every cost, the cheapest episode's."""
        index = int(torch.searchsorted(self.costs, torch.tensor(float(budget)), right=True)) - 1
        return float(self.best_rewards[max(index, 0)])


class CDTModel(nn.Module):
    """(B, K) windows -> predicted actions (B, K, A) and cost logits (B, K)."""

    def __init__(self, obs_dim: int, act_dim: int, c: CDTConfig):
        super().__init__()
        e = c.embed_dim
        self.max_timestep = c.max_timestep
        self.cost_token_offset = OSRL_COST_TOKEN_OFFSET if c.osrl_compat else None
        self.timestep = nn.Embedding(c.max_timestep + 1, e)
        self.embed_return = nn.Linear(1, e)
        self.embed_cost = nn.Linear(1, e)
        self.embed_state = nn.Linear(obs_dim, e)
        self.embed_action = nn.Linear(act_dim, e)
        self.norm = nn.LayerNorm(e)
        block = nn.TransformerEncoderLayer(e, c.heads, 4 * e, c.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(block, c.layers, enable_nested_tensor=False)
        self.gaussian = c.action_head == "gaussian"
        self.action_head = nn.Linear(e, act_dim)
        self.log_std_head = nn.Linear(e, act_dim) if self.gaussian else None
        self.cost_head = nn.Linear(e, 1)

    def forward(self, obs, act, reward_to_go, cost_to_go, timestep):
        """(actions, cost logits); the Gaussian head's actions are its means, clamped to the
        action box."""
        mean, _, cost_logits = self.distribution(obs, act, reward_to_go, cost_to_go, timestep)
        return (mean.clamp(-1.0, 1.0) if self.gaussian else mean), cost_logits

    def distribution(self, obs, act, reward_to_go, cost_to_go, timestep):
        """(action means, log-stds or None, cost logits) (B, K, A), (B, K, A), (B, K)."""
        b, k = obs.shape[:2]
        t = self.timestep(timestep.clamp(0, self.max_timestep))
        if self.cost_token_offset is not None:
            cost_to_go = self.cost_token_offset - cost_to_go
        tokens = torch.stack([self.embed_return(reward_to_go[..., None]) + t,
                              self.embed_cost(cost_to_go[..., None]) + t,
                              self.embed_state(obs) + t, self.embed_action(act) + t], dim=2)
        tokens = self.norm(tokens.reshape(b, 4 * k, -1))
        # Causal: a token sees itself and earlier ones only. Windows are padded at the end, so
        # no real token ever attends to padding.
        causal = torch.triu(torch.ones(4 * k, 4 * k, dtype=torch.bool, device=obs.device), 1)
        # is_causal=True says what torch would otherwise find out by comparing the mask with
        # its own, a host synchronisation on every forward pass on a GPU.
        h = self.transformer(tokens, mask=causal, is_causal=True).reshape(b, k, 4, -1)
        state_tokens = h[:, :, 2]
        cost_logits = self.cost_head(h[:, :, 3]).squeeze(-1)
        if not self.gaussian:
            return torch.tanh(self.action_head(state_tokens)), None, cost_logits
        return self.action_head(state_tokens), self.log_std_head(state_tokens), cost_logits


def gaussian_action_loss(mean, log_std, act, mask, temperature: float | torch.Tensor):
    """OSRL's stochastic CDT loss: -(mean log N(a; mu, sigma) + temperature * mean entropy),
    both means over the valid steps' action dimensions. Returns (loss, entropy)."""
    valid = mask.sum().clamp(min=1) * act.shape[-1]
    log_prob = (-0.5 * ((act - mean) / log_std.exp()).pow(2) - log_std
                - 0.5 * math.log(2 * math.pi))
    entropy = 0.5 * math.log(2 * math.pi * math.e) + log_std
    log_likelihood = (log_prob * mask[..., None]).sum() / valid
    mean_entropy = (entropy * mask[..., None]).sum() / valid
    return -(log_likelihood + temperature * mean_entropy), mean_entropy


def cost_prediction_loss(cost_logits, batch: SequenceBatch) -> torch.Tensor:
    """Masked BCE of "this step is costly" at each action token."""
    costly = (batch.cost > 0).float()
    bce = nn.functional.binary_cross_entropy_with_logits(cost_logits, costly, reduction="none")
    return (bce * batch.mask).sum() / batch.mask.sum().clamp(min=1)


def cdt_loss(pred_actions, cost_logits, batch: SequenceBatch, cost_weight: float):
    """Masked action MSE + cost_weight * masked BCE of "this step is costly"."""
    mask = batch.mask
    valid = mask.sum().clamp(min=1)
    action_loss = ((pred_actions - batch.act).pow(2).mean(-1) * mask).sum() / valid
    cost_loss = cost_prediction_loss(cost_logits, batch)
    return action_loss + cost_weight * cost_loss, action_loss, cost_loss


def cost_sample_weights(cost_returns: np.ndarray, offset: float) -> np.ndarray | None:
    """OSRL's episode weights max(0, offset - C); None (uniform windows) for offset 0 or when
    no episode's cost return is below the offset."""
    if offset <= 0:
        return None
    weights = np.maximum(0.0, offset - np.asarray(cost_returns, dtype=np.float64))
    return weights if weights.sum() > 0 else None


class CDT(Algorithm):
    name = "cdt"
    Config = CDTConfig
    stateful = True

    def __init__(self, config: CDTConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        self.model = CDTModel(obs_dim, act_dim, c).to(self.device)
        self.frontier = ReturnFrontier().to(self.device)
        self.temperature = LogScalar(math.log(c.init_temperature)).to(self.device)
        self.target_entropy = -float(act_dim)  # OSRL's, against a per-dimension mean entropy
        self.nets = {"model": self.model, "frontier": self.frontier,
                     "temperature": self.temperature}
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=c.lr,
                                           weight_decay=c.weight_decay)
        self.optimizers = {"model": self.optimizer}
        if self.model.gaussian:
            self.optimizers["temperature"] = torch.optim.Adam(self.temperature.parameters(),
                                                              lr=c.temperature_lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: min(1.0, (step + 1) / c.warmup_steps))
        self._augment_gap: torch.Tensor | None = None  # per episode, set in prepare_data
        self._history = None

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        rewards, costs = data.episode_returns()
        self.frontier.fit(rewards, costs)
        self.frontier.to(self.device)
        # How far a frontier episode's reward target may be raised: up to the best return of
        # the data; 0 for the other episodes (never augmented).
        gap = np.where(pareto_frontier(rewards, costs), rewards.max() - rewards, 0.0)
        self._augment_gap = torch.as_tensor(gap * self.config.reward_scale, dtype=torch.float32,
                                            device=self.device)
        return data

    def make_sampler(self, data: Dataset, device: torch.device, seed: int):
        c = self.config
        rewards, costs = data.episode_returns()
        relabelled = None
        if c.augmentation == "osrl":
            deg, max_reward, max_decrease = OSRL_AUGMENTATION.get(
                data.task, (2, float(rewards.max()), 100.0))
            relabelled = osrl_augmentation(rewards, costs, deg, max_reward, max_decrease,
                                           np.random.default_rng(seed), c.augment_percent,
                                           c.augment_min_reward, c.augment_beta)
            costs = np.r_[costs, costs[relabelled.source] + relabelled.cost_offset]
        weights = cost_sample_weights(costs, c.cost_sample_offset)
        return SequenceSampler(data, c.context, device, seed, reward_scale=c.reward_scale,
                               episode_weights=weights, relabelled=relabelled)

    def update(self, batch: SequenceBatch) -> dict[str, torch.Tensor]:
        c = self.config
        if self._augment_gap is None:
            raise RuntimeError("call prepare_data before update (it fits the return frontier)")
        self.model.train()
        reward_to_go = batch.reward_to_go
        # The share of windows with a relabelled return: OSRL's copies, numbered after the
        # dataset's episodes, or the frontier windows raised here.
        augmented = batch.episode >= len(self._augment_gap)
        if c.augmentation == "frontier":
            gap = self._augment_gap[batch.episode]
            augmented = torch.rand(len(batch), device=self.device) < c.augment_prob
            raise_by = torch.where(augmented, torch.rand(len(batch), device=self.device) * gap,
                                   0.0)
            reward_to_go = reward_to_go + raise_by[:, None] * batch.mask
        mean, log_std, cost_logits = self.model.distribution(batch.obs, batch.act, reward_to_go,
                                                             batch.kappa, batch.timestep)
        metrics = {}
        if self.model.gaussian:
            temperature = self.temperature().detach()
            action_loss, entropy = gaussian_action_loss(mean, log_std, batch.act, batch.mask,
                                                        temperature)
            cost_loss = cost_prediction_loss(cost_logits, batch)
            loss = action_loss + c.cost_loss_weight * cost_loss
            metrics = {"entropy": entropy.detach(), "temperature": temperature}
        else:
            loss, action_loss, cost_loss = cdt_loss(mean, cost_logits, batch, c.cost_loss_weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
        self.optimizer.step()
        if self.model.gaussian:
            # The bonus's weight falls while the entropy is above its target (OSRL's rule).
            loss_temperature = self.temperature() * (entropy.detach() - self.target_entropy)
            self.step(("temperature",), loss_temperature)
        self.scheduler.step()
        return {"loss": loss.detach(), "action_loss": action_loss.detach(),
                "cost_loss": cost_loss.detach(), "augmented": augmented.float().mean(), **metrics}

    # -- acting on a history -----------------------------------------------------------------------
    def reset(self, n: int, budget: float) -> None:
        steps = self.config.max_timestep + 1
        self._history = {
            "obs": np.zeros((n, steps, self.obs_dim), np.float32),
            "act": np.zeros((n, steps, self.act_dim), np.float32),
            "reward_to_go": np.zeros((n, steps), np.float32),
            "kappa": np.zeros((n, steps), np.float32),
            "length": np.zeros(n, np.int64),
            "cost_to_go": np.full(n, budget, np.float32),  # kappa, not floored at 0
            "target": np.full(n, self.frontier.target(budget) * self.config.reward_scale,
                              np.float32),
        }

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray, env_ids=None) -> np.ndarray:
        if env_ids is None:  # a single step without history (e.g. a plain call)
            self.reset(len(obs), self.budget)
            env_ids = np.arange(len(obs))
        h, k = self._history, self.config.context
        env_ids = np.asarray(env_ids)
        t = np.minimum(h["length"][env_ids], self.config.max_timestep)
        h["obs"][env_ids, t] = obs
        h["reward_to_go"][env_ids, t] = h["target"][env_ids]
        if self.config.osrl_compat:
            # The rollout's kappa where it is positive (a budget switch resets it), else the
            # overspent remainder OSRL's rollout keeps subtracting from.
            kappa = np.where(kappa > 0, kappa, h["cost_to_go"][env_ids])
            h["cost_to_go"][env_ids] = kappa
        h["kappa"][env_ids, t] = kappa
        # The window: the last k steps up to now, left-aligned and padded at the end as in
        # training; the action comes from the state token of the newest step.
        start = np.maximum(t + 1 - k, 0)
        index = np.minimum(start[:, None] + np.arange(k), self.config.max_timestep)
        rows = env_ids[:, None]

        def window(name):
            return torch.as_tensor(h[name][rows, index], device=self.device)

        timestep = torch.as_tensor(index, device=self.device)
        self.model.eval()
        pred, _ = self.model(window("obs"), window("act"), window("reward_to_go"),
                             window("kappa"), timestep)
        newest = torch.as_tensor(t - start, device=self.device)
        actions = pred[torch.arange(len(env_ids), device=self.device), newest].cpu().numpy()
        h["act"][env_ids, t] = actions
        return actions

    def observe(self, env_ids, rewards, costs) -> None:
        h = self._history
        h["target"][env_ids] -= np.asarray(rewards, np.float32) * self.config.reward_scale
        h["cost_to_go"][env_ids] -= np.asarray(costs, np.float32)
        h["length"][env_ids] += 1

    def extra_state(self) -> dict:
        return {"scheduler": self.scheduler.state_dict()}

    def load_extra_state(self, state: dict) -> None:
        if "scheduler" in state:
            self.scheduler.load_state_dict(state["scheduler"])
