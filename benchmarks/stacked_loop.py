"""Milliseconds per step of the whole stacked training loop: K runs of one algorithm trained
by ``ccac.train.train_stacked`` on a real dataset, as a grid's stacked job trains them
(sampling, metrics and log rows included), not the update alone that ``stacked_speed.py``
times.

The time per step is read off the runs' own training logs: the elapsed time between the first
and the last log row over the steps between them, so start-up (loading the data, building
and moving the networks, CUDA's first calls) is left out. CCAC gets a freshly initialised
generator file per run, fine-tuned beside the policy as in the reference recipe.

Usage: python benchmarks/stacked_loop.py [--algo ccac] [--k 16] [--steps 60] [--log-every 20]
       [--device auto] [--data results/data/BallRun/full.parquet] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import tempfile
import time
from pathlib import Path

import torch

from ccac.algos.base import get_algorithm
from ccac.algos.ccac.generator import Generator
from ccac.algos.ccac.generator_file import save_generator
from ccac.data import dataset
from ccac.train import train_stacked


def per_step_ms(train_log: Path) -> float:
    """ms per step between the first and the last row of a run's train_log.csv."""
    with open(train_log) as f:
        rows = list(csv.DictReader(f))
    if len(rows) < 2:
        raise ValueError(f"{train_log}: need two log rows; lower --log-every")
    first, last = rows[0], rows[-1]
    return ((float(last["time_s"]) - float(first["time_s"]))
            / (int(last["step"]) - int(first["step"])) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="ccac", help="an algorithm with a stacked form")
    parser.add_argument("--k", type=int, default=16, help="runs in the one process")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--log-every", type=int, default=20)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--data", default="results/data/BallRun/full.parquet")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of the algorithm")
    args = parser.parse_args()
    if get_algorithm(args.algo).Stacked is None:
        parser.error(f"{args.algo} has no stacked form")
    data = dataset.load(args.data)
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        generators = None
        if hasattr(get_algorithm(args.algo), "attach_generator"):
            generators = []
            for k in range(args.k):
                torch.manual_seed(k)
                generators.append(str(work / f"G{k}.pt"))
                save_generator(Generator.for_dataset(data), generators[-1],
                               data_path=args.data, seed=k, steps=0)
        outs = [str(work / f"run{k}") for k in range(args.k)]
        started = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):  # the runs' own log lines
            train_stacked(args.algo, args.data, outs, list(range(args.k)), steps=args.steps,
                          overrides=args.set, device=args.device, progress=False,
                          log_every=args.log_every, generators=generators)
        wall = time.perf_counter() - started
        ms = per_step_ms(Path(outs[0]) / "train_log.csv")
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    label = torch.cuda.get_device_name(0) if device.startswith("cuda") else (
        f"CPU, {torch.get_num_threads()} thread(s)")
    print(f"{args.algo}, K = {args.k} runs stacked, {args.steps} steps on {data.task} "
          f"({label}; settings {' '.join(args.set) or 'the defaults'})")
    print(f"whole loop: {ms:.2f} ms per step of all {args.k} runs, {1e3 / ms:.1f} steps/s "
          f"per run; {wall:.1f} s in all, start-up included")


if __name__ == "__main__":
    main()
