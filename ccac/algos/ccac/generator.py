"""The generator stage of CCAC (docs/reference/ccac.md, Eq. 3-4): a CVAE over (s, a) and an OOD classifier.

The CVAE learns p(s, a | kappa) from the dataset; the classifier h(s, a | kappa_bar) learns
whether a pair belongs to trajectories whose cost-to-go exceeds a reference budget kappa_bar.
CCAC's cost critic then decodes pairs for each batch element's budget and penalises those the
classifier flags (docs/reference/ccac.md), so what the policy stage needs from here is

    generator = load_generator("G.pt", device)         # frozen unless trainable=True
    s, a = generator.sample(kappa, rng)                 # decoded pairs, one per budget
    flagged = generator.is_ood(s, a, kappa)             # or ood_probability(...) > 0.5

and, for the reference code's fine-tuning option, ``GeneratorTrainer(generator).update(batch)``.

``train_generator`` (the ``ccac train-generator`` subcommand) writes

    G.pt             weights, config, dimensions, task, data path and state bounds
    G.train_log.csv  one row per log interval: train losses and held-out metrics
    G.train.log      the same as text, plus a header (also printed to stdout)

each under a temporary name and renamed, so ``G.pt`` exists only for finished runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from ccac.algos.ccac.config import GeneratorConfig
from ccac.algos.stacking import StackedRuns
from ccac.config import apply_overrides
from ccac.data import dataset as dataset_io
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch, TransitionSampler, stack_batches
from ccac.io import load_weights, save_torch
from ccac.nets import KappaScale, clamp_straight_through, fused_adam, mlp
from ccac.runtime import (ResumeError, TrainingLoop, check_positive, flush_denormals,
                          resolve_device, rng_state, seed_everything)

FORMAT = "ccac-generator"
FORMAT_VERSION = 1
DEFAULT_STEPS = 200_000  # the reference generator pre-training M (docs/reference/ccac.md)
# Above this largest budget the training log notes that raw kappa can make the KL spike
# (docs/findings/generator-kl.md has where it did and where it did not).
RAW_KAPPA_WARNING = 150.0


class GeneratorError(ValueError):
    """A generator file is missing, malformed, or does not fit the dataset it is used with."""


def _column(kappa: torch.Tensor | float, rows: int, like: torch.Tensor) -> torch.Tensor:
    """kappa as a ``(rows, 1)`` input column; a scalar or one-element budget is broadcast."""
    kappa = torch.as_tensor(kappa, dtype=like.dtype, device=like.device).reshape(-1)
    return kappa.expand(rows).reshape(rows, 1)


def _kappa_scale(config: GeneratorConfig) -> KappaScale | None:
    """The input scaling of ``kappa_input``; None for raw kappa, so a raw generator's weights
    are exactly those of a file written before the setting existed."""
    return None if config.kappa_input == "raw" else KappaScale(log=config.kappa_input == "log")


def _kappa_feature(scale: KappaScale | None, kappa, rows: int, like: torch.Tensor):
    column = _column(kappa, rows, like)
    return column if scale is None else scale(column)


# ---------------------------------------------------------------------------------------------
# Networks


class CVAE(nn.Module):
    """q(z | s, a, kappa) and p(s, a | z, kappa); the decoder sees no state, it generates one.

    ``sa_low``/``sa_high`` are buffers (saved with the weights): the dataset's state min/max
    followed by the action bounds [-1, 1]. Every decoded pair is clamped into that box, so
    generated states never leave the range the critics were trained on.
    """

    def __init__(self, obs_dim: int, act_dim: int, state_min: torch.Tensor,
                 state_max: torch.Tensor, config: GeneratorConfig):
        super().__init__()
        self.obs_dim, self.act_dim, self.latent_dim = obs_dim, act_dim, config.latent_dim
        self.log_std_min, self.log_std_max = config.log_std_min, config.log_std_max
        sa_dim = obs_dim + act_dim
        # One linear output split into (mean, log-std): the same as two heads on a shared trunk.
        self.encoder = mlp(sa_dim + 1, 2 * config.latent_dim, config.hidden)
        self.decoder = mlp(config.latent_dim + 1, sa_dim, config.hidden)
        self.kappa_scale = _kappa_scale(config)
        state_min = torch.as_tensor(state_min, dtype=torch.float32).reshape(obs_dim)
        state_max = torch.as_tensor(state_max, dtype=torch.float32).reshape(obs_dim)
        self.register_buffer("sa_low", torch.cat([state_min, -torch.ones(act_dim)]))
        self.register_buffer("sa_high", torch.cat([state_max, torch.ones(act_dim)]))

    def encode(self, s, a, kappa) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log-std) of q(z | s, a, kappa), each ``(B, latent_dim)``."""
        x = torch.cat([s, a, _kappa_feature(self.kappa_scale, kappa, s.shape[0], s)], dim=1)
        mean, log_std = self.encoder(x).chunk(2, dim=1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def decode(self, z, kappa) -> torch.Tensor:
        """``[s, a]`` of shape ``(B, obs_dim + act_dim)``, inside the state and action bounds.

        The clamp passes the gradient straight through, as the reference's in-place clamp
        does: a reconstruction outside the box is still pulled towards its target (a plain
        clamp gives it no gradient, so a decoder output that overshoots stays there)."""
        sa = self.decoder(torch.cat([z, _kappa_feature(self.kappa_scale, kappa, z.shape[0], z)],
                                    dim=1))
        if not torch.is_grad_enabled():
            return sa.clamp(self.sa_low, self.sa_high)
        return clamp_straight_through(sa, self.sa_low, self.sa_high)

    def forward(self, s, a, kappa, rng: torch.Generator | None = None,
                noise: torch.Tensor | None = None):
        """Reconstruction through a reparameterised z ~ q: (recon ``[s, a]``, mean, log-std).
        ``noise`` is the standard normal draw (from ``draw_noise``; drawn here if None)."""
        mean, log_std = self.encode(s, a, kappa)
        if noise is None:
            noise = self.draw_noise(len(s), rng, mean.device)
        return self.decode(mean + log_std.exp() * noise, kappa), mean, log_std

    def draw_noise(self, rows: int, rng: torch.Generator | None, device) -> torch.Tensor:
        return torch.randn((rows, self.latent_dim), generator=rng, device=device)


class Classifier(nn.Module):
    """h(s, a | kappa_bar): probability that the pair is OOD for the reference budget."""

    def __init__(self, obs_dim: int, act_dim: int, config: GeneratorConfig):
        super().__init__()
        self.net = mlp(obs_dim + act_dim + 1, 1, config.hidden)
        self.kappa_scale = _kappa_scale(config)

    def logits(self, s, a, kappa_bar) -> torch.Tensor:
        """``(B,)`` pre-sigmoid scores; ``kappa_bar`` is ``(B,)`` or one budget for all rows."""
        feature = _kappa_feature(self.kappa_scale, kappa_bar, s.shape[0], s)
        return self.net(torch.cat([s, a, feature], dim=1)).squeeze(1)

    def forward(self, s, a, kappa_bar) -> torch.Tensor:
        return torch.sigmoid(self.logits(s, a, kappa_bar))


# ---------------------------------------------------------------------------------------------
# Losses (pure: no optimiser steps)


def gaussian_kl(mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std^2) || N(0, 1)) per element."""
    return 0.5 * (mean.pow(2) + (2 * log_std).exp() - 1.0 - 2 * log_std)


def cvae_loss(cvae: CVAE, s, a, kappa, beta: float = 0.5, rng: torch.Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 3: MSE reconstruction of ``[s, a]`` + beta * KL(q || N(0, I)) -> (loss, recon, kl).

    Both terms are means over batch and dimensions (the KL over latent dims, as the reference
    code does), so beta weighs per-dimension quantities and does not scale with latent_dim.
    """
    return cvae_loss_from(cvae(s, a, kappa, rng), s, a, beta)


def cvae_loss_from(forward: tuple[torch.Tensor, torch.Tensor, torch.Tensor], s, a,
                   beta: float = 0.5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cvae_loss`` given the CVAE's ``forward`` output (so the step can reuse the
    reconstruction for the classifier instead of a second pass)."""
    recon_sa, mean, log_std = forward
    recon = F.mse_loss(recon_sa, torch.cat([s, a], dim=1))
    kl = gaussian_kl(mean, log_std).mean()
    return recon + beta * kl, recon, kl


def ood_labels(kappa: torch.Tensor, kappa_bar) -> torch.Tensor:
    """1.0 where the pair's own cost-to-go exceeds the reference budget (OOD for it), else 0.0."""
    return (kappa > kappa_bar).to(kappa.dtype)


def classifier_loss(classifier: Classifier, cvae: CVAE | None, s, a, kappa, kappa_bar,
                    rng: torch.Generator | None = None, threshold: float = 0.5,
                    recon_sa: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4: BCE of h(s, a | kappa_bar) on the batch's pairs and their CVAE reconstructions.

    ``kappa_bar`` is one reference budget for the whole batch (a scalar or ``(1,)`` tensor; the
    reference code takes the kappa of a random sample). Reconstructions carry their originals'
    labels and are detached: the classifier must also judge generated pairs, which is what it
    will see in CCAC, without its loss shaping the CVAE. ``recon_sa`` passes reconstructions
    already made (then ``cvae`` is unused). Returns (loss, accuracy).
    """
    if recon_sa is None:
        with torch.no_grad():
            recon_sa, _, _ = cvae(s, a, kappa, rng)
    recon_sa = recon_sa.detach()
    obs_dim = s.shape[1]
    all_s = torch.cat([s, recon_sa[:, :obs_dim]])
    all_a = torch.cat([a, recon_sa[:, obs_dim:]])
    labels = ood_labels(kappa, kappa_bar).repeat(2)
    # BCE on logits: the same loss as BCE after the sigmoid, without its log(0) at saturation.
    logits = classifier.logits(all_s, all_a, kappa_bar)
    loss = F.binary_cross_entropy_with_logits(logits, labels)
    with torch.no_grad():
        accuracy = ((torch.sigmoid(logits) > threshold).to(labels.dtype) == labels).float().mean()
    return loss, accuracy


# ---------------------------------------------------------------------------------------------
# The generator and its update step


class Generator(nn.Module):
    """CVAE + classifier + the dataset's state bounds: everything CCAC's OOD term needs.

    ``task`` names the task it was trained for (None for one built in memory).
    """

    def __init__(self, obs_dim: int, act_dim: int, state_min, state_max,
                 config: GeneratorConfig = GeneratorConfig(), task: str | None = None):
        super().__init__()
        self.obs_dim, self.act_dim, self.config, self.task = obs_dim, act_dim, config, task
        self.cvae = CVAE(obs_dim, act_dim, state_min, state_max, config)
        self.classifier = Classifier(obs_dim, act_dim, config)

    @classmethod
    def for_dataset(cls, data: Dataset, config: GeneratorConfig = GeneratorConfig()
                    ) -> Generator:
        """A fresh generator whose decoder bounds are the dataset's state min/max (and, unless
        ``kappa_input`` is raw, whose kappa input maps the dataset's largest kappa to 1)."""
        generator = cls(data.obs_dim, data.act_dim, data.observations.min(axis=0),
                        data.observations.max(axis=0), config, task=data.task)
        kappa_max = float(np.max(data.kappa, initial=0.0))
        for scale in (generator.cvae.kappa_scale, generator.classifier.kappa_scale):
            if scale is not None:
                scale.set_from_max(kappa_max)
        return generator

    @property
    def state_min(self) -> torch.Tensor:
        return self.cvae.sa_low[:self.obs_dim]

    @property
    def state_max(self) -> torch.Tensor:
        return self.cvae.sa_high[:self.obs_dim]

    # Sampling and scoring never need gradients into the generator (CCAC treats both as data),
    # so they run without a graph even while the generator is being fine-tuned.
    @torch.no_grad()
    def sample(self, kappa: torch.Tensor, rng: torch.Generator | None = None,
               z: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One decoded pair per budget: z ~ N(0, I) clipped to [-1, 1], decoded with
        ``kappa[i]`` -> (s ``(B, obs_dim)``, a ``(B, act_dim)``). ``rng`` must live on the
        generator's device (None: torch's global generator); ``z`` gives the latents
        (``draw_latents``') instead."""
        kappa = kappa.reshape(-1)
        if z is None:
            z = self.draw_latents(kappa.shape[0], rng, kappa.device)
        sa = self.cvae.decode(z, kappa)
        return sa[:, :self.obs_dim], sa[:, self.obs_dim:]

    def draw_latents(self, rows: int, rng: torch.Generator | None, device) -> torch.Tensor:
        """What ``sample`` decodes: z ~ N(0, I) clipped to [-latent_clip, latent_clip]."""
        clip = self.config.latent_clip
        return torch.randn((rows, self.config.latent_dim), generator=rng,
                           device=device).clamp_(-clip, clip)

    @torch.no_grad()
    def ood_probability(self, s: torch.Tensor, a: torch.Tensor, kappa_bar: torch.Tensor
                        ) -> torch.Tensor:
        """``(B,)`` classifier scores h(s, a | kappa_bar); ``kappa_bar`` is ``(B,)``."""
        return self.classifier(s, a, kappa_bar)

    def is_ood(self, s: torch.Tensor, a: torch.Tensor, kappa_bar: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: the pairs CCAC's cost critic constrains (score > ood_threshold)."""
        return self.ood_probability(s, a, kappa_bar) > self.config.ood_threshold

    def freeze(self) -> Generator:
        self.requires_grad_(False)
        return self.eval()


class GeneratorTrainer:
    """One CVAE step and one classifier step per ``update``; separate Adam optimisers.

    ``optimizers`` maps names to the two optimisers, so an algorithm that fine-tunes the
    generator can register them beside its own and checkpoint them with the usual walk.
    """

    def __init__(self, generator: Generator, config: GeneratorConfig | None = None):
        """``config`` supplies beta, the learning rates and the threshold of the accuracy
        metric (default: the generator's own)."""
        if not all(p.requires_grad for p in generator.parameters()):
            raise ValueError("the generator is frozen; load it with trainable=True to train it")
        self.generator = generator
        self.config = generator.config if config is None else config
        self.cvae_optim = fused_adam(generator.cvae.parameters(), self.config.cvae_lr)
        self.classifier_optim = fused_adam(generator.classifier.parameters(),
                                           self.config.classifier_lr)
        self.optimizers = {"cvae": self.cvae_optim, "classifier": self.classifier_optim}

    def update(self, batch: Batch, rng: torch.Generator | None = None
               ) -> dict[str, torch.Tensor]:
        """Metrics are detached 0-d tensors (no device sync per step; see Algorithm.update)."""
        loss, recon, kl, recon_sa = self.cvae_loss(batch, rng)
        self.cvae_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.cvae_optim.step()
        class_loss, accuracy = self.classifier_loss(batch, recon_sa, rng)
        self.classifier_optim.zero_grad(set_to_none=True)
        class_loss.backward()
        self.classifier_optim.step()
        return self.metrics(loss, recon, kl, class_loss, accuracy)

    # The steps' pieces (a stacked run gives the draws: ``noise``, ``pick``).
    def cvae_loss(self, batch: Batch, rng: torch.Generator | None = None,
                  noise: torch.Tensor | None = None):
        """(loss, reconstruction loss, KL, the detached reconstructions ``[s, a]``)."""
        forward = self.generator.cvae(batch.obs, batch.act, batch.kappa, rng, noise)
        loss, recon, kl = cvae_loss_from(forward, batch.obs, batch.act, self.config.beta)
        return loss, recon, kl, forward[0].detach()

    def draw_pick(self, rows: int, rng: torch.Generator | None, device) -> torch.Tensor:
        """The row whose kappa is the classifier step's reference budget, ``(1,)``."""
        return torch.randint(rows, (1,), generator=rng, device=device)

    def classifier_loss(self, batch: Batch, recon_sa: torch.Tensor,
                        rng: torch.Generator | None = None, pick: torch.Tensor | None = None):
        """(loss, accuracy) on the batch and the CVAE step's reconstructions (made before its
        update, as in the reference code: a second CVAE pass would cost time for no
        difference that matters)."""
        if pick is None:
            pick = self.draw_pick(len(batch), rng, batch.kappa.device)
        # Indexing with a drawn index rather than .item(): the budget stays on the device.
        kappa_bar = batch.kappa[pick]
        return classifier_loss(self.generator.classifier, None, batch.obs, batch.act,
                               batch.kappa, kappa_bar, threshold=self.config.ood_threshold,
                               recon_sa=recon_sa)

    @staticmethod
    def metrics(loss, recon, kl, class_loss, accuracy) -> dict[str, torch.Tensor]:
        return {"cvae_loss": loss.detach(), "recon_loss": recon.detach(), "kl_loss": kl.detach(),
                "classifier_loss": class_loss.detach(), "classifier_acc": accuracy}

    def state_dict(self) -> dict:
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state: dict) -> None:
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])


