"""What the CCAC tests share: tiny settings, a tiny generator, batches, agents, a
stand-in cost critic."""

from __future__ import annotations

from dataclasses import fields, replace

import torch

from ccac.algos.ccac.config import CCACConfig, CCACVariantConfig
from ccac.algos.ccac.method import CCAC
from ccac.algos.ccac.variants import CCACVariant
from ccac.data.sampling import Batch, random_batch
from ccac.algos.ccac.generator import Generator, GeneratorConfig

OBS_DIM, ACT_DIM = 7, 2  # BallRun

TINY = {"batch_size": 32, "hidden_dim": 16, "multiplier_hidden_dim": 16}
TINY_OVERRIDES = [f"{k}={v}" for k, v in TINY.items()]
TINY_GENERATOR = GeneratorConfig(latent_dim=4, hidden_dim=16)


PAPER_FIELDS = {f.name for f in fields(CCACConfig)}


def tiny_config(**changes) -> CCACConfig:
    """The paper's config, or the variant's where a change is a departure."""
    departure = not set(changes) <= PAPER_FIELDS or changes.get("epsilon") == "data"
    config_class = CCACVariantConfig if departure else CCACConfig
    return replace(config_class(**TINY), **changes)


def algorithm_for(config: CCACConfig) -> type[CCAC]:
    return CCACVariant if isinstance(config, CCACVariantConfig) else CCAC


def tiny_generator(seed: int = 0) -> Generator:
    torch.manual_seed(seed)
    return Generator(OBS_DIM, ACT_DIM, -3 * torch.ones(OBS_DIM), 3 * torch.ones(OBS_DIM),
                     TINY_GENERATOR, task="BallRun")


def make_batch(n: int = 32, seed: int = 0, **fixed) -> Batch:
    batch = random_batch(n, OBS_DIM, ACT_DIM, torch.Generator().manual_seed(seed))
    return replace(batch, **fixed)


def make_algo(generator: bool = True, seed: int = 0, **changes) -> CCAC:
    torch.manual_seed(seed)
    config = tiny_config(**changes)
    algo = algorithm_for(config)(config, OBS_DIM, ACT_DIM, budget=5.0)
    if generator:
        algo.attach_generator(tiny_generator(seed))
    return algo


class OffsetCostCritic(torch.nn.Module):
    """A stand-in cost critic of 2 members: Q_c = kappa feature + offset * s_0 + sum(a), the
    second member ``spread`` higher; ``offset`` is a state-dependent bias shared by every
    action."""

    def __init__(self, obs_dim, offset, spread=1.0):
        super().__init__()
        self.obs_dim, self.offset, self.spread = obs_dim, offset, spread

    def forward(self, xa, detach_params=False):
        value = (xa[:, self.obs_dim] + self.offset * xa[:, 0] + xa[:, self.obs_dim + 1:].sum(1))
        return torch.stack([value, value + self.spread])


def zero_output(critic):
    """Zero a critic's last layer, so its network outputs 0 everywhere."""
    with torch.no_grad():
        critic.net.layers[-1].weight.zero_()
        critic.net.layers[-1].bias.zero_()
