"""Milliseconds per training update of every algorithm at its default sizes, on a real dataset.

For each algorithm of ``ccac.algos.registry`` and each thread count: the median wall time of
``--repeats`` blocks of ``--steps`` updates (after a warm-up), with batches drawn by the
algorithm's own sampler, and what its default step count would take at that speed; then the
ms of one ``act`` call on 10 states (a rollout step of 10 episodes). CCAC runs
with ``ood_source=offline`` here, so it needs no generator file; ``update_speed.py`` times it
with its generator and against naive variants.

Usage: python benchmarks/algorithm_speed.py [--data results/data/BallRun/full.parquet]
       [--algos bc_safe,cpq] [--steps 10] [--repeats 3] [--threads 1,2] [--clock cpu]

Each row also counts one update's operators that launch work and its matrix-product GFLOP:
on a GPU an update of these small networks is bound by kernel launches, so the count (times
~10 us a launch in eager PyTorch) estimates its GPU time where no GPU has been measured
(workflow/costs.yaml, config/README.md).

Everything but CDT and TREBI takes ~5 min on 2 cores. CDT at its reference batch of 2048
windows takes ~13 s per update on this 2-core CPU (~300 GFLOP per update; 76 GFLOP at batch
512, which runs at ~61 GFLOP/s), so time it alone with ``--algos cdt --steps 2
--repeats 1``. Measured (BallRun, ms per update):

- 2-core AMD EPYC, idle, 2026-12-17, 1 / 2 threads, before the baselines followed OSRL:
  bc_safe 4.7 / 2.8, bcq_lag 110 / 60, bear_lag 192 / 119, ccac (offline OOD) 53 / 35,
  coptidice 31 / 17, cpq 55 / 32, cql_saute 136 / 104, cdt - / 12700.
- 2-core Intel Xeon 2.0 GHz, 2026-12-18, 1 thread (a single-threaded job on the other core),
  at OSRL's settings (4 critics for BCQ-Lag and BEAR-Lag, 10 policy samples for CPQ):
  bc_safe 10.5, bcq_lag 518, bear_lag 537, ccac (offline OOD) 164, coptidice 71, cpq 322,
  cql_saute 405; the default grid's small CDT (batch 128, width 64, 2 blocks) 376.
- Same machine, 1 thread, the paper's other three baselines at their authors' settings:
  fisor 733 (95 ms per act), voce 1839 (0.9 ms per act), trebi 580 (140 s per act: 20 U-Net
  passes and 80 value gradients on 64 windows per state; time it alone with ``--algos trebi
  --steps 5 --repeats 1``, about 6 minutes).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from ccac.algos.base import get_algorithm
from ccac.algos.registry import ALGORITHMS, CCAC_FAMILY, DEFAULT_STEPS
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.tasks import get_task

OVERRIDES = {name: ["ood_source=offline"] for name in CCAC_FAMILY}


ACT_STATES = 10  # states per act call: one per env of a rollout of 10 episodes


# Operators that only relabel a tensor's memory (no kernel runs on a GPU).
NO_KERNEL = {"view", "_unsafe_view", "t", "transpose", "expand", "slice", "select", "unsqueeze",
             "squeeze", "permute", "detach", "alias", "as_strided", "reshape", "unbind",
             "split", "split_with_sizes", "chunk", "lift_fresh", "_reshape_alias"}


class OperatorCount(TorchDispatchMode):
    """Counts the operators that launch work (one GPU kernel launch each, roughly)."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket.__name__ not in NO_KERNEL:
            self.count += 1
        return func(*args, **(kwargs or {}))


def count_update(algo, batch) -> tuple[int, float]:
    """(operators launching work, GFLOP of its matrix products) of one update on ``batch``."""
    ops, flops = OperatorCount(), FlopCounterMode(display=False)
    with flops, ops:
        algo.update(batch)
    return ops.count, flops.get_total_flops() / 1e9


