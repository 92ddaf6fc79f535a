"""What a training job needs, as one value: :class:`RunSpec`.

The spec is the job's single statement of its settings. ``ccac train`` builds its arguments from
the spec's fields (each field's flag and help are written once, here), the workflow renders a
grid's settings into the same flags (``RunSpec.flags``), and ``ccac.train.train_runs`` takes the
spec whole. Nothing here imports torch, so the workflow reads it when it builds its jobs.
"""

from __future__ import annotations

import argparse
import math
import shlex
from dataclasses import dataclass, field, fields
from typing import Any

from ccac.config import check_positive


# ------------------------------------------------------------------------------------------------
# Value parsers of the command line (argparse ``type=``), shared by every subcommand


def parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be comma-separated integers, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds must differ, got {text!r}")
    return seeds


def parse_budgets(text: str) -> tuple[float, ...]:
    parts = text.split(",")
    if any(not part.strip() for part in parts):
        raise argparse.ArgumentTypeError(f"budgets must be comma-separated numbers with none "
                                         f"empty, got {text!r}")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"budgets must be comma-separated numbers, got {text!r}")
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"budgets must be finite numbers >= 0, got {text!r}")
    return values


def int_at_least(minimum: int, kind: str):
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a {kind} integer, got {text}")
        return value
    parse.__name__ = f"{kind} integer"  # argparse's "invalid <name> value" for non-integers
    return parse


positive_int = int_at_least(1, "positive")
non_negative_int = int_at_least(0, "non-negative")


def _one_seed(text: str) -> tuple[int, ...]:
    return (int(text),)


DEVICE_HELP = ("torch device: auto (the first CUDA device if torch can use one, else the CPU; "
               "the log says which and why, and warns of a GPU torch cannot use), cpu, cuda "
               "or cuda:N")


def _option(flag: str, default: Any = None, **argparse_kwargs) -> Any:
    """A spec field with its command-line flag and argparse settings (help included)."""
    return field(default=default, metadata={"flag": flag, "argparse": argparse_kwargs})


