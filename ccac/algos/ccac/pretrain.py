"""CCAC's generator pre-training stage (``ccac train-generator``), held-out evaluation included.

``train_generator`` writes

    G.pt             weights, config, dimensions, task, data path and state bounds
    G.train_log.csv  one row per log interval: train losses and held-out metrics
    G.train.log      the same as text, plus a header (also printed to stdout)

each under a temporary name and renamed, so ``G.pt`` exists only for finished runs;
``train_generators`` trains K seeds stacked in one process, each file what the seed alone
writes.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ccac.algos.ccac.config import GeneratorConfig
from ccac.algos.ccac.generator import (Generator, GeneratorTrainer, TrainerRuns, cvae_loss,
                                       ood_labels, stacked_generator_step)
from ccac.algos.ccac.generator_file import save_generator
from ccac.algos.stacking import StackedRuns
from ccac.config import apply_overrides, check_positive
from ccac.data import dataset as dataset_io
from ccac.data.dataset import Dataset
from ccac.data.sampling import TransitionSampler, stack_batches
from ccac.runtime import (ResumeError, TrainingLoop, flush_denormals, resolve_device, rng_state,
                          run_together, seed_everything)

DEFAULT_STEPS = 200_000  # the reference generator pre-training M (docs/reference/ccac.md)
# Above this largest budget the training log notes that raw kappa can make the KL spike
# (docs/findings/generator-kl.md has where it did and where it did not).
RAW_KAPPA_WARNING = 150.0


def split_episodes(data: Dataset, fraction: float, seed: int) -> tuple[Dataset, Dataset | None]:
    """(train, held-out) by whole episodes, so held-out pairs come from unseen trajectories.

    At least one episode is held out when ``fraction > 0`` and at least one is kept for
    training; with ``fraction == 0`` or a single episode nothing is held out.
    """
    n = data.n_episodes
    if fraction <= 0 or n < 2:
        return data, None
    count = min(max(1, round(fraction * n)), n - 1)
    held = np.zeros(n, dtype=bool)
    held[np.random.default_rng(seed).choice(n, size=count, replace=False)] = True
    note = {"filter": "generator_holdout", "fraction": fraction, "seed": seed}
    return data.select_episodes(~held, note), data.select_episodes(held, note)


class HoldoutSet:
    """Fixed held-out transitions, each paired with a reference budget drawn from the held-out
    kappas, and a fixed noise seed: successive evaluations differ only by the weights."""

    def __init__(self, data: Dataset, config: GeneratorConfig, device: torch.device, seed: int):
        rng = np.random.default_rng(seed)
        rows = rng.permutation(len(data))[:config.holdout_transitions]
        # One budget per pair (not one per batch as in training): one evaluation then covers
        # the whole range of budgets instead of a single draw.
        bar_rows = rng.choice(len(data), size=len(rows))

        def as_tensor(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        self.s, self.a = as_tensor(data.observations[rows]), as_tensor(data.actions[rows])
        self.kappa, self.kappa_bar = as_tensor(data.kappa[rows]), as_tensor(data.kappa[bar_rows])
        self.labels = ood_labels(self.kappa, self.kappa_bar)
        self.seed, self.beta, self.device = seed, config.beta, device

    def __len__(self) -> int:
        return len(self.s)

    @torch.no_grad()
    def evaluate(self, generator: Generator) -> dict[str, float]:
        rng = torch.Generator(device=self.device)
        rng.manual_seed(self.seed)
        _, recon, kl = cvae_loss(generator.cvae, self.s, self.a, self.kappa, self.beta, rng)
        predicted = generator.is_ood(self.s, self.a, self.kappa_bar).float()
        return {"holdout_recon_loss": float(recon), "holdout_kl_loss": float(kl),
                "holdout_classifier_acc": float((predicted == self.labels).float().mean()),
                # The accuracy of always answering the majority class is max(share, 1 - share).
                "holdout_ood_share": float(self.labels.mean())}


# ---------------------------------------------------------------------------------------------
# The stage


def log_paths(out: str | Path) -> tuple[Path, Path]:
    """``G.pt`` -> (``G.train_log.csv``, ``G.train.log``) beside it."""
    out = Path(out)
    stem = out.stem if out.suffix else out.name
    return out.with_name(f"{stem}.train_log.csv"), out.with_name(f"{stem}.train.log")


def checkpoint_path(out: str | Path) -> Path:
    """``G.pt`` -> ``G.checkpoint.pt`` beside it (``--checkpoint-every``)."""
    out = Path(out)
    return out.with_name(f"{out.stem if out.suffix else out.name}.checkpoint.pt")


def snapshot_path(out: str | Path, step: int) -> Path:
    """``G.pt`` -> ``G.step005000.pt`` beside it: the generator as it was after ``step`` steps
    (``--snapshot-every``), a generator file like ``G.pt``."""
    out = Path(out)
    return out.with_name(f"{out.stem if out.suffix else out.name}.step{step:06d}.pt")


class _Run:
    """One generator run's objects, built as ``train_generator`` builds them."""

    def __init__(self, data: Dataset, data_path, out, steps: int, seed: int,
                 config: GeneratorConfig, torch_device, log_every: int,
                 checkpoint_every: int | None, progress: bool, global_rng: bool = True):
        self.out, self.seed = Path(out), seed
        csv_path, text_path = log_paths(out)
        run = {"data_resolved": str(Path(data_path).resolve()), "seed": seed,
               "config": asdict(config)}
        self.loop = TrainingLoop(desc="generator", steps=steps, log_every=log_every,
                                 checkpoint_every=checkpoint_every,
                                 checkpoint_path=checkpoint_path(out), csv_path=csv_path,
                                 text_path=text_path, run=run, progress=progress)
        seed_everything(seed)
        train_data, held_data = split_episodes(data, config.holdout_fraction, seed)
        # Bounds of the whole dataset: the policy stage trains on all of it, held-out included.
        self.generator = Generator.for_dataset(data, config).to(torch_device)
        self.trainer = GeneratorTrainer(self.generator, config)
        self.sampler = TransitionSampler(train_data, torch_device, seed)
        self.rng = torch.Generator(device=torch_device)
        self.rng.manual_seed(seed + 1)  # a stream apart from the sampler's
        self.holdout = (None if held_data is None
                        else HoldoutSet(held_data, config, torch_device, seed + 2))
        saved = self.loop.restore(global_rng)
        if saved is not None:
            self.generator.load_state_dict(saved["weights"])
            self.trainer.load_state_dict(saved["optimizers"])
            self.sampler.set_state(saved["sampler"])
            self.rng.set_state(saved["rng"])
        log = self.loop.log
        if not self.loop.resumed:
            log(f"generator on {data_path} (task {data.task}, seed {seed}, device "
                f"{torch_device}, {steps} steps)")
            log(f"training on {train_data.n_episodes}/{data.n_episodes} episodes, "
                f"{len(train_data)} transitions; held out "
                + (f"{held_data.n_episodes} episodes ({len(self.holdout)} transitions "
                   "evaluated)" if held_data is not None else "nothing")
                + f"; config {json.dumps(asdict(config))}")
            kappa_max = float(np.max(data.kappa, initial=0.0))
            if config.kappa_input == "raw" and kappa_max > RAW_KAPPA_WARNING:
                log(f"note: the data's kappa reaches {kappa_max:g} and the networks see it raw "
                    "(the reference): batches with the largest budgets can put the encoder's "
                    "log-std near its clamp, so the logged training KL may spike far above the "
                    "held-out KL; kappa_input=normalised maps kappa into [0, 1] "
                    "(docs/findings/generator-kl.md)")
        else:
            log(f"resumed from {self.loop.checkpoint_path} at step {self.loop.start_step}")

    def stage_state(self) -> dict:
        return {"weights": self.generator.state_dict(), "optimizers": self.trainer.state_dict(),
                "sampler": self.sampler.get_state(), "rng": self.rng.get_state()}

    def evaluate(self) -> dict:
        return self.holdout.evaluate(self.generator)

    def finish(self, data_path, steps: int) -> Generator:
        """Write G.pt, after the loop's own finish."""
        rows = self.loop.rows
        save_generator(self.generator, self.out, data_path=data_path, seed=self.seed,
                       steps=steps, final=rows[-1] if rows else {})
        self.loop.log(f"wrote {self.out}")
        self.loop.write_text_log()
        return self.generator


