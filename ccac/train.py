"""The one training loop shared by every algorithm.

``train`` loads a dataset, builds the algorithm, and runs ``steps`` gradient steps on uniform
minibatches. The run directory gets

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
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ccac.algos.base import Algorithm, get_algorithm
from ccac.algos.registry import DEFAULT_STEPS, STACKED
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.sampling import TransitionSampler, stack_batches
from ccac.io import save_torch, write_csv, write_text
from ccac.runtime import (ResumeError, TrainingLoop, check_positive, flush_denormals, plain,
                          resolve_device, rng_state, seed_everything, set_rng_state,
                          torch_stream, with_torch_stream)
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


def settle_run(cls, data_path, overrides, budget, steps, device, **positive):
    """The run's settings, dataset, task, budget (default: the task's), steps (default: the
    authors'), device; ``positive`` checked before any run folder exists (the loop checks its
    own again when it starts)."""
    config = apply_overrides(cls.Config(), list(overrides))
    data = dataset.load(data_path)
    task = get_task(data.task)
    budget = task.eval_budget if budget is None else float(budget)
    steps = DEFAULT_STEPS[cls.name] if steps is None else int(steps)
    check_positive(steps=steps, **positive)
    return (config, data, task, budget, steps, *resolve_device(device))


def run_record(cls, config, task, data, train_data, data_path, budget: float, seed: int,
               steps: int, generator, torch_device) -> dict:
    """What config.json says of a run."""
    return {
        "algorithm": cls.name, "config": asdict(config), "task": task.name,
        "obs_dim": data.obs_dim, "act_dim": data.act_dim, "budget": budget,
        "budget_adaptive": cls.budget_adaptive, "seed": seed, "steps": steps,
        "data": str(data_path), "data_resolved": str(Path(data_path).resolve()),
        "generator": None if generator is None else str(generator),
        "generator_resolved": None if generator is None else str(Path(generator).resolve()),
        "device": str(torch_device), "torch": torch.__version__,
        "dataset": {"episodes": data.n_episodes, "transitions": len(data),
                    "train_episodes": train_data.n_episodes,
                    "train_transitions": len(train_data)},
    }


def run_loop(cls, out: Path, run: dict, steps: int, log_every: int,
             checkpoint_every: int | None, progress: bool) -> TrainingLoop:
    return TrainingLoop(desc=cls.name, steps=steps, log_every=log_every,
                        checkpoint_every=checkpoint_every, checkpoint_path=out / "checkpoint.pt",
                        csv_path=out / "train_log.csv", text_path=out / "train.log", run=run,
                        resume_keys=RESUME_KEYS, progress=progress)


def open_run(loop: TrainingLoop, out: Path, run: dict, device_line: str, train_data,
             data) -> None:
    """The run's header lines and its config.json, once its checkpoint (if any) is loaded."""
    if not loop.resumed:
        loop.log(f"{run['algorithm']} on {run['data']} (task {run['task']}, budget "
                 f"{run['budget']:g}, seed {run['seed']}, device {run['device']})")
        loop.log(f"training on {train_data.n_episodes}/{data.n_episodes} episodes, "
                 f"{len(train_data)} transitions; config {json.dumps(run['config'])}")
    else:
        loop.log(f"resumed from {loop.checkpoint_path} at step {loop.start_step}")
    loop.log(device_line)
    (out / "policy.pt").unlink(missing_ok=True)  # an earlier run's; config.json is this one's
    write_text(out / "config.json", json.dumps(run, indent=2) + "\n")
    loop.write_text_log()


def attach_generator(agent: Algorithm, generator: str | None, data) -> None:
    """Give the agent its generator file, if any (checked to fit ``data``)."""
    if generator is None:
        return
    if not hasattr(agent, "attach_generator"):
        raise ValueError(f"{agent.name} does not use a generator; drop --generator")
    agent.attach_generator(generator, data)