@dataclass(frozen=True)
class RunSpec:
    """One training job: K >= 1 runs of one algorithm on one dataset, run k with seed
    ``seeds[k]`` into folder ``outs[k]`` (with generator file ``generators[k]`` where the
    algorithm uses one). K > 1 runs train stacked in one process, each folder getting what the
    run alone writes."""

    algo: str = _option("--algo", required=True, help="algorithm, e.g. bc_safe")
    data: str = _option("--data", required=True, help="training dataset (.parquet)")
    outs: tuple[str, ...] = _option(
        "--out", required=True, action="append", metavar="DIR",
        help="run directory (with --seeds, once per seed, in their order)")
    seeds: tuple[int, ...] = _option(
        "--seeds", (0,), type=parse_seeds, metavar="S,S,...",
        help="the runs' seeds (default 0); several train in one process, their networks "
        "stacked (an algorithm with a stacked form: bc_safe, bcq_lag, ccac); each folder holds "
        "what a run alone writes")
    steps: int | None = _option("--steps", type=positive_int,
                                help="gradient steps (default: the algorithm's authors')")
    budget: float | None = _option(
        "--budget", type=float,
        help="cost budget for fixed-threshold methods (default: the task's)")
    overrides: tuple[str, ...] = _option(
        "--set", (), action="append", metavar="KEY=VALUE",
        help="override a setting of the algorithm (`ccac settings ALGO` lists them)")
    generators: tuple[str, ...] | None = _option(
        "--generator", action="append", metavar="G.pt",
        help="generator file from `ccac train-generator` (CCAC's OOD pairs; needed unless "
        "--set ood_source=offline or none; with --seeds, once per seed)")
    device: str = _option("--device", "auto", help=DEVICE_HELP)
    log_every: int = _option("--log-every", 1000, type=positive_int, metavar="K",
                             help="write a log row (train_log.csv: mean update metrics) every "
                             "K steps")
    checkpoint_every: int | None = _option(
        "--checkpoint-every", type=positive_int, metavar="K",
        help="save checkpoint.pt every K steps; rerunning the command resumes from it")
    eval_every: int | None = _option(
        "--eval-every", type=positive_int, metavar="K",
        help="roll the policy out every K steps into eval_log.csv (training curves only: the "
        "saved policy is always the final one)")
    eval_episodes: int = _option("--eval-episodes", 5, type=positive_int, metavar="N",
                                 help="episodes per budget of each periodic evaluation")
    eval_budgets: tuple[float, ...] | None = _option(
        "--eval-budgets", type=parse_budgets, metavar="B,B,...",
        help="budgets of the periodic evaluation (default: the training budget)")
    progress: bool = _option("--quiet", True, action="store_false", help="no progress bar")

    def __post_init__(self):
        def strings(value):
            return None if value is None else tuple(map(str, value))

        for name, value in (("outs", strings(self.outs)), ("seeds", tuple(self.seeds)),
                            ("overrides", tuple(self.overrides)),
                            ("generators", strings(self.generators)),
                            ("eval_budgets", None if self.eval_budgets is None
                             else tuple(self.eval_budgets)), ("data", str(self.data))):
            object.__setattr__(self, name, value)
        if not self.seeds or len(self.outs) != len(self.seeds):
            raise ValueError(f"one run folder per seed: {len(self.seeds)} seeds, "
                             f"{len(self.outs)} --out folders")
        if len(set(self.outs)) != len(self.outs):
            raise ValueError("each run needs its own folder")
        if self.generators is not None and len(self.generators) != len(self.seeds):
            raise ValueError(f"one generator file per seed: {len(self.seeds)} seeds, "
                             f"{len(self.generators)} --generator files")
        counts = {name: getattr(self, name) for name in
                  ("steps", "log_every", "checkpoint_every", "eval_every", "eval_episodes")}
        for name, value in counts.items():
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{name} must be an integer, got {value!r}")
        check_positive(**counts)

    @classmethod
    def one(cls, algo: str, data, out, seed: int = 0, generator=None, **settings) -> RunSpec:
        """The spec of a single run (``settings``: any other field)."""
        return cls(algo=algo, data=data, outs=(out,), seeds=(seed,),
                   generators=None if generator is None else (generator,), **settings)

    @property
    def stacked(self) -> bool:
        return len(self.seeds) > 1

    # -- the command line ------------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """``ccac train``'s arguments, one per field (and ``--seed`` for one run's seed)."""
        for spec_field in fields(cls):
            meta = spec_field.metadata
            default = spec_field.default
            if meta["argparse"].get("action") == "append" and default is not None:
                default = list(default)  # argparse appends to a copy of it
            parser.add_argument(meta["flag"], dest=spec_field.name, default=default,
                                **meta["argparse"])
            if spec_field.name == "seeds":
                parser.add_argument("--seed", dest="seeds", type=_one_seed, metavar="S",
                                    help="the seed of one run (the same as --seeds S)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunSpec:
        return cls(**{spec_field.name: getattr(args, spec_field.name)
                      for spec_field in fields(cls)})

    @classmethod
    def flags(cls, **values) -> str:
        """The command-line text that sets ``values`` (field names; None left out),
        shell-quoted: what the workflow appends to ``ccac train``."""
        known = {spec_field.name: spec_field for spec_field in fields(cls)}
        words: list[str] = []
        for name, value in values.items():
            if name not in known:
                raise ValueError(f"RunSpec has no field {name!r}; fields: {', '.join(known)}")
            spec_field = known[name]
            meta = spec_field.metadata
            flag, action = meta["flag"], meta["argparse"].get("action")
            if value is None or (action == "store_false" and value):
                continue
            if action == "store_false":
                words.append(flag)
            elif action == "append":
                for item in value:
                    words += [flag, shlex.quote(str(item))]
            elif isinstance(value, (tuple, list)):
                words += [flag, ",".join(f"{item:g}" if isinstance(item, float) else str(item)
                                         for item in value)]
            else:
                words += [flag, shlex.quote(f"{value:g}" if isinstance(value, float)
                                            else str(value))]
        return " ".join(words)