def time_updates(name: str, data, steps: int, repeats: int, clock=time.perf_counter,
                 settings: list[str] | None = None, device: str = "cpu"
                 ) -> tuple[float, float, int, float]:
    """Median ms per update of ``name`` with its default config, ms per ``act`` call on
    ``ACT_STATES`` states (a diffusion policy's sampler dominates its rollout), and one update's
    operator count and GFLOP. ``clock=time.process_time`` times CPU seconds, which a busy
    machine's other processes do not inflate as they do wall time. ``settings`` (``key=value``)
    resize it, as a grid entry's overrides do. On a CUDA ``device`` the clock is read after the
    device has finished its queued work."""
    device = torch.device(device)

    def now() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return clock()

    cls = get_algorithm(name)
    config = apply_overrides(cls.Config(), OVERRIDES.get(name, []) + list(settings or []))
    torch.manual_seed(0)
    algo = cls(config, data.obs_dim, data.act_dim, get_task(data.task).eval_budget, device)
    train_data = algo.prepare_data(data)
    sampler = algo.make_sampler(train_data, device, 0)
    for _ in range(2):  # warm-up: first-call allocations
        algo.update(sampler.sample(config.batch_size))
    blocks = []
    for _ in range(repeats):
        batches = [sampler.sample(config.batch_size) for _ in range(steps)]
        start = now()
        for batch in batches:
            algo.update(batch)
        blocks.append((now() - start) / steps * 1000)
    obs = data.observations[:ACT_STATES]
    kappa = np.full(ACT_STATES, get_task(data.task).eval_budget, dtype=np.float32)
    extra = {}
    if cls.stateful:
        algo.reset(ACT_STATES, float(kappa[0]))
        extra = {"env_ids": np.arange(ACT_STATES)}
    act_times = []
    for _ in range(repeats + 1):
        start = now()
        algo.act(obs, kappa, **extra)
        act_times.append((now() - start) * 1000)
    ops, gflop = count_update(algo, sampler.sample(config.batch_size))
    return statistics.median(blocks), statistics.median(act_times[1:]), ops, gflop


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="results/data/BallRun/full.parquet")
    parser.add_argument("--algos", default=",".join(ALGORITHMS))
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall: elapsed time (an idle machine); cpu: CPU seconds of this "
                        "process, for a machine other jobs share (at one thread)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]: where the updates run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of the algorithms measured (repeatable), to price a grid "
                        "entry whose overrides resize it (its `costs` in the grid file)")
    args = parser.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    if not Path(args.data).is_file():
        print(f"error: {args.data}: no such dataset (run the workflow, or give --data)",
              file=sys.stderr)
        return 2
    data = dataset.load(args.data)
    threads = [int(t) for t in args.threads.split(",")]
    print(f"{args.data}: {data.task}, {len(data)} transitions; median of {args.repeats} x "
          f"{args.steps} updates, {args.device}, {args.clock} clock")
    print(f"{'algorithm':<11} {'batch':>5} " + " ".join(f"{f'{n} thr ms':>10}" for n in threads)
          + f" {'default steps':>14} {'hours':>7} {'act ms':>7} {'ops':>6} {'GFLOP':>7}")
    for name in args.algos.split(","):
        cls = get_algorithm(name)
        results, act_ms = [], []
        for n in threads:
            torch.set_num_threads(n)
            update, act, ops, gflop = time_updates(name, data, args.steps, args.repeats, clock,
                                                   args.set, args.device)
            results.append(update)
            act_ms.append(act)
        hours = DEFAULT_STEPS[name] * min(results) / 1000 / 3600
        batch_size = apply_overrides(cls.Config(), args.set).batch_size
        print(f"{name:<11} {batch_size:>5} "
              + " ".join(f"{ms:>10.1f}" for ms in results)
              + f" {DEFAULT_STEPS[name]:>14,} {hours:>7.1f} {min(act_ms):>7.1f} {ops:>6} "
              f"{gflop:>7.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
