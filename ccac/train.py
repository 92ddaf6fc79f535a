"""The one training loop shared by every algorithm.

``train_runs(spec)`` takes a :class:`~ccac.spec.RunSpec` whole: it settles the spec (``Job``:
the algorithm's config, the dataset, budget, steps, device), builds each run as it would be
built alone (``PolicyRun``), and runs ``steps`` gradient steps on uniform minibatches, one run
through its ``TrainingLoop`` or K runs stacked through ``run_together``. ``train`` and
``train_stacked`` are its keyword front doors for code. Each run directory gets

    config.json     what was run: algorithm, its config, task, budget, seed, steps, data, device
    train_log.csv   one row per log interval: step, elapsed seconds, mean update metrics
    train.log       the same as text, plus a header (also printed to stdout)
    policy.pt       the trained weights, written only when training finished
    checkpoint.pt   with ``checkpoint_every``: weights, optimiser and RNG states, step, log so far
    eval_log.csv    with ``eval_every``: periodic rollouts per budget (training curves only)

Every file is written under a temporary name and renamed, so a killed run never leaves a
half-written file, and ``policy.pt`` exists only for finished runs. Rerunning a command with
``checkpoint_every`` resumes from ``checkpoint.pt``; on CPU the result equals an unbroken run.
"""

from __future__ import annotations

import json
import random
import sys
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ccac.algos.base import Algorithm, get_algorithm
from ccac.algos.registry import DEFAULT_STEPS, STACKED
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.sampling import TransitionSampler, stack_batches
from ccac.io import save_torch, write_csv, write_text
from ccac.runtime import (ResumeError, TrainingLoop, flush_denormals, plain, resolve_device,
                          rng_state, run_together, seed_everything, set_rng_state,
                          torch_stream, with_torch_stream)
from ccac.spec import RunSpec
from ccac.tasks import get_task


# What a run writes before policy.pt; a failed run without a checkpoint removes them.
RUN_FILES = ("config.json", "train.log", "train_log.csv", "eval_log.csv")


