"""Diffusion pieces shared by the diffusion baselines: FISOR (over actions) and TREBI (over
trajectory windows).

* two noise schedules (IDQL's variance-preserving one, Diffuser's cosine one) behind one
  :class:`NoiseSchedule`: betas, alphas, their running products, the forward process
  ``noisy(x0, t, noise)`` for tensors of any rank and the DDPM posterior q(x_{t-1} | x_t, x0);
* the training loss, noise prediction;
* a denoiser network for actions given a state (the residual MLP of IDQL, which FISOR uses),
  and Diffuser's temporal U-Net over trajectories with its value network;
* DDPM's ancestral sampler for noise-predicting action denoisers (TREBI's guided planner,
  which predicts clean trajectories, steps through ``NoiseSchedule.posterior``).

Why not a library: diffusers' ``DDPMScheduler`` has these schedules, but its step clips the
predicted clean sample and adds the posterior's variance, where the IDQL/FISOR sampler adds
beta_t's and clips the noisy sample itself after every step. Reproducing that through its
API means rewriting its step anyway; the sampler is a dozen lines here.
"""

from __future__ import annotations

import math

import torch
from torch import nn


# ---------------------------------------------------------------------------------------------
# Schedule


def vp_betas(steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> torch.Tensor:
    """The discrete variance-preserving schedule of IDQL and FISOR: for t = 1..T,
    alpha_t = exp(-beta_min / T - (beta_max - beta_min) (2t - 1) / (2 T^2)), beta = 1 - alpha.
    (At T = 5 the betas run from 0.196 to 0.835 and the last cumulative alpha is 0.0064.)"""
    if steps < 1:
        raise ValueError(f"diffusion steps must be at least 1, got {steps}")
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    alphas = torch.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / steps**2)
    return (1.0 - alphas).float()


def cosine_betas(steps: int, s: float = 0.008) -> torch.Tensor:
    """Diffuser's cosine schedule (Nichol & Dhariwal, 2021) as its code computes it:
    alpha_bar(x) = cos^2(pi/2 (x / (T + 1) + s) / (1 + s)) at the T + 1 points
    x = linspace(0, T + 1, T + 1), normalised by alpha_bar(0), beta_t = 1 - alpha_bar_t /
    alpha_bar_{t-1} clipped to [0, 0.999]. (The points run to T + 1, not T: Diffuser's
    ``linspace(0, steps, steps)``; the paper's formula would stop at T.)"""
    if steps < 1:
        raise ValueError(f"diffusion steps must be at least 1, got {steps}")
    n = steps + 1
    x = torch.linspace(0, n, n, dtype=torch.float64)
    alpha_bars = torch.cos((x / n + s) / (1 + s) * math.pi * 0.5) ** 2
    alpha_bars = alpha_bars / alpha_bars[0]
    return (1 - alpha_bars[1:] / alpha_bars[:-1]).clamp(0.0, 0.999).float()