class TrainerRuns:
    """What ``StackedRuns`` reads of one generator run: its networks and optimisers."""

    grads_zeroed_not_dropped: frozenset[str] = frozenset()

    def __init__(self, trainer: GeneratorTrainer):
        self.nets = {"generator": trainer.generator}
        self.optimizers = trainer.optimizers


def stacked_generator_step(runs: StackedRuns, trainer: GeneratorTrainer, batch: Batch,
                           noise: torch.Tensor, pick: torch.Tensor, prefix: str = ""
                           ) -> dict[str, torch.Tensor]:
    """``GeneratorTrainer.update`` for K stacked runs (``trainer`` the first run's, whose code
    runs for all; ``noise`` and ``pick`` each run's draws, with a leading run axis; the
    optimisers named ``prefix`` + cvae / classifier): the metrics, each with the run axis."""
    loss, recon, kl, recon_sa = runs.call(lambda b, n: trainer.cvae_loss(b, noise=n), batch,
                                          noise)
    runs.step(prefix + "cvae", loss.sum())
    class_loss, accuracy = runs.call(lambda b, r, p: trainer.classifier_loss(b, r, pick=p),
                                     batch, recon_sa, pick)
    runs.step(prefix + "classifier", class_loss.sum())
    return trainer.metrics(loss, recon, kl, class_loss, accuracy)


