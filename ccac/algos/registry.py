"""The algorithms by name, without importing any of them (nor torch): the workflow reads this
when it builds its jobs. ``tests/test_algorithms.py`` checks it against the classes."""

# name -> "module:Class", resolved by ``ccac.algos.base.get_algorithm``.
ALGORITHMS: dict[str, str] = {
    "bc_safe": "ccac.algos.bc_safe:BCSafe",
    "bcq_lag": "ccac.algos.bcq_lag:BCQLag",
    "bcq_lag_fixed": "ccac.algos.bcq_lag:BCQLagFixed",
    "bear_lag": "ccac.algos.bear_lag:BEARLag",
    "bear_lag_fixed": "ccac.algos.bear_lag:BEARLagFixed",
    "ccac": "ccac.algos.ccac.method:CCAC",
    "ccac_variant": "ccac.algos.ccac.variants:CCACVariant",
    "ccac_tuned": "ccac.algos.ccac.variants:CCACTuned",
    "cdt": "ccac.algos.cdt:CDT",
    "coptidice": "ccac.algos.coptidice:COptiDICE",
    "coptidice_fixed": "ccac.algos.coptidice:COptiDICEFixed",
    "cpq": "ccac.algos.cpq:CPQ",
    "cpq_fixed": "ccac.algos.cpq:CPQFixed",
    "cql_saute": "ccac.algos.cql_saute:CQLSaute",
    "fisor": "ccac.algos.fisor:FISOR",
    "trebi": "ccac.algos.trebi:TREBI",
    "voce": "ccac.algos.voce:VOCE",
}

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

# Named variants and the algorithm each varies: a variant trains on its base's schedule, takes
# the budget as its base does and belongs to its base's family.
VARIANT_OF: dict[str, str] = {
    "ccac_variant": "ccac",
    "ccac_tuned": "ccac",
    "bcq_lag_fixed": "bcq_lag",
    "bear_lag_fixed": "bear_lag",
    "cpq_fixed": "cpq",
    "coptidice_fixed": "coptidice",
}

# The number of gradient steps each algorithm's authors train for (`ccac train` without
# --steps): FISOR's authors run 1 000 001 updates, VOCE's 3000 epochs of 10.
DEFAULT_STEPS: dict[str, int] = {
    "bc_safe": 100_000,
    "bcq_lag": 100_000,
    "bear_lag": 300_000,
    "ccac": 200_000,
    "cdt": 100_000,
    "coptidice": 100_000,
    "cpq": 100_000,
    "cql_saute": 200_000,
    "fisor": 1_000_001,
    "trebi": 1_000_000,
    "voce": 30_000,
}
DEFAULT_STEPS.update({variant: DEFAULT_STEPS[base] for variant, base in VARIANT_OF.items()})


def _with_variants(names: set[str]) -> frozenset[str]:
    return frozenset(names | {variant for variant, base in VARIANT_OF.items() if base in names})


# Those that take the budget at deployment (fed in and decremented online); every
# other one is trained for one fixed budget.
BUDGET_ADAPTIVE = _with_variants({"ccac", "cdt", "cql_saute", "trebi"})

# The CCAC family: they train beside a generator (unless their settings say otherwise).
CCAC_FAMILY = _with_variants({"ccac"})
# The diffusion planners, which sample at every step: their rollouts act on the GPU, every
# other policy is a few small layers that a CPU core runs faster than a kernel launch.
ACTS_ON_DEVICE = frozenset({"fisor", "trebi"})
# The algorithms with a stacked form (several seeds in one process: `ccac train --seeds`, the
# workflow's `train.runs_per_job`); the class says so too (``Algorithm.Stacked``), tested.
STACKED = _with_variants({"bc_safe", "bcq_lag"}) | {"ccac"}  # not CCAC's variants


def get_config_class(name: str):
    """The settings dataclass of algorithm ``name``, imported without torch."""
    import importlib

    try:
        module_name, class_name = CONFIGS[name].split(":")
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}") from None
    return getattr(importlib.import_module(module_name), class_name)
