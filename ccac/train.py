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
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ccac.algos.base import Algorithm, get_algorithm
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.device import resolve_device
from ccac.io import load_checkpoint, save_torch, write_csv, write_text
from ccac.tasks import get_task


class ResumeError(ValueError):
    pass


def line_logger(lines: list[str], progress: bool):
    """A ``log(message)`` that keeps every line (for the run's text log) and prints it: through
    tqdm beside a progress bar, else plainly, so a quiet run's redirected output (e.g. a
    Snakemake log) has it too."""

    def log(message: str) -> None:
        lines.append(message)
        if progress:
            tqdm.write(message)
        else:
            print(message, flush=True)

    return log


def flush_denormals() -> None:
    """Treat denormal floats as zero on the CPU. A multiplier at its lower clamp backpropagates
    gradients around 1e-39, and matmuls over denormals run ~100x slower (557 ms instead of
    3 ms for 512 x 512 here): a CCAC run slowed from 90 to 180 ms per step."""
    torch.set_flush_denormal(True)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)  # also seeds every CUDA device


def _rng_state() -> dict:
    """The global generators' states as tensors and plain values, so a checkpoint loads with
    ``weights_only=True`` (no pickled numpy objects)."""
    kind, keys, position, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)),
                       "position": int(position), "has_gauss": int(has_gauss),
                       "gauss": float(gauss)},
             "random": {"version": int(version), "internal": list(internal),
                        "gauss_next": gauss_next}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32),
                         numpy_state["position"], numpy_state["has_gauss"],
                         numpy_state["gauss"]))
    python_state = state["random"]
    random.setstate((python_state["version"], tuple(python_state["internal"]),
                     python_state["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _plain(value):
    """``value`` with numpy scalars and str subclasses (torch's version) as plain Python
    values, which ``weights_only`` loading accepts."""
    return json.loads(json.dumps(value, default=float))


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


def check_resumable(path: Path, saved: dict, current: dict, step: int, steps: int,
                    keys=None) -> None:
    """ResumeError unless the checkpoint at ``path`` (of the run described by ``saved``, at
    ``step``) continues the run ``current`` asks for: the same ``keys`` (default: all of
    ``current``'s) and no further than ``steps``."""
    mismatched = [key for key in (current if keys is None else keys)
                  if saved.get(key) != current[key]]
    if mismatched:
        raise ResumeError(f"{path} belongs to a different run ({', '.join(mismatched)} "
                          "differ); delete it or choose another --out")
    if step > steps:
        raise ResumeError(f"{path} is at step {step}, beyond --steps {steps}")


def train(algo: str, data_path: str, out_dir: str, steps: int | None = None, seed: int = 0,
          budget: float | None = None, overrides: list[str] | tuple[str, ...] = (),
          device: str = "auto", progress: bool = True, log_every: int = 1000,
          checkpoint_every: int | None = None, generator: str | None = None,
          eval_every: int | None = None, eval_episodes: int = 5,
          eval_budgets: list[float] | None = None) -> Algorithm:
    """Train ``algo`` on the dataset at ``data_path`` into ``out_dir``; returns the algorithm.

    ``steps`` defaults to the algorithm's ``default_steps``, ``budget`` to the task's
    evaluation budget; ``overrides`` are ``key=value`` settings of the algorithm's config.
    ``generator`` is a generator file (``ccac train-generator``) for algorithms that use one
    (CCAC); it is recorded in config.json, and a trained policy acts without it.
    ``eval_every`` adds rollouts every K steps (``eval_episodes`` per budget of ``eval_budgets``,
    default the training budget) to eval_log.csv, for training curves only.
    """
    cls = get_algorithm(algo)
    config = apply_overrides(cls.Config(), list(overrides))
    data = dataset.load(data_path)
    task = get_task(data.task)
    budget = task.eval_budget if budget is None else float(budget)
    steps = cls.default_steps if steps is None else int(steps)
    for name, value in (("steps", steps), ("log_every", log_every),
                        ("checkpoint_every", checkpoint_every), ("eval_every", eval_every),
                        ("eval_episodes", eval_episodes)):
        if value is not None and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    torch_device, device_line = resolve_device(device)
    out = Path(out_dir)
    with unfinished_run_removed_on_failure(out):

        flush_denormals()
        seed_everything(seed)
        agent = cls(config, data.obs_dim, data.act_dim, budget, torch_device)
        if generator is not None:
            if not hasattr(agent, "attach_generator"):
                raise ValueError(f"{cls.name} does not use a generator; drop --generator")
            agent.attach_generator(generator, data)
        train_data = agent.prepare_data(data, source=str(data_path))
        sampler = agent.make_sampler(train_data, torch_device, seed)

        run = {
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

        start_step, elapsed_before, rows, lines, eval_rows = 0, 0.0, [], [], []
        # Metric sums since the last log row; checkpointed so a resumed row averages the same steps.
        sums: dict[str, float | torch.Tensor] = {}
        count = 0
        checkpoint_path = out / "checkpoint.pt"
        checkpoint = load_checkpoint(checkpoint_path) if checkpoint_every else None
        if checkpoint is not None:
            check_resumable(checkpoint_path, checkpoint["run"], run, checkpoint["step"], steps,
                            RESUME_KEYS)
            agent.load_state_dict(checkpoint["algo"])
            sampler.set_state(checkpoint["sampler"])
            _set_rng_state(checkpoint["rng"])
            start_step, elapsed_before = checkpoint["step"], checkpoint["elapsed_s"]
            rows, lines = checkpoint["log_rows"], checkpoint["log_lines"]
            sums, count = checkpoint["log_sums"], checkpoint["log_count"]
            eval_rows = checkpoint.get("eval_rows", [])

        log = line_logger(lines, progress)

        if start_step == 0:
            log(f"{cls.name} on {data_path} (task {task.name}, budget {budget:g}, seed {seed}, "
                f"device {torch_device})")
            log(f"training on {train_data.n_episodes}/{data.n_episodes} episodes, "
                f"{len(train_data)} transitions; config {json.dumps(asdict(config))}")
        else:
            log(f"resumed from {checkpoint_path} at step {start_step}")
        log(device_line)
        (out / "policy.pt").unlink(missing_ok=True)  # an earlier run's; config.json is this one's
        write_text(out / "config.json", json.dumps(run, indent=2) + "\n")
        write_text(out / "train.log", "\n".join(lines) + "\n")

        def save_checkpoint(step: int, elapsed: float) -> None:
            save_torch({"step": step, "elapsed_s": elapsed, "run": _plain(run),
                         "algo": agent.state_dict(optimizers=True), "sampler": sampler.get_state(),
                         "rng": _rng_state(), "log_rows": _plain(rows), "log_lines": lines,
                         "log_sums": {key: float(value) for key, value in sums.items()},
                         "log_count": count, "eval_rows": _plain(eval_rows)},
                        checkpoint_path)

        evaluate = None
        if eval_every:
            evaluate = PeriodicEvaluation(task, eval_budgets or [budget], eval_episodes,
                                          seed=EVAL_SEED_OFFSET + seed, data=data)

        started = time.perf_counter()
        bar = tqdm(total=steps, initial=start_step, disable=not progress, desc=cls.name,
                   dynamic_ncols=True)
        for step in range(start_step + 1, steps + 1):
            metrics = agent.update(sampler.sample(config.batch_size))
            for key, value in metrics.items():
                sums[key] = sums.get(key, 0.0) + value
            count += 1
            bar.update(1)
            if step % log_every == 0 or step == steps:
                elapsed = elapsed_before + time.perf_counter() - started
                means = {key: float(total) / count for key, total in sums.items()}
                rows.append({"step": step, "time_s": round(elapsed, 3), **means})
                sums, count = {}, 0
                log(f"step {step}/{steps}  " + "  ".join(f"{k}={v:.5g}" for k, v in means.items())
                    + f"  ({elapsed:.1f} s)")
                bar.set_postfix(means)
                write_csv(out / "train_log.csv", rows)
                write_text(out / "train.log", "\n".join(lines) + "\n")
            if evaluate is not None and (step % eval_every == 0 or step == steps):
                eval_rows += evaluate(agent, step)
                last = eval_rows[-1]
                log(f"eval at step {step}: budget {last['budget']:g}  reward {last['reward_return']:.1f}"
                    f"  cost {last['cost_return']:.2f}")
                write_csv(out / "eval_log.csv", eval_rows)
            if checkpoint_every and (step % checkpoint_every == 0 or step == steps):
                save_checkpoint(step, elapsed_before + time.perf_counter() - started)
        bar.close()
        if evaluate is not None:
            evaluate.close()
            write_csv(out / "eval_log.csv", eval_rows)
        # Again here: a run resumed from its final checkpoint takes no step above.
        write_csv(out / "train_log.csv", rows)

        save_torch(agent.state_dict(optimizers=False), out / "policy.pt")
        log(f"wrote {out / 'policy.pt'}")
        write_text(out / "train.log", "\n".join(lines) + "\n")
        return agent
