"""Milliseconds per CCAC step at the reference sizes: the policy update, the reference recipe's
two phases, and the batched critic ensembles against a loop.

Reference sizes: BallRun (obs 7, act 2), batch 512, 4 + 4 critics of 256 x 256, actor 256 x 256,
multipliers 512 x 512, and a generator of the reference sizes (CVAE 512 x 512 with a 64-d latent,
classifier 512 x 512; a freshly initialised one unless --generator names a trained G.pt). An
untrained classifier flags an arbitrary share of pairs, and on a CPU the flagged pairs are the
extra rows of the cost critic, so the fresh generator's classifier is still evaluated but its
verdict replaced by a random one with --flag-share (default 0.5).

The first table is the policy update alone (generator frozen), in three implementations:

    chosen   ccac.algos.ccac.method.CCAC as it trains
    naive    the same update with each critic ensemble evaluated one member at a time
             (ccac.nets.LoopEnsembleCritic): the ratio is what batching the ensemble buys
    plain    naive, and also no gathering of flagged OOD rows, no once-per-budget multiplier
             evaluation and torch's default (unfused) Adam: the straightforward implementation

The second is the reference recipe (docs/reference/ccac.md: the generator pre-trained for M steps, then
fine-tuned one step per policy step for N steps):

    pretrain   one generator pre-training step (ccac.algos.ccac.generator.GeneratorTrainer.update)
    recipe     one policy-phase step: the policy update plus the generator's fine-tuning step
               (CCAC with its default generator_mode=finetune)

with the hours of M = N = 200000 steps at that speed, and the floor set by the matmuls alone:
the step's FLOPs at the GEMM rate of the device (a 512 x 512 x 512 matmul, the shape of the
generator's hidden layers). A comparison with the authors' code holds only when both are timed
in the same run on the same idle machine (docs/findings/recipe-speed.md did that), so none is
printed here.

For each, with 1 and 2 CPU threads: wall ms per step (median of --repeats blocks of --steps
steps), CPU ms per step (process time, all threads together; with 1 thread on a busy
machine it is the steadier figure), the matmul FLOPs of one step (forward and backward,
counted by torch.utils.flop_counter.FlopCounterMode) and the GFLOP/s achieved (FLOPs / wall
time). On a machine with CUDA the same is timed on the GPU, naming the card.

On a GPU, --tf32 adds a row per table with TF32 matmuls on (the reference and every run here
compute in FP32), and --no-cpu leaves the CPU out.

Usage: python benchmarks/update_speed.py [--steps 20] [--repeats 5] [--threads 1,2]
       [--ood-source cvae] [--generator G.pt] [--batch 512] [--no-cpu] [--tf32]
       (~3 min on 2 cores)
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from contextlib import contextmanager

import torch
from torch.utils.flop_counter import FlopCounterMode

from ccac.algos.ccac.config import CCACConfig
from ccac.algos.ccac.method import CCAC
from ccac.data.sampling import Batch, random_batch
from ccac.algos.ccac.generator import Generator, GeneratorTrainer
from ccac.algos.ccac.generator_file import load_generator
from ccac.nets import LoopEnsembleCritic

OBS_DIM, ACT_DIM = 7, 2  # BallRun


class FixedShareGenerator(Generator):
    """The reference-size generator, flagging a fixed share of its pairs at random."""

    share = 0.5

    def is_ood(self, s, a, kappa_bar):
        self.ood_probability(s, a, kappa_bar)  # its cost stays in the update
        return torch.rand(s.shape[0], device=s.device) < self.share


class NaiveCCAC(CCAC):
    """CCAC with member-by-member critics; everything else identical."""

    critic_class = LoopEnsembleCritic


class PlainCCAC(NaiveCCAC):
    """Also without the other implementation choices of ccac.algos.ccac.method: every OOD candidate and
    every batch row through critic and multipliers (the GPU path), and torch's default Adam."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.gather_ood = self.dedupe_kappa = False
        for name, optimizer in self.optimizers.items():
            group = optimizer.param_groups[0]
            self.optimizers[name] = torch.optim.Adam(group["params"], lr=group["lr"])


