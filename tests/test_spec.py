"""The run spec (ccac/spec.py): ``ccac train``'s arguments come from its fields, the workflow's
flags parse back to the same spec, and a spec that cannot run is refused before anything
starts. Nothing here imports torch."""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys

import pytest

from ccac.spec import RunSpec


def parse(argv: list[str]) -> RunSpec:
    parser = argparse.ArgumentParser()
    RunSpec.add_arguments(parser)
    return RunSpec.from_args(parser.parse_args(argv))


def test_the_command_line_fills_every_field_and_leaves_the_rest_at_their_defaults():
    spec = parse(["--algo", "ccac", "--data", "d.parquet", "--out", "a", "--out", "b",
                  "--seeds", "3,4", "--steps", "20", "--set", "tau=0.01", "--set", "gamma=0.9",
                  "--generator", "g3.pt", "--generator", "g4.pt", "--eval-every", "10",
                  "--eval-budgets", "5,10", "--quiet"])
    assert spec == RunSpec(algo="ccac", data="d.parquet", outs=("a", "b"), seeds=(3, 4),
                           steps=20, overrides=("tau=0.01", "gamma=0.9"),
                           generators=("g3.pt", "g4.pt"), eval_every=10,
                           eval_budgets=(5.0, 10.0), progress=False)
    assert spec.stacked and spec.budget is None and spec.log_every == 1000


def test_one_run_takes_seed_or_seeds_and_defaults_to_seed_0():
    base = ["--algo", "bc_safe", "--data", "d.parquet", "--out", "run"]
    assert parse(base).seeds == (0,)
    assert parse(base + ["--seed", "7"]) == parse(base + ["--seeds", "7"]) \
        == RunSpec.one("bc_safe", "d.parquet", "run", seed=7)
    assert not parse(base).stacked


def test_the_workflows_flags_parse_back_to_the_same_spec():
    settings = dict(steps=300, budget=12.5, overrides=("critic_lr=3e-4", "note=a b"),
                    device="cuda:1", log_every=50, checkpoint_every=100, eval_every=100,
                    eval_episodes=3, eval_budgets=(5.0, 7.5), progress=False)
    text = RunSpec.flags(**settings)
    spec = parse(["--algo", "cpq", "--data", "d.parquet", "--out", "r", *shlex.split(text)])
    assert spec == RunSpec.one("cpq", "d.parquet", "r", **settings)
    # Unset values leave no flag; an unknown name is an error naming the fields.
    assert RunSpec.flags(eval_every=None, checkpoint_every=None, progress=True) == ""
    assert RunSpec.flags(log_every=1000) == "--log-every 1000"
    with pytest.raises(ValueError, match="no field 'eval_evry'"):
        RunSpec.flags(eval_evry=10)


@pytest.mark.parametrize("changes, message", [
    (dict(outs=("a",), seeds=(0, 1)), "one run folder per seed: 2 seeds, 1 --out folders"),
    (dict(outs=("a", "a"), seeds=(0, 1)), "each run needs its own folder"),
    (dict(generators=("g0.pt", "g1.pt")), "one generator file per seed: 1 seeds, 2"),
    (dict(steps=0), "steps must be positive, got 0"),
    (dict(eval_episodes=-1), "eval_episodes must be positive"),
    (dict(log_every=2.5), "log_every must be an integer"),
    (dict(outs=(), seeds=()), "one run folder per seed"),
])
def test_a_spec_that_cannot_run_is_refused_when_it_is_built(changes, message):
    fields = dict(algo="bc_safe", data="d.parquet", outs=("a",), seeds=(0,))
    with pytest.raises(ValueError, match=message):
        RunSpec(**{**fields, **changes})


def test_every_field_has_a_flag_and_help_and_the_spec_imports_no_torch():
    from dataclasses import fields

    for field in fields(RunSpec):
        assert field.metadata["flag"].startswith("--")
        assert field.metadata["argparse"].get("help"), field.name
    code = "import sys, ccac.spec; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"
