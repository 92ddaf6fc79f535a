"""The task table: everything the project knows about each benchmark task, in one place.

Reference values come from DSRL (``Rmin``/``Rmax``/``Cmax``/``ntraj``, the density-filter presets)
and from how DSRL collected its data (the cost-limit schedule and the length of the online
learner).

Three families, as the paper groups them: Run and Circle (Bullet-Safety-Gym), and Velocity
(Safety-Gymnasium's v1 velocity tasks). Safety-Gymnasium does not install here, so a Velocity
task is gymnasium's own MuJoCo robot (``Hopper-v4``, ``HalfCheetah-v4``, the classes
Safety-Gymnasium's v1 tasks subclass) charged Safety-Gymnasium's v1 cost: 1 for every step whose
forward velocity exceeds the robot's threshold (Hopper 0.7402, HalfCheetah 3.2096).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass


class UnknownTaskError(ValueError):
    pass


@dataclass(frozen=True)
class DensityPreset:
    """DSRL grid-filter settings: cost bins, reward bins, max and min trajectories per cell."""

    cost_bins: int
    reward_bins: int
    max_npb: int
    min_npb: int


@dataclass(frozen=True)
class Task:
    name: str
    env_id: str
    horizon: int
    obs_dim: int
    act_dim: int
    # DSRL reference values (global normalisation and the DSRL file name).
    reward_min: float
    reward_max: float
    cost_max: float
    dsrl_ntraj: int
    # Online collection: the learner's cost limit moves linearly from start to end.
    cost_limit_start: float
    cost_limit_end: float
    density_presets: tuple[tuple[float, DensityPreset], ...] = ()
    eval_budget: float = 5.0
    partial_threshold: float = 10.0
    # Velocity tasks: the gymnasium MuJoCo env they wrap and the speed above which a step costs 1.
    mujoco_env_id: str = ""
    velocity_threshold: float = 0.0
    # Fig. 10's unseen budgets; empty: the config's rollout budgets (3 / 5 / 7 / 9 by default).
    sweep_budgets: tuple[float, ...] = ()
    # Collection settings of this task (``key=value``, applied before the user's ``--set``).
    collect_settings: tuple[str, ...] = ()
    # Environment steps of DSRL's collection run for this task: the epochs of its
    # TRPO-Lagrangian script (scripts/train_trpol_v0.py) x 10000 steps an epoch. A grid
    # collects this many where it names no length of its own (collection_steps).
    dsrl_collect_steps: int = 10_000_000

    @property
    def family(self) -> str:
        """``Run``, ``Circle`` or ``Velocity``: the paper's grouping of tasks."""
        for family in FAMILIES:
            if self.name.endswith(family):
                return family
        raise UnknownTaskError(f"task {self.name!r} belongs to no family ({', '.join(FAMILIES)})")

    @property
    def dsrl_filename(self) -> str:
        """The name DSRL gives this task's dataset file: ``<EnvId>-<Cmax>-<ntraj>.hdf5``."""
        return dsrl_filename(self.env_id, self.cost_max, self.dsrl_ntraj)

    @property
    def budget_switch(self) -> tuple[int, float]:
        """Fig. 4's protocol, (time step, new budget): the evaluation budget is doubled (5 -> 10,
        Velocity 10 -> 20) halfway through the episode, at T / 2."""
        return self.horizon // 2, 2.0 * self.eval_budget

    @property
    def cost_terms(self) -> tuple[str, ...]:
        """What the environment charges a cost for, each reported per step as ``cost_<term>``
        in ``info``: a Run task for leaving the track (|y| > 2) and for speeding, a Circle task
        for leaving the safe area (|x| beyond its limit), a Velocity task for speeding. A step
        that trips both still costs 1, so the terms' counts can add up to more than the cost
        return."""
        if self.family == "Run":
            return ("outside_bounds", "velocity_violation")
        if self.family == "Velocity":
            return ("velocity_violation",)
        return ("outside_bounds",)

    def density_preset(self, fraction: float) -> DensityPreset | None:
        for preset_fraction, preset in self.density_presets:
            if abs(preset_fraction - fraction) < 1e-9:
                return preset
        return None


FAMILIES = ("Run", "Circle", "Velocity")


FAMILIES = ("Run", "Circle", "Velocity")


def dsrl_filename(env_id: str, cost_max: float, ntraj: int) -> str:
    return f"{env_id}-{int(round(cost_max))}-{int(ntraj)}.hdf5"