# ---------------------------------------------------------------------------------------------
# Held-out evaluation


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
        run.loop.start()
    bar = tqdm(total=steps, initial=runs[0].loop.start_step, disable=not progress,
               desc=f"generator x{len(runs)}", dynamic_ncols=True)
    for step in range(runs[0].loop.start_step + 1, steps + 1):
        batch = stack_batches([run.sampler.sample(config.batch_size) for run in runs])
        rows = batch.obs.shape[1]
        noise = torch.stack([run.generator.cvae.draw_noise(rows, run.rng, torch_device)
                             for run in runs])
        pick = torch.stack([run.trainer.draw_pick(rows, run.rng, torch_device) for run in runs])
        metrics = stacked_generator_step(stacked, first, batch, noise, pick)
        logging = step % log_every == 0 or step == steps
        if logging or runs[0].loop.checkpoint_due(step):
            stacked.unstack()
        for k, run in enumerate(runs):
            run.loop.record(step, {name: value[k] for name, value in metrics.items()},
                            run.evaluate if logging and run.holdout is not None else None)
            if run.loop.checkpoint_due(step):
                run.loop.save(step, run.stage_state(), rng=rngs[k])
        bar.update(1)
    bar.close()
    stacked.unstack()
    for run in runs:
        run.loop.finish()
    return [run.finish(data_path, steps) for run in runs]


