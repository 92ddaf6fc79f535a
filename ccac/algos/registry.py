"""The algorithms by name, without importing any of them (nor torch): the workflow reads this
when it builds its jobs. ``tests/test_algorithms.py`` checks it against the classes."""

# name -> "module:Class", resolved by ``ccac.algos.base.get_algorithm``.
ALGORITHMS: dict[str, str] = {
    "bc_safe": "ccac.algos.bc_safe:BCSafe",
    "bcq_lag": "ccac.algos.bcq_lag:BCQLag",
    "bear_lag": "ccac.algos.bear_lag:BEARLag",
    "ccac": "ccac.algos.ccac:CCAC",
    "cdt": "ccac.algos.cdt:CDT",
    "coptidice": "ccac.algos.coptidice:COptiDICE",
    "cpq": "ccac.algos.cpq:CPQ",
    "cql_saute": "ccac.algos.cql_saute:CQLSaute",
    "fisor": "ccac.algos.fisor:FISOR",
    "trebi": "ccac.algos.trebi:TREBI",
    "voce": "ccac.algos.voce:VOCE",
}

# Those that take the budget at deployment (fed in and decremented online); every
# other one is trained for one fixed budget.
BUDGET_ADAPTIVE = frozenset({"ccac", "cdt", "cql_saute", "trebi"})
