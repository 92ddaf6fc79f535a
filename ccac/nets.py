"""Networks shared by every algorithm: a ReLU MLP and the two actor heads built on it.

Budget-conditioned algorithms feed kappa as one extra raw input column (SPEC 5.1), so nothing
here knows about budgets: callers concatenate ``[obs, kappa]`` themselves.
"""

from __future__ import annotations

import math

import torch
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (256, 256)) -> nn.Sequential:
    """Linear layers of the given hidden widths with ReLU between them; a linear output."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class DeterministicActor(nn.Module):
    """a = tanh(MLP(x)): a deterministic policy inside the [-1, 1] action box."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.net = mlp(in_dim, act_dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(x))


class SquashedGaussianActor(nn.Module):
    """a = tanh(u), u ~ N(mean(x), std(x)), with state-dependent log-std heads (SPEC 5.1)."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.trunk = mlp(in_dim, hidden[-1], hidden[:-1])
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def forward(self, x: torch.Tensor, deterministic: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, log-probability of the action), reparameterised so gradients flow."""
        # The trunk's last layer is linear in mlp(); the ReLU makes it a hidden layer here.
        h = torch.relu(self.trunk(x))
        mean = self.mean(h)
        log_std = self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        u = mean if deterministic else mean + std * torch.randn_like(mean)
        log_prob = torch.distributions.Normal(mean, std).log_prob(u).sum(-1)
        # Change of variables for tanh, in the numerically stable form used by SAC codebases:
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
        log_prob = log_prob - (2 * (math.log(2.0) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob
