"""The settings of data collection (``ccac collect``), importable without torch: the workflow
checks a grid's collection settings when it loads."""

from __future__ import annotations

from dataclasses import dataclass

from ccac.config import apply_overrides


@dataclass(frozen=True)
class CollectConfig:
    """Settings of the online learner and the trajectory buffer (override with --set key=value)."""

    n_envs: int = 8                 # envs stepped side by side; one batched policy call per step
    steps_per_epoch: int = 8000     # env steps between PPO updates (all envs together)
    schedule_start: float = 0.1     # share of training where the cost limit starts moving
    schedule_end: float = 0.9       # share of training where it reaches its final value
    cost_limit_start: float | None = None  # None: the task's value (docs/reference/data.md)
    cost_limit_end: float | None = None
    hidden: int = 64                # width of the two hidden layers of actor and critics
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    init_log_std: float = -0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_ratio: float = 0.2
    update_epochs: int = 10
    minibatch_size: int = 1000
    target_kl: float = 0.02         # stop the epoch's policy updates once KL exceeds 1.5x this
    lagrangian_lr: float = 0.05     # multiplier step per unit of mean episode cost over the limit
    lagrangian_init: float = 0.0
    buffer_capacity: int = 2000     # episodes kept; thinned on a grid when 1.5x full
    max_per_cell: int = 0           # final 60x50 grid filter cap per cell; 0 keeps the buffer as is

    @classmethod
    def from_overrides(cls, overrides: list[str]) -> "CollectConfig":
        return apply_overrides(cls(), overrides)
