"""The algorithms by name, without importing any of them (nor torch): the workflow reads this
when it builds its jobs. Each algorithm's config class is its entry: the sets below are derived
from the facts it carries (``ccac.algos.configs.AlgoConfig``)."""

import importlib

# name -> "module:Config": each algorithm's settings, in modules that import no torch.
CONFIGS: dict[str, str] = {
    "bc_safe": "ccac.algos.configs:BCSafeConfig",
    "bcq_lag": "ccac.algos.configs:BCQLagConfig",
    "bcq_lag_fixed": "ccac.algos.configs:BCQLagFixedConfig",
    "bear_lag": "ccac.algos.configs:BEARLagConfig",
    "bear_lag_fixed": "ccac.algos.configs:BEARLagFixedConfig",
    "ccac": "ccac.algos.ccac.config:CCACConfig",
    "ccac_variant": "ccac.algos.ccac.config:CCACVariantConfig",
    "ccac_tuned": "ccac.algos.ccac.config:CCACTunedConfig",
    "cdt": "ccac.algos.configs:CDTConfig",
    "coptidice": "ccac.algos.configs:COptiDICEConfig",
    "coptidice_fixed": "ccac.algos.configs:COptiDICEFixedConfig",
    "cpq": "ccac.algos.configs:CPQConfig",
    "cpq_fixed": "ccac.algos.configs:CPQFixedConfig",
    "cql_saute": "ccac.algos.configs:CQLSauteConfig",
    "fisor": "ccac.algos.configs:FISORConfig",
    "trebi": "ccac.algos.configs:TREBIConfig",
    "voce": "ccac.algos.configs:VOCEConfig",
}

def get_config_class(name: str):
    """The settings dataclass of algorithm ``name``, imported without torch."""
    try:
        module_name, class_name = CONFIGS[name].split(":")
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(CONFIGS)}") from None
    return getattr(importlib.import_module(module_name), class_name)


_CONFIG_CLASSES = {name: get_config_class(name) for name in CONFIGS}


def _facts(fact: str) -> dict:
    return {name: getattr(config, fact) for name, config in _CONFIG_CLASSES.items()}


# name -> "module:Class", resolved by ``ccac.algos.base.get_algorithm``.
ALGORITHMS: dict[str, str] = _facts("algorithm")
DEFAULT_STEPS: dict[str, int] = _facts("default_steps")
# Named variants and the algorithm each varies.
VARIANT_OF: dict[str, str] = {name: base for name, base in _facts("variant_of").items() if base}
BUDGET_ADAPTIVE = frozenset(name for name, value in _facts("budget_adaptive").items() if value)
STACKED = frozenset(name for name, form in _facts("stacked_form").items() if form)
# The diffusion planners: their rollouts act on the GPU.
ACTS_ON_DEVICE = frozenset(name for name, value in _facts("acts_on_device").items() if value)
# The CCAC family: they train beside a generator (unless their settings say otherwise).
CCAC_FAMILY = frozenset({"ccac"} | {name for name, base in VARIANT_OF.items() if base == "ccac"})
