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
