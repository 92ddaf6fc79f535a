"""The package's architecture: every module imports only from the layers below its own
(pyproject.toml's import-linter contracts), and no two modules import each other round a cycle."""

from __future__ import annotations

import itertools
from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_the_layer_contracts_hold(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True,
                        no_logo=True) == 0


def test_no_import_cycle_between_modules():
    """Deferred (in-function) imports count too: a cycle hidden in a function is still one."""
    graph = grimp.build_graph("ccac", cache_dir=None)
    modules = sorted(graph.modules)
    cycles = [(a, b) for a, b in itertools.combinations(modules, 2)
              if graph.direct_import_exists(importer=a, imported=b)
              and graph.chain_exists(importer=b, imported=a)]
    cycles += [(b, a) for a, b in itertools.combinations(modules, 2)
               if graph.direct_import_exists(importer=b, imported=a)
               and graph.chain_exists(importer=a, imported=b)]
    # A package's __init__ and its own modules are not a cycle of code.
    cycles = [(a, b) for a, b in cycles if not (a.startswith(b + ".") or b.startswith(a + "."))]
    assert cycles == []
