"""Each code's trained BCQ-L weights acting through both codes' act paths.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root, on the weights
`compare_osrl.py --trace-dir DIR` kept:

    .peer/osrl/bin/python benchmarks/peer/cross_act.py --data results/data/BallRun/full.parquet \
        --trace-dir DIR --out results/peer/bcq-lag-cross-act.csv

Every BCQ-L weight file in DIR (OSRL's model state_dict, our policy.pt) is loaded into both
OSRL's model and ours (`check_updates.bcq_lag_pairs`) and rolled out through each one's act
path as `compare_osrl.py` rolls them out: the rollout seed 1000 + the training seed, the same
episodes, torch's generator seeded by the rollout. A weight file's own act path gives back its
row of compare_osrl's table; the other path says whether the act path, not the weights, makes
a difference.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pandas as pd
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))
sys.path.insert(0, str(HERE.parents[1]))

from ccac.algos.base import get_algorithm  # noqa: E402
from ccac.io import load_weights  # noqa: E402

from check_updates import bcq_lag_pairs  # noqa: E402
from compare_osrl import (OSRLPolicy, evaluate, load_dataset, osrl_bcq_lag,  # noqa: E402
                          print_row)

WEIGHTS = re.compile(r"(?P<code>osrl|ours)-bcq_lag-seed(?P<seed>\d+)(?P<rest>.*)\.pt")


def both_models(path: Path, code: str, data, horizon: int, budget: float):
    """OSRL's BCQ-L and ours, both holding the weights in ``path``."""
    cls = get_algorithm("bcq_lag")
    ours = cls(cls.Config(), data.obs_dim, data.act_dim, budget=budget)
    osrl = osrl_bcq_lag(data.obs_dim, data.act_dim, budget, horizon)
    if code == "osrl":
        osrl.load_state_dict(torch.load(path))
    else:
        ours.load_state_dict(load_weights(path))
    with torch.no_grad():
        for theirs, mine in bcq_lag_pairs(osrl, ours).values():
            source, target = (theirs, mine) if code == "osrl" else (mine, theirs)
            target.copy_(source)
    osrl.eval()
    return OSRLPolicy(osrl, deterministic_args=True), ours


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--trace-dir", required=True, help="compare_osrl.py's --trace-dir")
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", required=True, help="CSV, one row per weight file and act path")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    data, task, returns = load_dataset(args.data)
    rows = []
    for path in sorted(Path(args.trace_dir).glob("*-bcq_lag-seed*.pt")):
        match = WEIGHTS.fullmatch(path.name)
        if match is None:
            continue
        code, seed = match["code"], int(match["seed"])
        theirs_act, our_act = both_models(path, code, data, task.horizon, args.budget)
        for act, policy in (("osrl", theirs_act), ("ours", our_act)):
            rows.append({"weights": code, "seed": seed, "settings": match["rest"].lstrip("-"),
                         "act": act, **evaluate(policy, task.name, args.budget,
                                                args.episodes, 1000 + seed, returns)})
            print_row(rows[-1])
    if not rows:
        raise SystemExit(f"{args.trace_dir}: no BCQ-L weight files (<code>-bcq_lag-seed<S>*.pt)")
    table = pd.DataFrame(rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False)
    print(table.pivot_table(index=["weights", "seed"], columns="act",
                            values="cost_return").round(2).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