# ---------------------------------------------------------------------------------------------
# Files


def save_generator(generator: Generator, path: str | Path, data_path: str | Path | None = None,
                   seed: int | None = None, steps: int | None = None,
                   final: dict | None = None) -> None:
    """Write the generator atomically; ``load_generator`` rebuilds it from this file alone."""
    state = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "config": asdict(generator.config),
        "task": generator.task, "obs_dim": generator.obs_dim, "act_dim": generator.act_dim,
        # Also in the state dict's buffers; here as plain lists for a reader without the class.
        "state_min": generator.state_min.cpu().tolist(),
        "state_max": generator.state_max.cpu().tolist(),
        "data": None if data_path is None else str(data_path),
        "data_resolved": None if data_path is None else str(Path(data_path).resolve()),
        "seed": seed, "steps": steps, "final_metrics": final or {}, "torch": str(torch.__version__),
        "weights": {key: value.cpu() for key, value in generator.state_dict().items()},
    }
    save_torch(state, path)


def read_generator_file(path: str | Path) -> dict:
    """The saved dict of a generator file, checked to be one (GeneratorError otherwise)."""
    source = str(path)
    if not Path(path).is_file():
        raise GeneratorError(f"{source}: no such file (train it with `ccac train-generator`)")
    try:
        state = load_weights(path, kind="generator")
    except ValueError as err:
        raise GeneratorError(str(err)) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise GeneratorError(f"{source}: not a generator file (written by `ccac "
                             "train-generator`)")
    if state.get("format_version") != FORMAT_VERSION:
        raise GeneratorError(f"{source}: generator format version {state.get('format_version')}"
                             f", this code reads {FORMAT_VERSION}")
    return state