class NoiseSchedule(nn.Module):
    """betas, alphas = 1 - betas and alpha_bars = their running product, as buffers (saved
    with the weights, moved with the module)."""

    def __init__(self, betas: torch.Tensor):
        super().__init__()
        betas = betas.float()
        self.register_buffer("betas", betas)
        self.register_buffer("alphas", 1.0 - betas)
        self.register_buffer("alpha_bars", torch.cumprod(1.0 - betas, 0))

    @property
    def steps(self) -> int:
        return len(self.betas)

    def noisy(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise, for 0-based steps ``t``
        (one per row of ``x0``, of any rank)."""
        alpha_bar = _per_row(self.alpha_bars[t], x0)
        return alpha_bar.sqrt() * x0 + (1.0 - alpha_bar).sqrt() * noise

    def posterior(self, x0: torch.Tensor, x_t: torch.Tensor,
                  t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and log-variance of q(x_{t-1} | x_t, x0) at 0-based steps ``t``: mean
        beta_t sqrt(alpha_bar_{t-1}) / (1 - alpha_bar_t) x0 + (1 - alpha_bar_{t-1})
        sqrt(alpha_t) / (1 - alpha_bar_t) x_t (the log-variance: ``posterior_log_variance``)."""
        previous = self._previous_alpha_bars(t)
        beta, alpha, alpha_bar = self.betas[t], self.alphas[t], self.alpha_bars[t]
        coef_x0 = beta * previous.sqrt() / (1.0 - alpha_bar)
        coef_xt = (1.0 - previous) * alpha.sqrt() / (1.0 - alpha_bar)
        mean = _per_row(coef_x0, x0) * x0 + _per_row(coef_xt, x_t) * x_t
        return mean, self.posterior_log_variance(t, x_t)

    def posterior_log_variance(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """log of beta_t (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t), floored at log 1e-20 (the
        variance is 0 at t = 0), shaped to broadcast over ``like``."""
        variance = (self.betas[t] * (1.0 - self._previous_alpha_bars(t))
                    / (1.0 - self.alpha_bars[t]))
        return _per_row(variance.clamp(min=1e-20).log(), like)

    def _previous_alpha_bars(self, t: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.alpha_bars.new_ones(1), self.alpha_bars[:-1]])[t]


def _per_row(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """One value per row of ``like``, shaped to broadcast over its other axes."""
    return values.reshape(-1, *[1] * (like.dim() - 1))


def noise_prediction_loss(predicted: torch.Tensor, noise: torch.Tensor,
                          weights: torch.Tensor | None = None) -> torch.Tensor:
    """The denoising loss: per row the squared error of the predicted noise summed over its
    dimensions, times the row's weight (weighted behaviour cloning), averaged over rows."""
    per_row = (predicted - noise).pow(2).sum(-1)
    return (per_row if weights is None else weights * per_row).mean()


# ---------------------------------------------------------------------------------------------
# Denoiser


class FourierTimeEmbedding(nn.Module):
    """Learnable Fourier features of the step index: [cos 2 pi t W, sin 2 pi t W], W (dim/2, 1)
    drawn from N(0, 0.2^2), as in IDQL."""

    def __init__(self, dim: int = 64):
        super().__init__()
        self.kernel = nn.Parameter(0.2 * torch.randn(dim // 2, 1))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        f = 2 * math.pi * t.unsqueeze(-1).float() @ self.kernel.T
        return torch.cat([f.cos(), f.sin()], -1)


class ResidualBlock(nn.Module):
    """x + Dense(Mish(Dense_4x(LayerNorm(Dropout(x)))))."""

    def __init__(self, width: int, dropout: float, layer_norm: bool):
        super().__init__()
        self.body = nn.Sequential(nn.Dropout(dropout),
                                  nn.LayerNorm(width) if layer_norm else nn.Identity(),
                                  nn.Linear(width, 4 * width), nn.Mish(),
                                  nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


def lecun_normal_(weight: torch.Tensor) -> None:
    """flax's default kernel init: a normal truncated at +-2 std, scaled to variance 1/fan_in."""
    std = math.sqrt(1.0 / weight.shape[1]) / 0.87962566103423978  # the truncation's shrink
    nn.init.trunc_normal_(weight, std=std, a=-2 * std, b=2 * std)


class ActionDenoiser(nn.Module):
    """eps_theta(a_t, s, t): the noise in a noisy action ``a_t`` at state ``s`` and step ``t``.

    IDQL's network, which FISOR uses: the step's Fourier features through an MLP (128, 128,
    Mish), concatenated with a_t and s, then Dense(width), ``blocks`` residual blocks, Mish,
    Dense(act_dim). Initialised as there: Xavier-uniform weights outside the blocks, flax's
    default (LeCun-normal, truncated at 2 standard deviations) inside them, zero biases."""

    def __init__(self, obs_dim: int, act_dim: int, width: int = 256, blocks: int = 3,
                 dropout: float = 0.1, layer_norm: bool = True, time_dim: int = 64):
        super().__init__()
        self.time = nn.Sequential(FourierTimeEmbedding(time_dim), nn.Linear(time_dim, 128),
                                  nn.Mish(), nn.Linear(128, 128))
        self.net = nn.Sequential(nn.Linear(act_dim + obs_dim + 128, width),
                                 *[ResidualBlock(width, dropout, layer_norm)
                                   for _ in range(blocks)],
                                 nn.Mish(), nn.Linear(width, act_dim))
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        for block in self.net[1:1 + blocks]:
            for layer in block.body:
                if isinstance(layer, nn.Linear):
                    lecun_normal_(layer.weight)

    def forward(self, noisy_action: torch.Tensor, obs: torch.Tensor,
                t: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([noisy_action, obs, self.time(t)], -1))


# ---------------------------------------------------------------------------------------------
# Trajectory networks (Diffuser's temporal U-Net and value network, as TREBI uses them)


class SinusoidalEmbedding(nn.Module):
    """[sin(t w), cos(t w)] with w_i = 10000^(-i / (dim/2 - 1)), the transformer's embedding."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("frequencies", torch.exp(
            -math.log(10000) / (half - 1) * torch.arange(half, dtype=torch.float32)),
            persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float()[:, None] * self.frequencies[None]
        return torch.cat([angles.sin(), angles.cos()], -1)


def time_mlp(dim: int) -> nn.Sequential:
    """Diffuser's step embedding: sinusoidal features of width ``dim``, Linear(4 dim), Mish,
    Linear(dim)."""
    return nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, 4 * dim), nn.Mish(),
                         nn.Linear(4 * dim, dim))


def conv_block(channels_in: int, channels_out: int, kernel: int = 5) -> nn.Sequential:
    """Conv1d (same padding), GroupNorm of 8 groups, Mish."""
    return nn.Sequential(nn.Conv1d(channels_in, channels_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(8, channels_out), nn.Mish())


class ResidualTemporalBlock(nn.Module):
    """conv_block(x) + Linear(Mish(time)), a second conv_block, plus x (1x1-projected where
    the channels change)."""

    def __init__(self, channels_in: int, channels_out: int, time_dim: int):
        super().__init__()
        self.first, self.second = conv_block(channels_in, channels_out), conv_block(
            channels_out, channels_out)
        self.time = nn.Sequential(nn.Mish(), nn.Linear(time_dim, channels_out))
        self.skip = (nn.Conv1d(channels_in, channels_out, 1) if channels_in != channels_out
                     else nn.Identity())

    def forward(self, x: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        out = self.first(x) + self.time(time)[:, :, None]
        return self.second(out) + self.skip(x)


def downsample(channels: int) -> nn.Conv1d:
    return nn.Conv1d(channels, channels, 3, 2, 1)  # length L -> ceil(L / 2)


class TemporalUnet(nn.Module):
    """x0_theta(tau_t, t): a clean trajectory window from a noisy one, ``(B, H, D) -> (B, H,
    D)`` with D = act_dim + obs_dim per step (Diffuser's network, no attention).

    Channels ``width * 2^i`` for ``levels`` resolutions: two residual blocks per level and
    a stride-2 convolution after every level but the last, two middle blocks, then the mirror
    image with skip connections and transposed convolutions, and a final conv_block and 1x1
    convolution. H must be divisible by 2^(levels - 1)."""

    def __init__(self, transition_dim: int, width: int = 32, levels: int = 4):
        super().__init__()
        channels = [transition_dim, *[width * 2**i for i in range(levels)]]
        pairs = list(zip(channels[:-1], channels[1:]))
        self.time = time_mlp(width)
        self.downs = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(c_in, c_out, width),
                ResidualTemporalBlock(c_out, c_out, width),
                nn.Identity() if last else downsample(c_out)]))
        middle = channels[-1]
        self.middle = nn.ModuleList([ResidualTemporalBlock(middle, middle, width),
                                     ResidualTemporalBlock(middle, middle, width)])
        self.ups = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * c_out, c_in, width),
                ResidualTemporalBlock(c_in, c_in, width),
                nn.ConvTranspose1d(c_in, c_in, 4, 2, 1)]))
        self.final = nn.Sequential(conv_block(width, width), nn.Conv1d(width, transition_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x, time = x.transpose(1, 2), self.time(t)
        skips = []
        for first, second, down in self.downs:
            x = second(first(x, time), time)
            skips.append(x)
            x = down(x)
        for block in self.middle:
            x = block(x, time)
        for first, second, up in self.ups:
            x = up(second(first(torch.cat([x, skips.pop()], 1), time), time))
        return self.final(x).transpose(1, 2)


class TrajectoryValue(nn.Module):
    """V_phi(tau_t, t): a return predicted from a noisy trajectory window, ``(B, H, D) ->
    (B,)`` (Diffuser's value network as TREBI's code has it): the U-Net's down path with a
    stride-2 convolution after every level, blocks to 1/2 and 1/4 of the last width each
    followed by one more, then the flattened features with the step embedding through
    Linear, Mish, Linear."""

    def __init__(self, transition_dim: int, horizon: int, width: int = 32, levels: int = 4):
        super().__init__()
        channels = [transition_dim, *[width * 2**i for i in range(levels)]]
        self.time = time_mlp(width)
        self.blocks = nn.ModuleList([
            nn.ModuleList([ResidualTemporalBlock(c_in, c_out, width),
                           ResidualTemporalBlock(c_out, c_out, width), downsample(c_out)])
            for c_in, c_out in zip(channels[:-1], channels[1:])])
        top = channels[-1]
        self.middle = nn.ModuleList([
            nn.ModuleList([ResidualTemporalBlock(top, top // 2, width), downsample(top // 2)]),
            nn.ModuleList([ResidualTemporalBlock(top // 2, top // 4, width),
                           downsample(top // 4)])])
        length = horizon
        for _ in range(levels + 2):
            length = (length + 1) // 2
        features = top // 4 * length
        self.head = nn.Sequential(nn.Linear(features + width, features // 2), nn.Mish(),
                                  nn.Linear(features // 2, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x, time = x.transpose(1, 2), self.time(t)
        for first, second, down in self.blocks:
            x = down(second(first(x, time), time))
        for block, down in self.middle:
            x = down(block(x, time))
        return self.head(torch.cat([x.flatten(1), time], -1)).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Sampler


@torch.no_grad()
def ddpm_sample(denoiser: nn.Module, schedule: NoiseSchedule, obs: torch.Tensor, act_dim: int,
                generator: torch.Generator | None = None, temperature: float = 1.0,
                clip: float | None = 1.0) -> torch.Tensor:
    """DDPM's ancestral sampler from pure noise, one action per row of ``obs``: for
    t = T-1 .. 0, x <- (x - beta_t / sqrt(1 - alpha_bar_t) eps) / sqrt(alpha_t), plus
    sqrt(beta_t) * temperature * z while t > 0, and x clipped to [-clip, clip] after every
    step (IDQL's ``clip_sampler``; None: no clipping)."""
    x = torch.randn(obs.shape[0], act_dim, generator=generator, device=obs.device)
    for t in reversed(range(schedule.steps)):
        steps = torch.full((obs.shape[0],), t, device=obs.device, dtype=torch.long)
        eps = denoiser(x, obs, steps)
        beta, alpha, alpha_bar = schedule.betas[t], schedule.alphas[t], schedule.alpha_bars[t]
        x = (x - beta / (1.0 - alpha_bar).sqrt() * eps) / alpha.sqrt()
        if t > 0:
            z = torch.randn(x.shape, generator=generator, device=x.device)
            x = x + beta.sqrt() * temperature * z
        if clip is not None:
            x = x.clamp(-clip, clip)
    return x
