"""Training-side health checks of a trained CCAC policy, from the dataset alone (no rollouts).

The failures seen on our data show up here before any evaluation episode is run: a cost critic
stuck in the flat part of its softplus, Q values far below the discounted returns the data
actually collected, an actor pinned to a corner of the action box. ``ccac diagnose`` prints
this report; nothing in it is used to select or tune a model.
"""

from __future__ import annotations

import numpy as np
import torch

from ccac.data.dataset import Dataset

FLAT_SOFTPLUS = -10.0  # softplus'(x) = sigmoid(x) < 5e-5 below this: no gradient to speak of
SATURATED = 0.99  # |a| above this: tanh's gradient is below 2%


def discounted_to_go(values: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """sum_{t' >= t} gamma^(t' - t) v_t' within each episode (float64), for every row."""
    values = np.asarray(values, dtype=np.float64)
    out = np.empty_like(values)
    running = 0.0
    for t in range(len(values) - 1, -1, -1):
        if t == len(values) - 1 or episode[t + 1] != episode[t]:
            running = 0.0
        running = values[t] + gamma * running
        out[t] = running
    return out


@torch.no_grad()
def critic_report(algo, data: Dataset, rows: int = 4096, seed: int = 0) -> dict[str, float]:
    """Health figures of a CCAC policy on ``rows`` random dataset transitions.

    * ``q_cost_data`` / ``mc_cost_data``: Q_c(s, a, kappa) at the data's actions against the
      discounted cost the data went on to collect from there (the behaviour policy's value, a
      yardstick of scale rather than the learnt policy's value);
    * ``q_reward_data`` / ``mc_reward_data``: likewise, rewards scaled as in training;
    * ``cost_flat_share``, ``reward_flat_share``: share of (row, member) pre-activations in the
      softplus's flat region (0 for a linear output);
    * ``q_cost_pi``: Q_c at the actor's deterministic action;
    * ``actor_saturated_share`` against ``data_saturated_share``: action components beyond
      +-0.99."""
    for name in ("actor", "cost_critic", "reward_critic", "kappa_scale"):
        if not hasattr(algo, name):
            raise ValueError(f"diagnose needs a CCAC policy (no {name!r} on {type(algo).__name__})")
    c = algo.config
    index = np.random.default_rng(seed).choice(len(data), size=min(rows, len(data)),
                                               replace=False)
    mc_cost = discounted_to_go(data.costs, data.episode, c.gamma)[index]
    mc_reward = discounted_to_go(data.rewards * c.reward_scale, data.episode, c.gamma)[index]
    obs, act, kappa = (algo.as_tensor(a[index]) for a in (data.observations, data.actions,
                                                         data.kappa))
    x = torch.cat([obs, algo.kappa_scale(kappa)[:, None]], dim=1)
    xa = torch.cat([x, act], dim=1)
    pi = algo.actor.sample(x, deterministic=True)

    def flat_share(critic) -> float:
        if not getattr(critic, "positive", True):
            return 0.0
        return float((critic.net(xa).squeeze(-1) < FLAT_SOFTPLUS).float().mean())

    q_cost = algo._aggregate_cost(algo.cost_critic(xa))
    q_reward = algo.reward_critic(xa).min(0).values
    q_cost_pi = algo._aggregate_cost(algo.cost_critic(torch.cat([x, pi], dim=1)))
    return {
        "q_cost_data": float(q_cost.mean()), "mc_cost_data": float(mc_cost.mean()),
        "q_reward_data": float(q_reward.mean()), "mc_reward_data": float(mc_reward.mean()),
        "cost_flat_share": flat_share(algo.cost_critic),
        "reward_flat_share": flat_share(algo.reward_critic),
        "q_cost_pi": float(q_cost_pi.mean()), "kappa_data": float(kappa.mean()),
        "actor_saturated_share": float((pi.abs() > SATURATED).float().mean()),
        "data_saturated_share": float((act.abs() > SATURATED).float().mean()),
    }