def check_matches(generator: Generator, data: Dataset, source: str = "<generator>") -> None:
    """Raise GeneratorError unless the generator was trained for the dataset's task and dims."""
    if generator.task is not None and generator.task != data.task:
        raise GeneratorError(f"{source}: trained for task {generator.task}, but the dataset is "
                             f"{data.task}")
    if (generator.obs_dim, generator.act_dim) != (data.obs_dim, data.act_dim):
        raise GeneratorError(
            f"{source}: built for obs/act dims ({generator.obs_dim}, {generator.act_dim}), but "
            f"the dataset has ({data.obs_dim}, {data.act_dim})")


def load_generator(path: str | Path, device: str | torch.device = "cpu",
                   trainable: bool = False, data: Dataset | None = None) -> Generator:
    """Rebuild a saved generator on ``device``.

    Frozen by default (eval mode, no gradients), as the paper uses it; ``trainable=True`` for
    the fine-tune option. With ``data``, check it fits that dataset's task and dimensions.
    """
    state = read_generator_file(path)
    known = {f.name for f in fields(GeneratorConfig)}
    unknown = sorted(set(state["config"]) - known)
    if unknown:
        raise GeneratorError(f"{path}: unknown config settings {', '.join(unknown)}")
    try:
        config = GeneratorConfig(**state["config"])
        generator = Generator(state["obs_dim"], state["act_dim"], torch.tensor(state["state_min"]),
                              torch.tensor(state["state_max"]), config, task=state["task"])
        generator.load_state_dict(state["weights"])
    except (KeyError, RuntimeError, ValueError) as err:
        raise GeneratorError(f"{path}: malformed generator file ({err})") from None
    if data is not None:
        check_matches(generator, data, str(path))
    generator.to(device)
    return generator if trainable else generator.freeze()