def train_generator(data_path: str | Path, out: str | Path, steps: int = DEFAULT_STEPS,
                    seed: int = 0, overrides: list[str] | tuple[str, ...] = (),
                    device: str = "auto", progress: bool = True, log_every: int = 1000,
                    checkpoint_every: int | None = None,
                    snapshot_every: int | None = None) -> Generator:
    """Train the CVAE and classifier on the dataset at ``data_path``; write ``out`` (G.pt).

    ``overrides`` are ``key=value`` settings of :class:`GeneratorConfig`. With
    ``checkpoint_every`` the state is saved every K steps to ``G.checkpoint.pt`` and a rerun of
    the same command resumes from it (on a CPU the result equals an unbroken run). With
    ``snapshot_every`` the generator is also written every K steps as ``G.step<N>.pt``
    (``snapshot_path``), so a warm-up curve can be read off one run: no setting depends on the
    number of steps, so the snapshot at N is the generator a run of N steps writes. Returns
    the trained generator (still trainable, on the training device).
    """
    config = apply_overrides(GeneratorConfig(), list(overrides))
    data = dataset_io.load(data_path)
    torch_device, device_line = resolve_device(device)
    flush_denormals()
    run = _Run(data, data_path, out, steps, seed, config, torch_device, log_every,
               checkpoint_every, progress)
    run.loop.log(device_line)
    run.loop.write_text_log()
    check_positive(snapshot_every=snapshot_every)

    def snapshot(step: int) -> None:
        if snapshot_every and step % snapshot_every == 0:
            save_generator(run.generator, snapshot_path(out, step), data_path=data_path,
                           seed=seed, steps=step, final=run.loop.rows[-1] if run.loop.rows else {})

    run.loop.run_steps(lambda: run.trainer.update(run.sampler.sample(config.batch_size),
                                                  run.rng),
                       run.stage_state,
                       log_metrics=None if run.holdout is None else run.evaluate,
                       after_step=snapshot)
    return run.finish(data_path, steps)