def synthetic_batches(count: int, batch_size: int, device: torch.device, seed: int = 0
                      ) -> list[Batch]:
    """Batches shaped like BallRun's: integer cost-to-go labels 0..60, 0/1 costs."""
    g = torch.Generator().manual_seed(seed)
    batches = []
    for _ in range(count):
        batch = random_batch(batch_size, OBS_DIM, ACT_DIM, g, kappa_high=61, cost_rate=0.1,
                             done_rate=0.005)
        batches.append(batch.to(device))
    return batches


def build(cls, config: CCACConfig, device: torch.device, generator_path: str | None,
          share: float = 0.5):
    torch.manual_seed(0)
    algo = cls(config, OBS_DIM, ACT_DIM, budget=5.0, device=device)
    if config.uses_generator:
        algo.attach_generator(make_generator(device, generator_path, share))
    return algo


def make_generator(device: torch.device, generator_path: str | None, share: float = 0.5
                   ) -> Generator:
    if generator_path:
        # Trainable: the recipe fine-tunes it; a frozen policy update freezes it on attach.
        return load_generator(generator_path, device, trainable=True)
    torch.manual_seed(1)
    generator = FixedShareGenerator(OBS_DIM, ACT_DIM, -3 * torch.ones(OBS_DIM),
                                    3 * torch.ones(OBS_DIM)).to(device)
    generator.share = share
    return generator


class PretrainStep:
    """One generator pre-training step, as ``ccac train-generator`` takes it."""

    def __init__(self, device: torch.device, generator_path: str | None):
        self.trainer = GeneratorTrainer(make_generator(device, generator_path))
        self.rng = torch.Generator(device=device).manual_seed(0)

    def update(self, batch: Batch) -> None:
        self.trainer.update(batch, self.rng)


def count_flops(algo, batch: Batch) -> int:
    with FlopCounterMode(display=False) as counter:
        algo.update(batch)
    return counter.get_total_flops()


def time_updates(algo, batches: list[Batch], steps: int, repeats: int, device: torch.device
                 ) -> tuple[float, float]:
    """(median wall ms, median CPU ms) per update over ``repeats`` blocks of ``steps``."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for i in range(5):  # warm-up: allocator, Adam state, kernel selection
        algo.update(batches[i % len(batches)])
    sync()
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        for i in range(steps):
            algo.update(batches[i % len(batches)])
        sync()
        walls.append((time.perf_counter() - wall) / steps * 1e3)
        cpus.append((time.process_time() - cpu) / steps * 1e3)
    return statistics.median(walls), statistics.median(cpus)


def gemm_rate(device: torch.device, size: int = 512, repeats: int = 50) -> float:
    """GFLOP/s of a size^3 float32 matmul: what the hardware gives the largest layers."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    for _ in range(5):
        a @ b
    sync()
    started = time.perf_counter()
    for _ in range(repeats):
        a @ b
    sync()
    return 2 * size ** 3 * repeats / (time.perf_counter() - started) / 1e9


def row(label: str, name: str, wall: float, cpu_ms: float, flops: int, device) -> None:
    cpu_text = f"{cpu_ms:>9.1f}" if device.type == "cpu" else f"{'':>9}"
    print(f"{label:<24}{name:<10}{wall:>9.2f}{cpu_text}{flops / 1e9:>9.2f}"
          f"{flops / wall / 1e6:>9.1f}")


def report(device: torch.device, label: str, variants: dict, config: CCACConfig, args,
           results: dict, steps: int) -> None:
    batches = synthetic_batches(8, args.batch, device)
    for name, cls in variants.items():
        flops = count_flops(build(cls, config, device, args.generator, args.flag_share),
                            batches[0])
        wall, cpu_ms = time_updates(build(cls, config, device, args.generator, args.flag_share),
                                    batches, steps, args.repeats, device)
        results[(label, name)] = wall
        row(label, name, wall, cpu_ms, flops, device)
    chosen = results[(label, "chosen")]
    print(f"{'':<24}" + ", ".join(f"{name} / chosen = {results[(label, name)] / chosen:.2f}"
                                  for name in variants if name != "chosen"))