def train(algo: str, data_path: str, out_dir: str, steps: int | None = None, seed: int = 0,
          budget: float | None = None, overrides: list[str] | tuple[str, ...] = (),
          device: str = "auto", progress: bool = True, log_every: int = 1000,
          checkpoint_every: int | None = None, generator: str | None = None,
          eval_every: int | None = None, eval_episodes: int = 5,
          eval_budgets: list[float] | None = None) -> Algorithm:
    """Train ``algo`` on the dataset at ``data_path`` into ``out_dir``; returns the algorithm.

    ``steps`` defaults to the algorithm's ``DEFAULT_STEPS`` (registry), ``budget`` to the task's
    evaluation budget; ``overrides`` are ``key=value`` settings of the algorithm's config.
    ``generator`` is a generator file (``ccac train-generator``) for algorithms that use one
    (CCAC); it is recorded in config.json, and a trained policy acts without it.
    ``eval_every`` adds rollouts every K steps (``eval_episodes`` per budget of ``eval_budgets``,
    default the training budget) to eval_log.csv, for training curves only.
    """
    cls = get_algorithm(algo)
    config, data, task, budget, steps, torch_device, device_line = settle_run(
        cls, data_path, overrides, budget, steps, device, log_every=log_every,
        checkpoint_every=checkpoint_every, eval_every=eval_every, eval_episodes=eval_episodes)
    out = Path(out_dir)
    with unfinished_run_removed_on_failure(out):

        flush_denormals()
        seed_everything(seed)
        agent = cls(config, data.obs_dim, data.act_dim, budget, torch_device)
        attach_generator(agent, generator, data)
        train_data = agent.prepare_data(data, source=str(data_path))
        sampler = agent.make_sampler(train_data, torch_device, seed)

        run = run_record(cls, config, task, data, train_data, data_path, budget, seed, steps,
                         generator, torch_device)
        loop = run_loop(cls, out, run, steps, log_every, checkpoint_every, progress)
        eval_rows: list[dict] = []
        saved = loop.restore()
        if saved is not None:
            agent.load_state_dict(saved["algo"])
            sampler.set_state(saved["sampler"])
            eval_rows = saved["eval_rows"]

        log = loop.log
        open_run(loop, out, run, device_line, train_data, data)
        evaluate = None
        if eval_every:
            evaluate = PeriodicEvaluation(task, eval_budgets or [budget], eval_episodes,
                                          seed=EVAL_SEED_OFFSET + seed, data=data)

        def after_step(step: int) -> None:
            if evaluate is not None and (step % eval_every == 0 or step == steps):
                eval_rows.extend(evaluate(agent, step))
                last = eval_rows[-1]
                log(f"eval at step {step}: budget {last['budget']:g}  "
                    f"reward {last['reward_return']:.1f}  cost {last['cost_return']:.2f}")
                write_csv(out / "eval_log.csv", eval_rows)

        loop.run_steps(lambda: agent.update(sampler.sample(config.batch_size)),
                       lambda: {"algo": agent.state_dict(optimizers=True),
                                "sampler": sampler.get_state(), "eval_rows": plain(eval_rows)},
                       after_step=after_step)
        if evaluate is not None:
            evaluate.close()
            write_csv(out / "eval_log.csv", eval_rows)

        save_torch(agent.state_dict(optimizers=False), out / "policy.pt")
        log(f"wrote {out / 'policy.pt'}")
        loop.write_text_log()
        return agent


