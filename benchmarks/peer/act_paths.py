"""The same BCQ-L weights acting through OSRL's ``act`` and ours, on the same start states.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/act_paths.py --data results/data/BallRun/full.parquet

OSRL's BCQ-L is trained as `compare_osrl.py` trains it (seed, steps, budget 5), its weights
are copied into our BCQ-Lag (`check_updates.bcq_lag_pairs`), and both are rolled out as
`compare_osrl.py` rolls them out (`ccac.rollout.run_episodes`) on the rollout seeds 1000 ... 1000 + ``--eval-seeds`` - 1: OSRL's
policy one state at a time, ours batched. The mean cost and reward per rollout seed of each
say whether the two act alike.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))
sys.path.insert(0, str(HERE.parents[1]))

from ccac.algos.base import get_algorithm  # noqa: E402

from check_updates import bcq_lag_pairs  # noqa: E402
from compare_osrl import evaluate, load_dataset, osrl_data, train_osrl  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--eval-seeds", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    data, task, returns = load_dataset(args.data)
    base, env = osrl_data(args.data, task.name, args.budget)
    policy = train_osrl("bcq_lag", {k: np.copy(v) for k, v in base.items()}, env, args.budget,
                        args.steps, args.seed, task.horizon)
    cls = get_algorithm("bcq_lag")
    ours = cls(cls.Config(), data.obs_dim, data.act_dim, budget=args.budget)
    with torch.no_grad():
        for theirs, mine in bcq_lag_pairs(policy.model, ours).values():
            mine.copy_(theirs)
    for name, actor in (("OSRL's act", policy), ("ours", ours)):
        rows = [evaluate(actor, task.name, args.budget, args.episodes, seed, returns)
                for seed in range(1000, 1000 + args.eval_seeds)]
        costs, rewards = [r["cost_return"] for r in rows], [r["reward_return"] for r in rows]
        print(f"{name}: cost per rollout seed {np.round(costs, 2).tolist()}; mean "
              f"{np.mean(costs):.3f} (sd {np.std(costs, ddof=1):.2f}), reward "
              f"{np.mean(rewards):.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