@contextmanager
def unfinished_run_removed_on_failure(out: Path):
    """Create ``out``; if the block fails, leave no run folder that looks like a result.

    With a checkpoint to resume from, everything stays (the same command resumes). Without
    one, the run's files go, and so does ``out`` if this run created it; unless the failure
    came before this run wrote its config.json, while ``out`` still holds a finished run (whose
    policy.pt is removed only when this run's config.json replaces its own)."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield
    except BaseException:
        if (out / "policy.pt").exists():
            pass
        elif (out / "checkpoint.pt").exists():
            print(f"note: {out}: checkpoint.pt kept; the same command resumes from it",
                  file=sys.stderr)
        else:
            for name in RUN_FILES:
                (out / name).unlink(missing_ok=True)
            if created and not any(out.iterdir()):
                out.rmdir()
            print(f"note: {out}: the unfinished run's files removed", file=sys.stderr)
        raise


# Periodic evaluation episodes start from states no final rollout (seed 1000 + s) shares.
EVAL_SEED_OFFSET = 1_000_000


class PeriodicEvaluation:
    """Rollouts during training, for training curves (Fig. 9) only: the saved model is always
    the final one, never the one that did best here.

    Each row is one budget at one step: the mean returns, both normalisations (the paper's
    against ``data``, the training dataset: NaN at a budget no trajectory of it satisfies, as
    under the partial filter) and, for an algorithm with ``evaluation_metrics(data, budgets)``
    (CCAC), what it reports of its critics and multipliers at that budget, from the dataset.

    The envs re-seed numpy's and python's global generators, so their states are restored
    afterwards: a run with evaluation draws the same batches as one without.
    """

    def __init__(self, task, budgets, episodes: int, seed: int, data=None):
        self.task, self.budgets, self.episodes, self.seed = task, list(budgets), episodes, seed
        self.data = data
        self.returns = None if data is None else data.episode_returns()
        self.pool = None

    def __call__(self, agent, step: int) -> list[dict]:
        from ccac import metrics
        from ccac.envs import EnvPool
        from ccac.rollout import run_episodes

        saved = np.random.get_state(), random.getstate()
        try:
            if self.pool is None:
                self.pool = EnvPool(self.task, self.episodes, self.seed)
            table = run_episodes(agent, self.task, self.budgets, self.episodes, self.seed,
                                 pool=self.pool)
        finally:
            np.random.set_state(saved[0])
            random.setstate(saved[1])
        extras = {}
        if self.data is not None and hasattr(agent, "evaluation_metrics"):
            extras = agent.evaluation_metrics(self.data, self.budgets)
        rows = []
        for budget, group in table.groupby("budget"):
            reward, cost = group["reward_return"].to_numpy(), group["cost_return"].to_numpy()
            reward_dsrl, cost_dsrl = metrics.dsrl_normalise(reward, cost, budget, self.task)
            # The two definitions share their cost normalisation; the paper's reward needs a
            # range of the data's trajectories within the budget (NaN without one).
            reward_paper = float("nan")
            if self.returns is not None:
                try:
                    low, high = metrics.paper_reference(*self.returns, budget)
                    reward_paper = float(metrics.paper_normalise(reward, cost, budget, low,
                                                                 high)[0].mean())
                except ValueError:  # no trajectory within the budget, or an empty range
                    pass
            rows.append({"step": step, "budget": budget, "reward_return": reward.mean(),
                         "cost_return": cost.mean(), "reward_norm": reward_paper,
                         "cost_norm": cost_dsrl.mean(), "reward_norm_dsrl": reward_dsrl.mean(),
                         "cost_norm_dsrl": cost_dsrl.mean(), **extras.get(float(budget), {})})
        return rows

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()


# Fields of config.json that must match for a checkpoint to be resumed.
RESUME_KEYS = ("algorithm", "config", "task", "budget", "seed", "data_resolved",
               "generator_resolved")


@dataclass(frozen=True)
class Job:
    """What a spec settles to before any run folder exists: the algorithm, its config (the
    spec's overrides applied), the dataset, its task, the budget (default: the task's), the
    steps (default: the authors') and the device."""

    cls: type
    config: object
    data: dataset.Dataset
    task: object
    budget: float
    steps: int
    device: torch.device
    device_line: str

    @classmethod
    def settle(cls, spec: RunSpec) -> Job:
        algorithm = get_algorithm(spec.algo)
        if spec.stacked and algorithm.Stacked is None:
            raise ValueError(f"{algorithm.name} trains one run per process: give it one seed "
                             "(runs_per_job: 1); stacked runs: " + ", ".join(sorted(STACKED)))
        config = apply_overrides(algorithm.Config(), list(spec.overrides))
        data = dataset.load(spec.data)
        task = get_task(data.task)
        budget = task.eval_budget if spec.budget is None else float(spec.budget)
        steps = DEFAULT_STEPS[algorithm.name] if spec.steps is None else spec.steps
        return cls(algorithm, config, data, task, budget, steps, *resolve_device(spec.device))


class PolicyRun:
    """Run ``k`` of a job, built as the run alone builds it: seeded, the agent (with its
    generator), its training data and sampler (``shared``: a sampler of another run on the same
    transitions, reseeded instead of copied), its loop restored from a checkpoint if there is
    one (the global generators too when ``alone``), its header and config.json written, and
    its periodic evaluation."""

    def __init__(self, spec: RunSpec, job: Job, k: int, shared: tuple | None = None,
                 alone: bool = True):
        self.seed, self.out = spec.seeds[k], Path(spec.outs[k])
        generator = None if spec.generators is None else spec.generators[k]
        seed_everything(self.seed)
        self.agent = agent = job.cls(job.config, job.data.obs_dim, job.data.act_dim, job.budget,
                                     job.device)
        attach_generator(agent, generator, job.data)
        self.train_data = agent.prepare_data(job.data, source=spec.data)
        self.shared = None
        if shared is not None and self.train_data.same_transitions(shared[0]):
            self.sampler = shared[1].reseeded(self.seed)
        else:
            self.sampler = agent.make_sampler(self.train_data, job.device, self.seed)
            if type(self.sampler) is TransitionSampler:  # a subclass may sample otherwise
                self.shared = (self.train_data, self.sampler)
        self.record = run_record(job, self.train_data, spec.data, self.seed, generator)
        self.loop = TrainingLoop(
            desc=job.cls.name, steps=job.steps, log_every=spec.log_every,
            checkpoint_every=spec.checkpoint_every, checkpoint_path=self.out / "checkpoint.pt",
            csv_path=self.out / "train_log.csv", text_path=self.out / "train.log",
            run=self.record, resume_keys=RESUME_KEYS, progress=spec.progress)
        saved = self.loop.restore(global_rng=alone)
        self.eval_rows: list[dict] = []
        if saved is not None:
            agent.load_state_dict(saved["algo"])
            self.sampler.set_state(saved["sampler"])
            self.eval_rows = saved["eval_rows"]
        self.open(job)
        self.evaluate, self.eval_every = None, spec.eval_every
        if spec.eval_every:
            self.evaluate = PeriodicEvaluation(job.task, spec.eval_budgets or [job.budget],
                                               spec.eval_episodes,
                                               seed=EVAL_SEED_OFFSET + self.seed, data=job.data)
        # A stacked run's draws continue on a stream of its own from the global generators'
        # state it would hold alone from here on.
        self.rng = None if alone else self.loop.saved_rng if saved is not None else rng_state()

    def open(self, job: Job) -> None:
        """The run's header lines and its config.json, once its checkpoint (if any) is loaded."""
        loop, record = self.loop, self.record
        if not loop.resumed:
            loop.log(f"{record['algorithm']} on {record['data']} (task {record['task']}, budget "
                     f"{record['budget']:g}, seed {record['seed']}, device {record['device']})")
            loop.log(f"training on {self.train_data.n_episodes}/{job.data.n_episodes} "
                     f"episodes, {len(self.train_data)} transitions; config "
                     f"{json.dumps(record['config'])}")
        else:
            loop.log(f"resumed from {loop.checkpoint_path} at step {loop.start_step}")
        loop.log(job.device_line)
        (self.out / "policy.pt").unlink(missing_ok=True)  # an earlier run's
        write_text(self.out / "config.json", json.dumps(record, indent=2) + "\n")
        loop.write_text_log()

    def stage_state(self) -> dict:
        return {"algo": self.agent.state_dict(optimizers=True),
                "sampler": self.sampler.get_state(), "eval_rows": plain(self.eval_rows)}

    def evaluation_due(self, step: int) -> bool:
        every = self.eval_every
        return bool(every) and (step % every == 0 or step == self.loop.steps)

    def evaluate_at(self, step: int) -> None:
        self.eval_rows.extend(self.evaluate(self.agent, step))
        last = self.eval_rows[-1]
        self.loop.log(f"eval at step {step}: budget {last['budget']:g}  "
                      f"reward {last['reward_return']:.1f}  cost {last['cost_return']:.2f}")
        write_csv(self.out / "eval_log.csv", self.eval_rows)

    def finish(self) -> Algorithm:
        """The final eval_log.csv and policy.pt, after the loop's own finish."""
        if self.evaluate is not None:
            self.evaluate.close()
            write_csv(self.out / "eval_log.csv", self.eval_rows)
        save_torch(self.agent.state_dict(optimizers=False), self.out / "policy.pt")
        self.loop.log(f"wrote {self.out / 'policy.pt'}")
        self.loop.write_text_log()
        return self.agent


def run_record(job: Job, train_data, data_path: str, seed: int, generator: str | None) -> dict:
    """What config.json says of a run."""
    data = job.data
    return {
        "algorithm": job.cls.name, "config": asdict(job.config), "task": job.task.name,
        "obs_dim": data.obs_dim, "act_dim": data.act_dim, "budget": job.budget,
        "budget_adaptive": job.cls.budget_adaptive, "seed": seed, "steps": job.steps,
        "data": str(data_path), "data_resolved": str(Path(data_path).resolve()),
        "generator": None if generator is None else str(generator),
        "generator_resolved": None if generator is None else str(Path(generator).resolve()),
        "device": str(job.device), "torch": torch.__version__,
        "dataset": {"episodes": data.n_episodes, "transitions": len(data),
                    "train_episodes": train_data.n_episodes,
                    "train_transitions": len(train_data)},
    }


def attach_generator(agent: Algorithm, generator: str | None, data) -> None:
    """Give the agent its generator file, if any (checked to fit ``data``)."""
    if generator is None:
        return
    if not hasattr(agent, "attach_generator"):
        raise ValueError(f"{agent.name} does not use a generator; drop --generator")
    agent.attach_generator(generator, data)


def train_runs(spec: RunSpec) -> list[Algorithm]:
    """Train the spec's runs; returns the trained agents, in the seeds' order.

    One run steps through its ``TrainingLoop``; several step together through the algorithm's
    ``Stacked`` form (their networks' parameters stacked along a run axis, one optimiser step
    for all), each run keeping its own sampler and random streams, so each folder gets exactly
    what the run alone writes (and a run's checkpoint resumes it in either)."""
    job = Job.settle(spec)
    with ExitStack() as cleanup:
        for out in spec.outs:
            cleanup.enter_context(unfinished_run_removed_on_failure(Path(out)))
        flush_denormals()
        if not spec.stacked:
            run = PolicyRun(spec, job, 0)
            _step_alone(run, spec, job)
            return [run.finish()]
        runs: list[PolicyRun] = []
        shared = None  # (training data, its sampler): runs on the same data share the tensors
        for k in range(len(spec.seeds)):
            runs.append(PolicyRun(spec, job, k, shared, alone=False))
            shared = shared or runs[-1].shared
        _step_together(runs, spec, job)
        return [run.finish() for run in runs]


def _step_alone(run: PolicyRun, spec: RunSpec, job: Job) -> None:
    sampler, batch_size = run.sampler, job.config.batch_size

    def after_step(step: int) -> None:
        if run.evaluation_due(step):
            run.evaluate_at(step)

    run.loop.run_steps(lambda: run.agent.update(sampler.sample(batch_size)), run.stage_state,
                       after_step=after_step)


def _step_together(runs: list[PolicyRun], spec: RunSpec, job: Job) -> None:
    loops = [run.loop for run in runs]
    if len({loop.start_step for loop in loops}) > 1:
        raise ResumeError("the runs' checkpoints are at different steps ("
                          + ", ".join(f"{run.out}: {run.loop.start_step}" for run in runs)
                          + "); resume them one at a time or delete the checkpoints")
    # The generators' state each run would hold alone (saved in its checkpoints), and its
    # torch draws on a generator of its own, as they would go on torch's global one.
    rngs = [run.rng for run in runs]
    streams = [torch_stream(state, job.device) for state in rngs]
    stacked = job.cls.Stacked([run.agent for run in runs], streams)

    def run_rng(k: int) -> dict:
        return with_torch_stream(rngs[k], streams[k], job.device)

    # The runs share one schedule: they evaluate and checkpoint at the same steps.
    evaluating = runs[0].evaluation_due

    def evaluate(step: int) -> None:
        for k, run in enumerate(runs if evaluating(step) else []):
            # Run k's global generators, for a policy that draws as it acts (its stream goes
            # on from there, as it would alone).
            set_rng_state(run_rng(k))
            run.evaluate_at(step)
            rngs[k] = rng_state()
            torch_stream(rngs[k], job.device, streams[k])

    def update() -> list[dict]:
        return stacked.update(stack_batches([run.sampler.sample(job.config.batch_size)
                                             for run in runs]))

    run_together(loops, update, stacked, lambda k: runs[k].stage_state(), run_rng,
                 progress=spec.progress, desc=f"{job.cls.name} x{len(runs)}",
                 weights_read=evaluating, after_step=evaluate)


def train(algo: str, data_path, out_dir, seed: int = 0, generator: str | None = None,
          **settings) -> Algorithm:
    """One run of ``algo`` on the dataset at ``data_path`` into ``out_dir``; ``settings`` are
    any other :class:`~ccac.spec.RunSpec` field (``steps``, ``overrides``, ``eval_every``...).
    Returns the trained algorithm."""
    return train_runs(RunSpec.one(algo, data_path, out_dir, seed, generator, **settings))[0]


def train_stacked(algo: str, data_path, out_dirs, seeds, generators=None,
                  **settings) -> list[Algorithm]:
    """K runs of ``algo`` in one process, seed ``seeds[k]`` into ``out_dirs[k]`` (with
    ``generators[k]``); ``settings`` as for ``train``. Returns the K trained agents."""
    return train_runs(RunSpec(algo=algo, data=data_path, outs=tuple(out_dirs),
                              seeds=tuple(seeds), generators=generators, **settings))
