"""Milliseconds per training update of every algorithm at its default sizes, on a real dataset.

For each algorithm of ``ccac.algos.registry`` and each thread count: the median wall time of
``--repeats`` blocks of ``--steps`` updates (after a warm-up), with batches drawn by the
algorithm's own sampler, and what its default step count would take at that speed; then the
ms of one ``act`` call on 10 states (a rollout step of 10 episodes). CCAC runs
with ``ood_source=offline`` here, so it needs no generator file; ``update_speed.py`` times it
with its generator and against naive variants.

Usage: python benchmarks/algorithm_speed.py [--data results/data/BallRun/full.parquet]
       [--algos bc_safe,cpq] [--steps 10] [--repeats 3] [--threads 1,2]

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

from ccac.algos.base import get_algorithm
from ccac.algos.registry import ALGORITHMS
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.tasks import get_task

OVERRIDES = {"ccac": ["ood_source=offline"]}


ACT_STATES = 10  # states per act call: one per env of a rollout of 10 episodes


def time_updates(name: str, data, steps: int, repeats: int) -> tuple[float, float]:
    """Median ms per update of ``name`` with its default config, and ms per ``act`` call on
    ``ACT_STATES`` states (a diffusion policy's sampler dominates its rollout)."""
    cls = get_algorithm(name)
    config = apply_overrides(cls.Config(), OVERRIDES.get(name, []))
    torch.manual_seed(0)
    algo = cls(config, data.obs_dim, data.act_dim, get_task(data.task).eval_budget, "cpu")
    train_data = algo.prepare_data(data)
    sampler = algo.make_sampler(train_data, torch.device("cpu"), 0)
    for _ in range(2):  # warm-up: first-call allocations
        algo.update(sampler.sample(config.batch_size))
    blocks = []
    for _ in range(repeats):
        batches = [sampler.sample(config.batch_size) for _ in range(steps)]
        start = time.perf_counter()
        for batch in batches:
            algo.update(batch)
        blocks.append((time.perf_counter() - start) / steps * 1000)
    obs = data.observations[:ACT_STATES]
    kappa = np.full(ACT_STATES, get_task(data.task).eval_budget, dtype=np.float32)
    extra = {}
    if cls.stateful:
        algo.reset(ACT_STATES, float(kappa[0]))
        extra = {"env_ids": np.arange(ACT_STATES)}
    act_times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        algo.act(obs, kappa, **extra)
        act_times.append((time.perf_counter() - start) * 1000)
    return statistics.median(blocks), statistics.median(act_times[1:])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="results/data/BallRun/full.parquet")
    parser.add_argument("--algos", default=",".join(ALGORITHMS))
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2")
    args = parser.parse_args()
    if not Path(args.data).is_file():
        print(f"error: {args.data}: no such dataset (run the workflow, or give --data)",
              file=sys.stderr)
        return 2
    data = dataset.load(args.data)
    threads = [int(t) for t in args.threads.split(",")]
    print(f"{args.data}: {data.task}, {len(data)} transitions; median of {args.repeats} x "
          f"{args.steps} updates, CPU")
    print(f"{'algorithm':<11} {'batch':>5} " + " ".join(f"{f'{n} thr ms':>10}" for n in threads)
          + f" {'default steps':>14} {'hours':>7} {'act ms':>7}")
    for name in args.algos.split(","):
        cls = get_algorithm(name)
        results, act_ms = [], []
        for n in threads:
            torch.set_num_threads(n)
            update, act = time_updates(name, data, args.steps, args.repeats)
            results.append(update)
            act_ms.append(act)
        hours = cls.default_steps * min(results) / 1000 / 3600
        print(f"{name:<11} {cls.Config().batch_size:>5} "
              + " ".join(f"{ms:>10.1f}" for ms in results)
              + f" {cls.default_steps:>14,} {hours:>7.1f} {min(act_ms):>7.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
