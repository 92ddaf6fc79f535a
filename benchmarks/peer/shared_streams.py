"""Our BCQ-Lag trained on OSRL's random numbers: OSRL's initial weights, its batch indices and
its latent draws, so the two codes' runs part only by floating-point rounding.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/shared_streams.py --data results/data/BallRun/full.parquet \
        --seeds 0,1 --out results/peer/bcq-lag-shared-streams.csv

Per seed, OSRL's BCQ-L is set up as `compare_osrl.py` sets it up (``build_osrl``: OSRL's
``seed_all``, its model, its loader), up to its first update. Our ``ccac train`` then runs
with three things taken from that point: the initial weights (copied,
`check_updates.bcq_lag_pairs`), torch's generator state (from which both codes draw their
VAE latents, in the same order and shapes: `check_updates.py --algo bcq_lag`) and numpy's
(from which OSRL's ``TransitionDataset`` draws each row of a batch with ``np.random.choice``;
ours draws the same calls from a copy). The run is rolled out as compare_osrl rolls out a run
and written in its format (code ``ours``, settings ``osrl_streams``), so its rows sit beside
OSRL's rows of a `compare_osrl.py` table of the same seeds.

``--check-steps N`` asks first whether the sharing works: OSRL's run and ours, N updates each
from that point, compared parameter by parameter (float32: they part by rounding only, about
1e-6 relative after the first updates).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))
sys.path.insert(0, str(HERE.parents[1]))

from ccac.algos.base import get_algorithm  # noqa: E402
from ccac.data.sampling import Batch, TransitionSampler  # noqa: E402
from ccac.train import train  # noqa: E402

from check_updates import bcq_lag_pairs, relative_difference  # noqa: E402
from compare_osrl import (build_osrl, evaluate, kept_rows, load_dataset,  # noqa: E402
                          osrl_data, print_row)


class OSRLRowSampler:
    """Our batches, each row drawn as OSRL's ``TransitionDataset`` draws it: one
    ``choice(N)`` call per row, from a numpy generator in the given state."""

    def __init__(self, data, numpy_state):
        self.rows = TransitionSampler(data, "cpu", 0)
        self.random = np.random.RandomState()
        self.random.set_state(numpy_state)

    def sample(self, batch_size: int) -> Batch:
        index = torch.as_tensor([self.random.choice(len(self.rows)) for _ in range(batch_size)])
        return Batch(**{name: tensor[index] for name, tensor in self.rows.tensors.items()})

    def get_state(self):
        raise NotImplementedError("a diagnostic sampler: runs with it are not checkpointed")

    def set_state(self, state):
        raise NotImplementedError("a diagnostic sampler: runs with it are not checkpointed")


def osrl_start(base: dict, env, budget: float, seed: int, horizon: int):
    """OSRL's BCQ-L just before its first update: (model, trainer, batches, torch's
    generator state, numpy's)."""
    data = {key: np.copy(value) for key, value in base.items()}
    model, trainer, batches = build_osrl("bcq_lag", data, env, budget, seed, horizon)
    return model, trainer, batches, torch.get_rng_state(), np.random.get_state()


@contextlib.contextmanager
def on_osrl_streams(osrl_model, torch_state, numpy_state):
    """While inside, our BCQ-Lag starts from ``osrl_model``'s weights and torch's generator
    in ``torch_state`` (set once its data is prepared, just before its sampler is made), and
    samples with ``OSRLRowSampler``."""
    cls = get_algorithm("bcq_lag")
    prepare, make_sampler = cls.prepare_data, cls.make_sampler

    def prepare_data(self, data, source="<dataset>"):
        prepared = prepare(self, data, source)
        with torch.no_grad():
            for theirs, mine in bcq_lag_pairs(osrl_model, self).values():
                mine.copy_(theirs)
        torch.set_rng_state(torch_state)
        return prepared

    cls.prepare_data = prepare_data
    cls.make_sampler = lambda self, data, device, seed: OSRLRowSampler(data, numpy_state)
    try:
        yield
    finally:
        cls.prepare_data, cls.make_sampler = prepare, make_sampler


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--check-steps", type=int, default=0, metavar="N",
                        help="only compare OSRL's run and ours over N updates, seed by seed")
    parser.add_argument("--out", help="CSV in compare_osrl.py's format (kept rows not rerun)")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    data, task, returns = load_dataset(args.data)
    base, env = osrl_data(args.data, task.name, args.budget)
    out = Path(args.out) if args.out else None
    rows = kept_rows(out) if out is not None else []
    done = {int(r["seed"]) for r in rows if r["settings"] == "osrl_streams"
            and int(r["steps"]) == args.steps}
    for seed in (int(s) for s in args.seeds.split(",")):
        if not args.check_steps and seed in done:
            print(f"kept from {out}: seed {seed}", flush=True)
            continue
        model, trainer, batches, torch_state, numpy_state = osrl_start(
            base, env, args.budget, seed, task.horizon)
        started = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp, on_osrl_streams(model, torch_state,
                                                                   numpy_state):
            ours = train("bcq_lag", args.data, str(Path(tmp) / "run"),
                         steps=args.check_steps or args.steps, seed=seed, budget=args.budget,
                         device="cpu", progress=False,
                         log_every=max(1, args.check_steps or args.steps))
        train_s = time.perf_counter() - started
        if args.check_steps:
            torch.set_rng_state(torch_state)  # OSRL's run from the same point
            np.random.set_state(numpy_state)
            for _ in range(args.check_steps):
                trainer.train_one_step(*next(batches))
            worst, where = relative_difference(bcq_lag_pairs(model, ours))
            print(f"seed {seed}: after {args.check_steps} updates on shared streams, the "
                  f"largest relative difference {worst:.2e} ({where})", flush=True)
            continue
        rows.append({"code": "ours", "algo": "bcq_lag", "seed": seed, "steps": args.steps,
                     "budget": args.budget, "settings": "osrl_streams",
                     "train_s": round(train_s, 1),
                     **evaluate(ours, task.name, args.budget, args.episodes, 1000 + seed,
                                returns)})
        print_row(rows[-1])
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(rows).to_csv(out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