def train_generators(data_path: str | Path, outs: list[str | Path], seeds: list[int],
                     steps: int = DEFAULT_STEPS, overrides: list[str] | tuple[str, ...] = (),
                     device: str = "auto", progress: bool = True, log_every: int = 1000,
                     checkpoint_every: int | None = None) -> list[Generator]:
    """``train_generator`` for K seeds in one process, seed ``seeds[k]`` into ``outs[k]``:
    their networks stacked (``ccac.algos.stacking``), one optimiser step for all, each run
    with its own held-out split, sampler and noise stream, and each file and log exactly what
    the seed alone writes (to rounding; a run's checkpoint resumes it in either)."""
    if len(outs) != len(seeds) or not seeds:
        raise ValueError(f"one generator file per seed: {len(seeds)} seeds, {len(outs)} files")
    if len(set(map(str, outs))) != len(outs):
        raise ValueError("each run needs its own generator file")
    config = apply_overrides(GeneratorConfig(), list(overrides))
    data = dataset_io.load(data_path)
    torch_device, device_line = resolve_device(device)
    flush_denormals()
    runs = [_Run(data, data_path, out, steps, seed, config, torch_device, log_every,
                 checkpoint_every, progress, global_rng=False) for out, seed in zip(outs, seeds)]
    # The global generators' state each run would hold alone (no step draws from them).
    rngs = [run.loop.saved_rng or rng_state() for run in runs]
    starts = {run.loop.start_step for run in runs}
    if len(starts) > 1:
        raise ResumeError("the runs' checkpoints are at different steps; resume them one at a "
                          "time or delete the checkpoints")
    stacked = StackedRuns([TrainerRuns(run.trainer) for run in runs])
    first = runs[0].trainer
    for run in runs:
        run.loop.log(device_line)
        run.loop.write_text_log()

    def update() -> list[dict]:
        batch = stack_batches([run.sampler.sample(config.batch_size) for run in runs])
        rows = batch.obs.shape[1]
        noise = torch.stack([run.generator.cvae.draw_noise(rows, run.rng, torch_device)
                             for run in runs])
        pick = torch.stack([run.trainer.draw_pick(rows, run.rng, torch_device) for run in runs])
        metrics = stacked_generator_step(stacked, first, batch, noise, pick)
        return [{name: value[k] for name, value in metrics.items()} for k in range(len(runs))]

    def held_out(k: int) -> dict:
        return {} if runs[k].holdout is None else runs[k].evaluate()

    run_together([run.loop for run in runs], update, stacked, lambda k: runs[k].stage_state(),
                 lambda k: rngs[k], progress=progress, desc=f"generator x{len(runs)}",
                 log_metrics=held_out)
    return [run.finish(data_path, steps) for run in runs]
