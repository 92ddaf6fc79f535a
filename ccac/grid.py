"""A grid file's experiment, expanded: its training runs, the tasks, data filters and fractions
each method runs on, the budgets of a task's rollouts, which runs train beside a generator,
and what each job costs (``workflow/costs.yaml``, through ``ccac.costs``).

Torch-free: the workflow builds its jobs from it when it loads (workflow/rules/common.smk)
and ``benchmarks/grid_cost.py`` prices a grid with it, so both expand a grid alike. The grid
mapping is the one the workflow's schema checked and completed
(workflow/schemas/config.schema.yaml).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import cached_property

from ccac import costs as job_costs
from ccac.algos.registry import get_config_class
from ccac.config import apply_overrides
from ccac.tasks import collection_steps, get_task

# The settings an update's cost does not depend on, for telling whether an entry resizes its
# algorithm: an entry that sets one of the others is still priced at the measured default
# sizes unless it gives its own measured costs.
SIZE_SETTINGS = frozenset({"batch_size", "hidden_dim", "embed_dim", "layers", "heads", "width",
                           "plan_samples", "samples", "critics", "horizon", "diffusion_steps"})


def fraction_label(value) -> str:
    """The text of a data fraction in paths and wildcards: 1.0 -> "1.0", 0.75 -> "0.75"."""
    return repr(float(value))


@dataclass(frozen=True)
class Run:
    """One training run of the grid, named as its output paths name it."""

    task: str
    method: str
    filter: str
    fraction: str  # fraction_label's text
    seed: int

    def wildcards(self) -> dict:
        return asdict(self)


class Grid:
    """A grid mapping (a parsed grid file) and, for pricing its jobs, the measured costs."""

    def __init__(self, config: Mapping, costs: Mapping | None = None):
        self.config = config
        self.costs = costs
        self.tasks = list(config["tasks"])
        self.seeds = [int(seed) for seed in config["seeds"]]
        self.fractions = [fraction_label(f) for f in config["fractions"]]
        self.filters = list(config["filters"])
        self.methods = list(config["methods"])
        self._settings: dict[str, object] = {}

    # --- the runs ------------------------------------------------------------------------

    def entry(self, method: str) -> Mapping:
        return self.config["methods"][method]

    def algo(self, method: str) -> str:
        return self.entry(method)["algo"]

    def method_tasks(self, method: str) -> list[str]:
        """The grid's tasks this method runs on (its entry may restrict them)."""
        allowed = self.entry(method).get("tasks", self.tasks)
        return [task for task in self.tasks if task in allowed]

    def method_filters(self, method: str) -> list[str]:
        """The grid's data filters this method runs on (its entry may restrict them)."""
        allowed = self.entry(method).get("filters", self.filters)
        return [name for name in self.filters if name in allowed]

    def method_fractions(self, method: str) -> list[str]:
        """The grid's data fractions this method runs on (its entry may restrict them)."""
        allowed = {fraction_label(f) for f in self.entry(method).get("fractions",
                                                                      self.fractions)}
        return [fraction for fraction in self.fractions if fraction in allowed]

    def runs(self) -> list[Run]:
        """Every training run, tasks outermost, then methods, filters, fractions and seeds."""
        return [Run(task, method, data, fraction, seed)
                for task in self.tasks
                for method in self.methods if task in self.method_tasks(method)
                for data in self.method_filters(method)
                for fraction in self.method_fractions(method)
                for seed in self.seeds]

    # --- a method's settings -------------------------------------------------------------

    def settings(self, method: str):
        """The method's algorithm settings: its algorithm's defaults with its overrides."""
        if method not in self._settings:
            overrides = self.entry(method).get("overrides") or {}
            self._settings[method] = apply_overrides(
                get_config_class(self.algo(method))(),
                [f"{key}={value}" for key, value in overrides.items()])
        return self._settings[method]

    def uses_generator(self, method: str) -> bool:
        """Whether the method's runs train beside a pre-trained generator, as its algorithm's
        settings say (CCAC's, unless its OOD pairs come from elsewhere)."""
        return bool(getattr(self.settings(method), "uses_generator", False))

    def resized(self, method: str) -> bool:
        """Whether the entry sets a size other than its algorithm's default."""
        defaults = get_config_class(self.algo(method))()
        return any(key in SIZE_SETTINGS and str(value) != str(getattr(defaults, key, value))
                   for key, value in (self.entry(method).get("overrides") or {}).items())

    def eval_every(self, method: str) -> int | None:
        """Steps between the method's periodic evaluations: its own `eval_every` where it sets
        one (null: none), else `train.eval_every`."""
        entry = self.entry(method)
        return entry["eval_every"] if "eval_every" in entry else (
            self.config["train"].get("eval_every"))

    # --- per task ------------------------------------------------------------------------

    def rollout_budgets(self, task: str) -> list[float]:
        """The budgets a rollout on ``task`` runs at, ascending: the grid's for the task, else
        the task table's, else the grid's `budgets`; always with the task's evaluation budget
        (Table 1 reads it)."""
        spec = get_task(task)
        rollout = self.config["rollout"]
        chosen = ((rollout.get("task_budgets") or {}).get(task) or spec.sweep_budgets
                  or rollout["budgets"])
        return sorted({float(b) for b in chosen} | {float(spec.eval_budget)})

    def collection_steps(self, task: str) -> int:
        return collection_steps(self.config["data"]["collect"], task)

    # --- what jobs cost (ms of work; ccac.costs turns them into time limits) -----------------

    @cached_property
    def device(self) -> str:
        """`train.device`, which every torch stage takes (train, train-generator, rollout)."""
        return str((self.config.get("train") or {}).get("device", "auto"))

    @cached_property
    def on_gpu(self) -> bool:
        """Whether torch jobs are priced from GPU figures: `train.device` names CUDA (`auto`
        and `cpu` are priced from the CPU's, an upper bound on a GPU)."""
        return self.device.startswith("cuda")

    def rollout_ms(self, method: str, task: str, budgets: int, episodes: int) -> float:
        return job_costs.rollout_ms(self.costs, self.entry(method), task, budgets, episodes)

    def train_ms(self, method: str, task: str, runs: int = 1, on_gpu: bool | None = None
                 ) -> float:
        """The work of ``runs`` training runs in one job: their updates (stacked, when
        several) and their periodic evaluations."""
        on_gpu = self.on_gpu if on_gpu is None else on_gpu
        steps = int(self.entry(method)["steps"])
        work = steps * job_costs.update_ms(self.costs, self.entry(method), on_gpu, runs)
        every = self.eval_every(method)
        if every:
            train = self.config["train"]
            budgets = len(train.get("eval_budgets") or [None])
            episodes = int(train.get("eval_episodes") or 5)
            work += runs * (steps // every) * self.rollout_ms(method, task, budgets, episodes)
        return work

    def generator_ms(self, runs: int = 1, on_gpu: bool | None = None) -> float:
        """The work of ``runs`` generators' pre-training in one job (alike for every dataset)."""
        on_gpu = self.on_gpu if on_gpu is None else on_gpu
        return (int(self.config["generator"]["steps"])
                * job_costs.generator_update_ms(self.costs, on_gpu, runs))

    def rollout_job_ms(self, method: str, task: str) -> float:
        """The work of one rollout job: the task's every budget, the grid's episodes each."""
        return self.rollout_ms(method, task, len(self.rollout_budgets(task)),
                               int(self.config["rollout"]["episodes"]))

    def collect_ms(self, task: str) -> float:
        """The work of one collection run of ``task``."""
        return self.collection_steps(task) * self.costs["collect_step_ms"][task]