RECIPE_STEPS = 200_000  # M and N of the reference schedule


def report_recipe(device: torch.device, label: str, args, steps: int) -> None:
    batches = synthetic_batches(8, args.batch, device)
    config = CCACConfig(batch_size=args.batch, ood_source=args.ood_source)
    assert config.generator_mode == "finetune"
    walls, flops = {}, {}
    for name, make in (("pretrain", lambda: PretrainStep(device, args.generator)),
                       ("recipe", lambda: build(CCAC, config, device, args.generator,
                                                args.flag_share))):
        flops[name] = count_flops(make(), batches[0])
        walls[name], cpu_ms = time_updates(make(), batches, steps, args.repeats, device)
        row(label, name, walls[name], cpu_ms, flops[name], device)
    hours = RECIPE_STEPS * (walls["pretrain"] + walls["recipe"]) / 3.6e6
    rate = gemm_rate(device)
    floor = RECIPE_STEPS * (flops["pretrain"] + flops["recipe"]) / rate / 1e9 / 3600
    print(f"{'':<24}200k + 200k steps: {hours:.1f} h; a 512^3 matmul runs at {rate:.0f} "
          f"GFLOP/s, so the FLOPs alone take {floor:.1f} h")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="updates per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks (median reported)")
    parser.add_argument("--threads", default="1,2", help="CPU thread counts to time")
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--ood-source", default="cvae", choices=["cvae", "offline", "both",
                                                                  "none"])
    parser.add_argument("--generator", default=None, help="a trained G.pt (default: fresh one)")
    parser.add_argument("--flag-share", type=float, default=0.5,
                        help="share of generated pairs the fresh generator flags")
    parser.add_argument("--no-cuda", action="store_true", help="skip the GPU even if present")
    parser.add_argument("--no-cpu", action="store_true", help="the GPU alone")
    parser.add_argument("--tf32", action="store_true",
                        help="on a GPU, a row with TF32 matmuls on as well")
    args = parser.parse_args()

    config = CCACConfig(batch_size=args.batch, ood_source=args.ood_source,
                        generator_mode="frozen")
    print(f"CCAC, obs {OBS_DIM} act {ACT_DIM}, batch {args.batch}, "
          f"ood_source={args.ood_source}, flagged share "
          f"{'from the G.pt' if args.generator else args.flag_share}, "
          f"torch {torch.__version__}, {os.cpu_count()} CPUs visible")
    header = f"{'device':<24}{'step':<10}{'wall ms':>9}{'CPU ms':>9}{'GFLOP':>9}{'GFLOP/s':>9}"
    variants = {"chosen": CCAC, "naive": NaiveCCAC, "plain": PlainCCAC}
    devices = [] if args.no_cpu else [(torch.device("cpu"), f"CPU, {t} thread(s)", t,
                                       args.steps, False)
                                      for t in (int(t) for t in args.threads.split(","))]
    if torch.cuda.is_available() and not args.no_cuda:
        gpu = torch.device("cuda")
        name = torch.cuda.get_device_name(gpu)
        devices.append((gpu, name[:23], None, args.steps * 5, False))
        if args.tf32:
            devices.append((gpu, f"{name[:17]}, TF32", None, args.steps * 5, True))
    if not devices:
        parser.error("nothing to time: --no-cpu without a CUDA device")

    print("\nThe policy update (generator frozen)")
    print(header)
    results: dict = {}
    for device, label, threads, steps, tf32 in devices:
        with numerics(threads, tf32):
            report(device, label, variants, config, args, results, steps)
    print("\nThe reference recipe: generator pre-training, then policy steps that fine-tune it")
    print(header)
    for device, label, threads, steps, tf32 in devices:
        with numerics(threads, tf32):
            report_recipe(device, label, args, steps)


@contextmanager
def numerics(threads: int | None, tf32: bool):
    """CPU threads (if given) and TF32 matmuls on a GPU, for one row; restored after it."""
    if threads:
        torch.set_num_threads(threads)
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


if __name__ == "__main__":
    main()
