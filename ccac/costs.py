"""What a job costs, from the measured costs of workflow/costs.yaml: one model for the
workflow's time limits (workflow/rules/common.smk) and the hours of benchmarks/grid_cost.py.

Torch-free, so Snakemake reads it when it builds its jobs. A cost is in milliseconds of work:
a training update, a generator step, a rollout's act calls and environment steps. On the CPU
the measured one-thread figures; on a GPU, where no update has been measured, an estimate: an
update of these small networks is bound by kernel launches (operators that launch work x
``gpu_launch_us``) or by its matrix products at ``gpu_tflops``, whichever is longer.
"""

from __future__ import annotations

import math

from ccac.tasks import get_task


def gpu_update_ms(costs: dict, ops: float, gflop: float) -> float:
    """The estimated ms of one update on a GPU from its operator count and GFLOP."""
    return max(ops * costs["gpu_launch_us"] / 1000, gflop / costs["gpu_tflops"])


def update_ms(costs: dict, entry: dict, on_gpu: bool = False, runs: int = 1) -> float:
    """ms of one training update of ``runs`` runs of a grid entry (several: stacked, one
    batched update for all): its own measured ``costs`` where it resizes its algorithm
    (``update_ms``, on a GPU ``update_ops`` and ``update_gflop``), else its algorithm's. On
    the CPU the runs' updates cost what they cost apart; on a GPU the stacked update launches
    what one run's does, over ``runs`` times the FLOPs."""
    algo, own = entry["algo"], entry.get("costs") or {}
    if on_gpu:
        return gpu_update_ms(costs, own.get("update_ops", costs["update_ops"][algo]),
                             runs * own.get("update_gflop", costs["update_gflop"][algo]))
    return runs * own.get("update_ms", costs["update_ms"][algo])


def generator_update_ms(costs: dict, on_gpu: bool = False, runs: int = 1) -> float:
    """ms of one generator pre-training step of ``runs`` generators (stacked as above)."""
    if on_gpu:
        return gpu_update_ms(costs, costs["generator_update_ops"],
                             runs * costs["generator_update_gflop"])
    return runs * costs["generator_update_ms"]


def rollout_ms(costs: dict, entry: dict, task: str, budgets: int, episodes: int) -> float:
    """One rollout's work: every budget's episodes step together through the horizon, one act
    call per 10 episodes a step (the measured call is on 10 states) and every environment's
    step. At the CPU's act figures: the planners' act calls have not been measured on a GPU,
    so theirs is an upper bound there."""
    own = entry.get("costs") or {}
    act = own.get("act_ms", costs["act_ms"][entry["algo"]]) * math.ceil(episodes / 10)
    return budgets * get_task(task).horizon * (act + episodes * costs["env_step_ms"][task])


def job_minutes(costs: dict, milliseconds: float, attempt: int = 1,
                max_minutes: int | None = None) -> int:
    """A job's time limit: the work times the margin (a slower CPU, a busy node) plus the
    start-up, times the attempt's number (a retry of a job killed at its limit resumes from
    its checkpoint, so it gets the limit again on top), and at most ``max_minutes`` (a
    partition's longest limit)."""
    minutes = math.ceil((costs["start_minutes"] + costs["margin"] * milliseconds / 60000)
                        * attempt)
    return minutes if max_minutes is None else min(minutes, max_minutes)


def attempts_needed(costs: dict, milliseconds: float, max_minutes: int | None) -> int:
    """The attempts of at most ``max_minutes`` each that a resumable job of this work needs
    (1 without a limit): each resumes from the last checkpoint of the one before."""
    if max_minutes is None:
        return 1
    return math.ceil(job_minutes(costs, milliseconds) / max_minutes)