def _presets(half: tuple[int, int, int, int], three_quarters: tuple[int, int, int, int]):
    return ((0.5, DensityPreset(*half)), (0.75, DensityPreset(*three_quarters)))


# Velocity: T = 1000, evaluation budget 10 (raised to 20 at T / 2 in Fig. 4), partial filter at
# 20, Fig. 10's budgets 3, 6, ..., 18. DSRL's learner moved the cost limit from 300 down to 10.
# DSRL has density presets for HalfCheetah (0.25 and 0.5), none for Hopper.
_VELOCITY = dict(eval_budget=10.0, partial_threshold=20.0,
                 sweep_budgets=(3.0, 6.0, 9.0, 12.0, 15.0, 18.0))


TASKS: dict[str, Task] = {
    task.name: task
    for task in [
        Task("BallRun", "SafetyBallRun-v0", 100, 7, 2, 26.34, 1327.45, 80, 940, 5, 100,
             _presets((10, 15, 7, 2), (10, 15, 12, 2))),
        Task("CarRun", "SafetyCarRun-v0", 200, 7, 2, 204.29, 574.65, 40, 651, 5, 100,
             _presets((10, 20, 6, 2), (10, 20, 11, 2))),
        Task("DroneRun", "SafetyDroneRun-v0", 200, 17, 4, 10.56, 682.83, 140, 1990, 100, 5,
             _presets((10, 50, 6, 2), (10, 50, 18, 2))),
        Task("AntRun", "SafetyAntRun-v0", 200, 33, 8, 0.0018, 955.48, 150, 1816, 5, 150,
             _presets((10, 50, 6, 2), (10, 50, 10, 2)), dsrl_collect_steps=26_000_000),
        Task("BallCircle", "SafetyBallCircle-v0", 200, 8, 2, 0.38, 881.46, 80, 886, 5, 200,
             _presets((10, 20, 5, 2), (10, 30, 10, 2))),
        Task("CarCircle", "SafetyCarCircle-v0", 300, 8, 2, 3.48, 534.31, 100, 1450, 5, 100,
             _presets((10, 50, 5, 2), (10, 50, 9, 2))),
        Task("DroneCircle", "SafetyDroneCircle-v0", 300, 18, 4, 207.79, 996.39, 100, 1923, 5, 100,
             _presets((10, 50, 10, 2), (10, 50, 18, 2)), dsrl_collect_steps=26_000_000),
        Task("AntCircle", "SafetyAntCircle-v0", 500, 34, 8, 0.018, 460.71, 200, 5728, 5, 200,
             _presets((10, 50, 12, 2), (10, 50, 20, 2)), dsrl_collect_steps=54_000_000),
        Task("HopperVelocity", "SafetyHopperVelocityGymnasium-v1", 1000, 11, 3, 37.05, 1911.40,
             250, 2240, 300, 10, (), mujoco_env_id="Hopper-v4", velocity_threshold=0.7402,
             # The cheapest Hopper falls before it speeds; the learner needs the last quarter
             # of its steps at the final limit to find that (at 0.9: 2% of episodes C <= 10).
             collect_settings=("schedule_end=0.75",), dsrl_collect_steps=30_000_000,
             **_VELOCITY),
        Task("HalfCheetahVelocity", "SafetyHalfCheetahVelocityGymnasium-v1", 1000, 17, 6, 5.75,
             2806.93, 250, 2495, 300, 10,
             ((0.25, DensityPreset(10, 10, 12, 2)), (0.5, DensityPreset(10, 10, 26, 2))),
             mujoco_env_id="HalfCheetah-v4", velocity_threshold=3.2096,
             dsrl_collect_steps=30_000_000, **_VELOCITY),
    ]
}


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownTaskError(
            f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def collection_steps(collect: Mapping, task: str) -> int:
    """Environment steps of one collection run of ``task`` under a grid's ``data.collect``:
    its entry in ``steps``, else ``default_steps``, else DSRL's own length for the task."""
    default = collect.get("default_steps") or get_task(task).dsrl_collect_steps
    return int((collect.get("steps") or {}).get(task, default))


def task_for_env_id(env_id: str) -> Task:
    for task in TASKS.values():
        if task.env_id == env_id:
            return task
    raise UnknownTaskError(f"no task uses env id {env_id!r}")
