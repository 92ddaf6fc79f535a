"""Pieces the fixed-threshold Lagrangian baselines share (docs/reference/baselines-osrl.md).

A budget kappa on the episode's cost return becomes a threshold on the discounted cost value:
a policy that spends kappa evenly over a T-step episode has Q_c = (kappa / T) sum_t gamma^t =
kappa (1 - gamma^T) / ((1 - gamma) T). The multiplier that enforces Q_c <= threshold is a PID
controller on the constraint violation (Stooke et al., 2020) in the form of OSRL's
``PIDLagrangian`` (osrl/common/net.py): the integral term is the classic dual ascent, the
proportional and derivative terms damp its oscillations, and OSRL rectifies the
proportional term, so a satisfied constraint does not cancel the integral.

BCQ-Lag and BEAR-Lag also share OSRL's critics: a reward and a cost critic, each two groups of
``critics / 2`` networks (OSRL's ``EnsembleDoubleQCritic``, ``num_q=2``: four networks),
bootstrapped on the soft-clipped pair of group minima at the best of ``samples`` proposed
next actions.

``osrl_compat`` (true by default: the entry runs as OSRL's code, which produced the paper's
baseline numbers): where OSRL's code departs from what its method asks of a cost critic,
``osrl_compat: false`` (the ``bcq_lag_fixed`` and ``bear_lag_fixed`` variants) gives the
consistent form:

- the cost backup stops at episode ends (OSRL bootstraps Q_c across them, c + gamma Q_c');
- the cost critics' soft clipping leans to the pessimistic side, lambda max + (1 - lambda) min
  (OSRL applies the reward's rule, lambda min + (1 - lambda) max, an optimistic cost);
- the actor and the PID controller read the largest of the cost networks (OSRL: the least).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ccac.algos.configs import SoftClippedLagrangianConfig
from ccac.algos.base import Algorithm
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.tasks import get_task


def q_threshold(budget: float, gamma: float, horizon: int) -> float:
    """The per-step Q_c threshold kappa (1 - gamma^T) / ((1 - gamma) T) for a budget kappa."""
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon}")
    if gamma >= 1.0:
        return float(budget)
    return float(budget) * (1.0 - gamma**horizon) / ((1.0 - gamma) * horizon)


class PIDLagrangian:
    """lambda = max(0, KP max(0, e) + KI I + KD max(0, e - e_prev)) with e the mean violation
    Q_c - threshold of a batch and I = max(0, I + e) its running sum (OSRL's form).
    ``rectified_p=False`` gives Stooke et al.'s proportional term KP e, which can cancel the
    integral while the constraint holds.

    The state is 0-d float64 tensors on the violation's device, so an update step never waits
    for the device (the arithmetic is a Python float's, so a CPU run matches one in floats bit
    for bit). The state is saved with a checkpoint through ``state()`` / ``load()``."""

    def __init__(self, kp: float = 0.1, ki: float = 0.003, kd: float = 0.001,
                 rectified_p: bool = True):
        self.kp, self.ki, self.kd, self.rectified_p = kp, ki, kd, rectified_p
        zero = torch.zeros((), dtype=torch.float64)
        self.integral, self.previous, self.value = zero, zero, zero

    def update(self, violation: torch.Tensor | float) -> torch.Tensor:
        """Feed one batch's mean Q_c - threshold; returns the new multiplier (0-d float64)."""
        violation = torch.as_tensor(violation, dtype=torch.float64,
                                    device=getattr(violation, "device", self.integral.device))
        self.integral = (self.integral.to(violation.device) + violation).clamp_min(0.0)
        derivative = (violation - self.previous.to(violation.device)).clamp_min(0.0)
        self.previous = violation
        proportional = violation.clamp_min(0.0) if self.rectified_p else violation
        self.value = (self.kp * proportional + self.ki * self.integral
                      + self.kd * derivative).clamp_min(0.0)
        return self.value

    def state(self) -> dict:
        return {"integral": self.integral, "previous": self.previous, "value": self.value}

    def load(self, state: dict) -> None:
        """Restore ``state()`` (tensors, or the floats of older checkpoints)."""
        self.integral, self.previous, self.value = (
            torch.as_tensor(state[key], dtype=torch.float64)
            for key in ("integral", "previous", "value"))


class FixedThresholdAlgorithm(Algorithm):
    """A baseline trained for one budget: ``prepare_data`` turns the budget into the per-step
    Q_c threshold (the horizon comes from the dataset's task), and a PID multiplier, if the
    algorithm sets ``self.pid``, is saved with its checkpoints."""


    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._cost_threshold: float | None = None
        self.pid: PIDLagrangian | None = None

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        self._cost_threshold = q_threshold(self.budget, self.config.gamma,
                                           get_task(data.task).horizon)
        return data

    @property
    def cost_threshold(self) -> float:
        if self._cost_threshold is None:
            raise RuntimeError("call prepare_data before update (it sets the cost threshold)")
        return self._cost_threshold

    def extra_state(self) -> dict:
        return {} if self.pid is None else {"lagrangian": self.pid.state()}

    def load_extra_state(self, state: dict) -> None:
        if self.pid is not None and "lagrangian" in state:
            self.pid.load(state["lagrangian"])


# ------------------------------------------------------------------------------------------------
# The soft-clipped double-Q critics of BCQ-Lag and BEAR-Lag


def soft_clipped(q: torch.Tensor, weight: float, pessimistic_high: bool = False) -> torch.Tensor:
    """weight min_j Q^j + (1 - weight) max_j Q^j over the ensemble axis 0. For a cost, where
    high is pessimistic, ``pessimistic_high`` swaps the roles: weight max + (1 - weight) min."""
    low, high = q.min(0).values, q.max(0).values
    if pessimistic_high:
        low, high = high, low
    return weight * low + (1.0 - weight) * high


def group_minima(q: torch.Tensor) -> torch.Tensor:
    """(E, ...) values of two groups of E / 2 networks -> (2, ...): each group's minimum (what
    OSRL's ``EnsembleDoubleQCritic.predict`` returns as its pair q1, q2)."""
    first, second = q.chunk(2, dim=0)
    return torch.stack([first.min(0).values, second.min(0).values])


def soft_clipped_value(critic: Callable, sa: torch.Tensor, config: SoftClippedLagrangianConfig,
                       cost: bool) -> torch.Tensor:
    """The soft-clipped pair of group minima of ``critic`` at ``sa``; a cost critic leans to
    its pessimistic side unless ``osrl_compat``."""
    return soft_clipped(group_minima(critic(sa)), config.clip_lambda,
                        pessimistic_high=cost and not config.osrl_compat)


@torch.no_grad()
def soft_clipped_targets(batch: Batch, propose: Callable[[torch.Tensor], torch.Tensor],
                         reward_critic: Callable, cost_critic: Callable,
                         config: SoftClippedLagrangianConfig,
                         propose_cost: Callable[[torch.Tensor], torch.Tensor] | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """(y_r, y_c) as OSRL's BCQ-L and BEAR-L form them: each critic draws its own ``samples``
    next actions from ``propose(s')`` (the cost critic from ``propose_cost`` if given: a
    proposer whose draws were made in advance), soft-clips its target networks' pair and takes
    the most over the proposals. The cost backup stops at episode ends unless ``osrl_compat``."""
    n, k = len(batch), config.samples
    next_s = batch.next_obs.repeat_interleave(k, dim=0)
    not_done = 1.0 - batch.done

    def best_proposal(critic, cost):
        proposer = propose_cost if cost and propose_cost is not None else propose
        sa = torch.cat([next_s, proposer(next_s)], dim=1)
        return soft_clipped_value(critic, sa, config, cost).view(n, k).max(1).values

    y_r = (config.reward_scale * batch.reward
           + config.gamma * not_done * best_proposal(reward_critic, cost=False))
    cost_not_done = 1.0 if config.osrl_compat else not_done
    y_c = batch.cost + config.gamma * cost_not_done * best_proposal(cost_critic, cost=True)
    return y_r, y_c


def cost_member(q_cost: torch.Tensor, osrl_compat: bool) -> torch.Tensor:
    """The value a cost ensemble ``(E, ...)`` stands for: its largest network (pessimistic),
    or OSRL's least with ``osrl_compat``."""
    return q_cost.min(0).values if osrl_compat else q_cost.max(0).values


def actor_values(reward_critic: Callable, cost_critic: Callable, sa: torch.Tensor,
                 config: SoftClippedLagrangianConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q_r, Q_c) the actor and the PID read at ``sa``: the least reward network and the
    largest cost network (the least, OSRL's, with ``osrl_compat``); gradients reach ``sa``
    only."""
    q_r = reward_critic(sa, detach_params=True).min(0).values
    return q_r, cost_member(cost_critic(sa, detach_params=True), config.osrl_compat)