def train_stacked(algo: str, data_path: str, out_dirs: list[str], seeds: list[int],
                  steps: int | None = None, budget: float | None = None,
                  overrides: list[str] | tuple[str, ...] = (), device: str = "auto",
                  progress: bool = True, log_every: int = 1000,
                  checkpoint_every: int | None = None, eval_every: int | None = None,
                  eval_episodes: int = 5, eval_budgets: list[float] | None = None,
                  generators: list[str] | None = None) -> list[Algorithm]:
    """K runs of ``algo`` on one dataset in one process, seed ``seeds[k]`` into
    ``out_dirs[k]`` (with generator file ``generators[k]`` where the algorithm uses one): the
    algorithm's ``Stacked`` form steps them together (its networks' parameters stacked along
    a run axis, one optimiser step for all), each run keeps its own sampler and random
    streams, and each folder gets exactly what ``train`` writes for that seed alone (a run's
    checkpoint resumes it in either). Same arguments as ``train`` otherwise; returns the K
    trained agents."""
    cls = get_algorithm(algo)
    if len(out_dirs) != len(seeds) or not seeds:
        raise ValueError(f"one run folder per seed: {len(seeds)} seeds, {len(out_dirs)} "
                         "folders")
    if generators is not None and len(generators) != len(seeds):
        raise ValueError(f"one generator file per seed: {len(seeds)} seeds, "
                         f"{len(generators)} generators")
    if len(set(map(str, out_dirs))) != len(out_dirs):
        raise ValueError("each run needs its own folder")
    if cls.Stacked is None:
        raise ValueError(f"{cls.name} trains one run per process: give it one seed "
                         "(runs_per_job: 1); stacked runs: " + ", ".join(sorted(STACKED)))
    config, data, task, budget, steps, torch_device, device_line = settle_run(
        cls, data_path, overrides, budget, steps, device, log_every=log_every,
        checkpoint_every=checkpoint_every, eval_every=eval_every, eval_episodes=eval_episodes)
    outs = [Path(out) for out in out_dirs]
    with ExitStack() as cleanup:
        for out in outs:
            cleanup.enter_context(unfinished_run_removed_on_failure(out))
        flush_denormals()
        agents, samplers, loops, rngs, evals = [], [], [], [], []
        shared = None  # (training data, its sampler): runs on the same data share the tensors
        for k, (seed, out) in enumerate(zip(seeds, outs)):
            generator = None if generators is None else generators[k]
            seed_everything(seed)  # each run is built as it would be alone
            agent = cls(config, data.obs_dim, data.act_dim, budget, torch_device)
            attach_generator(agent, generator, data)
            train_data = agent.prepare_data(data, source=str(data_path))
            if shared is not None and train_data.same_transitions(shared[0]):
                sampler = shared[1].reseeded(seed)
            else:
                sampler = agent.make_sampler(train_data, torch_device, seed)
                if type(sampler) is TransitionSampler:  # a subclass may sample otherwise
                    shared = (train_data, sampler)
            run = run_record(cls, config, task, data, train_data, data_path, budget, seed,
                             steps, generator, torch_device)
            loop = run_loop(cls, out, run, steps, log_every, checkpoint_every, progress)
            saved = loop.restore(global_rng=False)
            eval_rows: list[dict] = []
            if saved is not None:
                agent.load_state_dict(saved["algo"])
                sampler.set_state(saved["sampler"])
                eval_rows = saved["eval_rows"]
            open_run(loop, out, run, device_line, train_data, data)
            evaluate = None
            if eval_every:
                evaluate = PeriodicEvaluation(task, eval_budgets or [budget], eval_episodes,
                                              seed=EVAL_SEED_OFFSET + seed, data=data)
            agents.append(agent)
            samplers.append(sampler)
            loops.append(loop)
            # The generators' state the run would hold alone, saved in its checkpoints.
            rngs.append(loop.saved_rng if saved is not None else rng_state())
            evals.append((evaluate, eval_rows))
        starts = {loop.start_step for loop in loops}
        if len(starts) > 1:
            raise ResumeError("the runs' checkpoints are at different steps ("
                              + ", ".join(f"{o}: {l.start_step}" for o, l in zip(outs, loops))
                              + "); resume them one at a time or delete the checkpoints")
        # Each run's torch draws continue on its own generator, as they would on torch's
        # global one were it alone (its other generators' states wait in rngs).
        streams = [torch_stream(state, torch_device) for state in rngs]
        stacked = cls.Stacked(agents, streams)

        def run_rng(k: int) -> dict:
            return with_torch_stream(rngs[k], streams[k], torch_device)

        def stage_state(k: int) -> dict:
            return {"algo": agents[k].state_dict(optimizers=True),
                    "sampler": samplers[k].get_state(), "eval_rows": plain(evals[k][1])}

        for loop in loops:
            loop.start()
        bar = tqdm(total=steps, initial=loops[0].start_step, disable=not progress,
                   desc=f"{cls.name} x{len(agents)}", dynamic_ncols=True)
        for step in range(loops[0].start_step + 1, steps + 1):
            batch = stack_batches([s.sample(config.batch_size) for s in samplers])
            for loop, metrics in zip(loops, stacked.update(batch)):
                loop.record(step, metrics)
            bar.update(1)
            # The runs share one schedule: they evaluate and checkpoint at the same steps.
            evaluating = bool(eval_every) and (step % eval_every == 0 or step == steps)
            checkpointing = loops[0].checkpoint_due(step)
            if evaluating or checkpointing:
                stacked.unstack()
            for k, (evaluate, eval_rows) in enumerate(evals if evaluating else []):
                # Run k's global generators, for a policy that draws as it acts (its stream
                # goes on from there, as it would alone).
                set_rng_state(run_rng(k))
                eval_rows.extend(evaluate(agents[k], step))
                rngs[k] = rng_state()
                torch_stream(rngs[k], torch_device, streams[k])
                last = eval_rows[-1]
                loops[k].log(f"eval at step {step}: budget {last['budget']:g}  "
                             f"reward {last['reward_return']:.1f}  cost "
                             f"{last['cost_return']:.2f}")
                write_csv(outs[k] / "eval_log.csv", eval_rows)
            if checkpointing:
                for k, loop in enumerate(loops):
                    loop.save(step, stage_state(k), rng=run_rng(k))
        bar.close()
        stacked.unstack()
        for k, (agent, loop, out) in enumerate(zip(agents, loops, outs)):
            evaluate, eval_rows = evals[k]
            if evaluate is not None:
                evaluate.close()
                write_csv(out / "eval_log.csv", eval_rows)
            loop.finish()
            save_torch(agent.state_dict(optimizers=False), out / "policy.pt")
            loop.log(f"wrote {out / 'policy.pt'}")
            loop.write_text_log()
        return agents
