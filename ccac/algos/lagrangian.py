"""Pieces the fixed-threshold Lagrangian baselines share (SPEC 6).

A budget kappa on the episode's cost return becomes a threshold on the discounted cost value:
a policy that spends kappa evenly over a T-step episode has Q_c = (kappa / T) sum_t gamma^t =
kappa (1 - gamma^T) / ((1 - gamma) T). The multiplier that enforces Q_c <= threshold is a PID
controller on the constraint violation (Stooke et al., 2020), as in the OSRL baselines: the
integral term is the classic dual ascent, the proportional and derivative terms damp its
oscillations.
"""

from __future__ import annotations

from dataclasses import dataclass

from ccac.algos.base import Algorithm
from ccac.data.dataset import Dataset
from ccac.tasks import get_task


def q_threshold(budget: float, gamma: float, horizon: int) -> float:
    """The per-step Q_c threshold kappa (1 - gamma^T) / ((1 - gamma) T) for a budget kappa."""
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon}")
    if gamma >= 1.0:
        return float(budget)
    return float(budget) * (1.0 - gamma**horizon) / ((1.0 - gamma) * horizon)


@dataclass
class PIDLagrangian:
    """lambda = max(0, KP e + KI I + KD max(0, e - e_prev)) with e the mean violation
    Q_c - threshold of a batch and I = max(0, I + e) its running sum.

    Plain floats: one call per update, on values the caller has detached. The state is saved
    with a checkpoint through ``state()`` / ``load()``."""

    kp: float = 0.1
    ki: float = 0.003
    kd: float = 0.001
    integral: float = 0.0
    previous: float = 0.0
    value: float = 0.0

    def update(self, violation: float) -> float:
        """Feed one batch's mean Q_c - threshold; returns the new multiplier."""
        violation = float(violation)
        self.integral = max(0.0, self.integral + violation)
        derivative = max(0.0, violation - self.previous)
        self.previous = violation
        self.value = max(0.0, self.kp * violation + self.ki * self.integral
                         + self.kd * derivative)
        return self.value

    def state(self) -> dict:
        return {"integral": self.integral, "previous": self.previous, "value": self.value}

    def load(self, state: dict) -> None:
        self.integral, self.previous = state["integral"], state["previous"]
        self.value = state["value"]


class FixedThresholdAlgorithm(Algorithm):
    """A baseline trained for one budget: ``prepare_data`` turns the budget into the per-step
    Q_c threshold (the horizon comes from the dataset's task), and a PID multiplier, if the
    algorithm sets ``self.pid``, is saved with its checkpoints."""

    budget_adaptive = False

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
