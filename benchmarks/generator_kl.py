"""Where the generator's training KL comes from: per-batch KL against the held-out KL.

Trains the CVAE and classifier as `ccac train-generator` does (same split, sampler and
seeds) and prints, every 250 steps, the mean and median batch KL over the interval, how many
batches' KL exceeded 1000, the held-out KL and reconstruction, and the classifier's held-out
accuracy; for a batch over 1000 it names the sample that carried most of it (its kappa, its
encoder's largest |mean| and log-std). docs/findings/generator-kl.md, used it on CarCircle:

    python benchmarks/generator_kl.py results/data/CarCircle/full.parquet 3000
    python benchmarks/generator_kl.py results/data/CarCircle/full.parquet 3000 kappa_input=normalised
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.sampling import TransitionSampler
from ccac.algos.ccac.generator import Generator, GeneratorConfig, GeneratorTrainer, gaussian_kl
from ccac.algos.ccac.pretrain import HoldoutSet, split_episodes

SPIKE = 1000.0  # a batch KL above this is a spike (a settled CVAE reads about 0.1-3)
INTERVAL = 250


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("steps", type=int)
    parser.add_argument("settings", nargs="*", metavar="KEY=VALUE",
                        help="generator settings (`ccac settings generator`)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    data = dataset.load(args.data)
    print(f"{args.data}: {len(data)} transitions; kappa median / p99 / max "
          + " / ".join(f"{v:g}" for v in np.percentile(data.kappa, [50, 99, 100])))
    config = apply_overrides(GeneratorConfig(), args.settings)
    print(f"kappa_input={config.kappa_input}")
    torch.manual_seed(args.seed)
    train, held = split_episodes(data, config.holdout_fraction, args.seed)
    generator = Generator.for_dataset(data, config)
    trainer = GeneratorTrainer(generator, config)
    sampler = TransitionSampler(train, torch.device("cpu"), args.seed)
    holdout = HoldoutSet(held, config, torch.device("cpu"), args.seed + 2)
    rng = torch.Generator().manual_seed(args.seed + 1)

    kls, recons, named = [], [], 0
    for step in range(1, args.steps + 1):
        batch = sampler.sample(config.batch_size)
        with torch.no_grad():
            mean, log_std = generator.cvae.encode(batch.obs, batch.act, batch.kappa)
            per_sample = gaussian_kl(mean, log_std).mean(1)
        metrics = trainer.update(batch, rng)
        kls.append(float(metrics["kl_loss"]))
        recons.append(float(metrics["recon_loss"]))
        if kls[-1] > SPIKE and named < 30:
            named += 1
            worst = int(per_sample.argmax())
            print(f"step {step}: batch KL {kls[-1]:.3g}; its largest sample KL "
                  f"{float(per_sample[worst]):.3g} ({float(per_sample[worst] / per_sample.sum()):.0%}"
                  f" of the batch's), kappa {float(batch.kappa[worst]):.3g}, |mean| max "
                  f"{float(mean[worst].abs().max()):.3g}, log-std max "
                  f"{float(log_std[worst].max()):.3g}")
        if step % INTERVAL == 0:
            held_out = holdout.evaluate(generator)
            window = kls[-INTERVAL:]
            print(f"step {step}: train KL mean {np.mean(window):.3g} median "
                  f"{np.median(window):.3g} (batches > {SPIKE:g}: "
                  f"{sum(k > SPIKE for k in window)}); held-out KL "
                  f"{held_out['holdout_kl_loss']:.3g}; recon train "
                  f"{np.mean(recons[-INTERVAL:]):.4g} held-out "
                  f"{held_out['holdout_recon_loss']:.4g}; acc "
                  f"{held_out['holdout_classifier_acc']:.3f}", flush=True)


if __name__ == "__main__":
    main()
