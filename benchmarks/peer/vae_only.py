"""BCQ-L's VAE trained alone, by either code's model and update on either code's batches.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/vae_only.py --data results/data/BallRun/full.parquet \
        --seeds 0,1,2 --out results/peer/vae-only.csv

BCQ-L deploys the VAE's decoding of a clipped prior draw, moved by the actor by at most phi
(0.05), so the VAE sets most of a policy's behaviour, and its loss involves nothing but the
data's (s, a) pairs and its own noise. Per seed and cell: torch seeded with the seed, the
model built (``--model osrl``: OSRL's BCQ-L, whose ``vae_loss`` steps its VAE's optimiser;
``ours``: our BCQ-Lag's ``vae_loss`` and ``step``), then ``--steps`` VAE updates on batches
drawn as one code's training run draws them (``--batches osrl``: OSRL's ``TransitionDataset``
through a loader, numpy's global generator seeded as OSRL's ``seed_all`` seeds it; ``ours``:
our ``TransitionSampler`` seeded with the seed). The VAE is then copied into our BCQ-Lag with
the actor's perturbation switched off (phi = 0) and rolled out as `compare_osrl.py` rolls a
policy out (the rollout seed 1000 + the seed): the VAE-only policy's cost and reward, and the
VAE's loss on one fixed batch of the data.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))
sys.path.insert(0, str(HERE.parents[1]))

from ccac.algos.base import get_algorithm  # noqa: E402
from ccac.data.sampling import TransitionSampler  # noqa: E402

from check_updates import bcq_lag_pairs  # noqa: E402
from compare_osrl import (OSRL_SETTINGS, evaluate, kept_rows, load_dataset,  # noqa: E402
                          osrl_bcq_lag, osrl_data, print_row)


def osrl_batches(base: dict, seed: int):
    """(obs, act) batches as OSRL's BCQ-L script draws them after ``seed_all(seed)``."""
    from osrl.common import TransitionDataset
    from torch.utils.data import DataLoader

    s = OSRL_SETTINGS["bcq_lag"]
    np.random.seed(seed)
    data = {key: np.copy(value) for key, value in base.items()}
    dataset = TransitionDataset(data, reward_scale=s["reward_scale"], cost_scale=s["cost_scale"])
    loader = iter(DataLoader(dataset, batch_size=s["batch_size"], num_workers=0))
    while True:
        obs, _, act, *_ = next(loader)
        yield obs, act


def our_batches(data, seed: int, batch_size: int):
    sampler = TransitionSampler(data, "cpu", seed)
    while True:
        batch = sampler.sample(batch_size)
        yield batch.obs, batch.act


def train_vae(model: str, batches: str, seed: int, steps: int, data, base, budget: float,
              horizon: int):
    """Our BCQ-Lag holding the trained VAE (and untrained other networks)."""
    s = OSRL_SETTINGS["bcq_lag"]
    cls = get_algorithm("bcq_lag")
    torch.manual_seed(seed)
    if model == "osrl":
        osrl = osrl_bcq_lag(data.obs_dim, data.act_dim, budget, horizon)
        osrl.setup_optimizers(s["actor_lr"], s["critic_lr"], s["vae_lr"])
    else:
        ours = cls(cls.Config(), data.obs_dim, data.act_dim, budget=budget)
    stream = (osrl_batches(base, seed) if batches == "osrl"
              else our_batches(data, seed, s["batch_size"]))
    for _ in range(steps):
        obs, act = next(stream)
        if model == "osrl":
            osrl.vae_loss(obs, act)
        else:
            z = ours.draw_latents(len(obs))
            ours.step("vae", ours.vae.loss(obs, act, ours.config.vae_beta, z.vae))
    if model == "osrl":
        ours = cls(cls.Config(), data.obs_dim, data.act_dim, budget=budget)
        with torch.no_grad():
            for name, (theirs, mine) in bcq_lag_pairs(osrl, ours).items():
                if name.startswith("vae"):
                    mine.copy_(theirs)
    return ours


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--cells", default="osrl/osrl,ours/ours,osrl/ours,ours/osrl",
                        help="MODEL/BATCHES pairs, comma-separated")
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    data, task, returns = load_dataset(args.data)
    base, _ = osrl_data(args.data, task.name, args.budget)
    fixed = np.random.default_rng(12345).integers(len(data), size=4096)
    fixed_obs = torch.as_tensor(data.observations[fixed], dtype=torch.float32)
    fixed_act = torch.as_tensor(data.actions[fixed], dtype=torch.float32)
    out = Path(args.out)
    rows = kept_rows(out)
    done = {(r["model"], r["batches"], int(r["seed"])) for r in rows}
    for seed in (int(s) for s in args.seeds.split(",")):
        for cell in args.cells.split(","):
            model, batches = cell.split("/")
            if (model, batches, seed) in done:
                continue
            started = time.perf_counter()
            agent = train_vae(model, batches, seed, args.steps, data, base, args.budget,
                              task.horizon)
            train_s = time.perf_counter() - started
            with torch.no_grad():
                torch.manual_seed(0)
                fixed_loss = float(agent.vae.loss(fixed_obs, fixed_act, agent.config.vae_beta))
            agent.actor.phi = 0.0
            rows.append({"model": model, "batches": batches, "seed": seed, "steps": args.steps,
                         "train_s": round(train_s, 1), "fixed_batch_loss": fixed_loss,
                         **evaluate(agent, task.name, args.budget, args.episodes, 1000 + seed,
                                    returns)})
            print_row(rows[-1])
            out.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(rows).to_csv(out, index=False)
    table = pd.DataFrame(rows)
    print(table.pivot_table(index="seed", columns=["model", "batches"],
                            values="cost_return").round(2).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
