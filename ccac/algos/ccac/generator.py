"""The generator of CCAC (docs/reference/ccac.md, Eq. 3-4): a CVAE over (s, a) and an OOD
classifier, their losses and their update step.

The CVAE learns p(s, a | kappa) from the dataset; the classifier h(s, a | kappa_bar) learns
whether a pair belongs to trajectories whose cost-to-go exceeds a reference budget kappa_bar.
CCAC's cost critic then decodes pairs for each batch element's budget and penalises those the
classifier flags (docs/reference/ccac.md), so what the policy stage needs from here is

    generator = load_generator("G.pt", device)         # generator_file; frozen by default
    s, a = generator.sample(kappa, rng)                 # decoded pairs, one per budget
    flagged = generator.is_ood(s, a, kappa)             # or ood_probability(...) > 0.5

and, for the reference code's fine-tuning option, ``GeneratorTrainer(generator).update(batch)``.
The pre-training stage (``ccac train-generator``) is ``ccac.algos.ccac.pretrain``; the file it
writes, ``ccac.algos.ccac.generator_file``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ccac.algos.ccac.config import GeneratorConfig
from ccac.algos.stacking import StackedRuns
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import KappaScale, clamp_straight_through, fused_adam, mlp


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
