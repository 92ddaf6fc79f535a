"""Steps per second per run when K runs of one algorithm share a process: stacked (the
algorithm's ``Stacked`` form: one batched update for all K, ``ccac.train.train_stacked``)
against apart (the same K runs' updates one after another in the process).

For each algorithm with a stacked form (named variants aside), at its default sizes (BallRun:
obs 7, act 2) on synthetic batches, K = 1, 2, 4, 8: wall ms per step of all K runs (median of
--repeats blocks of --steps steps), the steps per second each run gets (1000 / that), and
stacked's speed-up over apart. Interleaved, stacked and apart block by block, so a busy machine slows both alike.
With CUDA the same on the GPU, naming the card.

Usage: python benchmarks/stacked_speed.py [--ks 1,2,4,8] [--threads 1] [--steps 50]
       [--repeats 5] [--algos bc_safe,...] [--set hidden_dim=64 ...]
       [--compile default,reduce-overhead] [--no-cpu] [--no-cuda]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from ccac.algos.base import get_algorithm
from ccac.algos.ccac.generator import Generator
from ccac.algos.registry import ALGORITHMS, VARIANT_OF
from ccac.config import apply_overrides
from ccac.data.dataset import Dataset
from ccac.data.sampling import random_batch, stack_batches

OBS_DIM, ACT_DIM, HORIZON = 7, 2, 100  # BallRun
# What prepare_data needs of a dataset (its task, its episodes' cost returns), cost-free.
ONE_EPISODE = Dataset.from_transitions(
    observations=np.zeros((HORIZON, OBS_DIM)), next_observations=np.zeros((HORIZON, OBS_DIM)),
    actions=np.zeros((HORIZON, ACT_DIM)), rewards=np.zeros(HORIZON), costs=np.zeros(HORIZON),
    terminals=np.zeros(HORIZON, dtype=bool), timeouts=np.arange(HORIZON) == HORIZON - 1,
    metadata={"task": "BallRun", "obs_dim": OBS_DIM, "act_dim": ACT_DIM})


def timed(step, steps: int, sync) -> float:
    started = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    return (time.perf_counter() - started) / steps * 1e3


def measure(name: str, k: int, device: torch.device, steps: int, repeats: int,
            settings: list[str], compile_modes: list[str] = ()):
    cls = get_algorithm(name)
    config = apply_overrides(cls.Config(), settings)
    agents = []
    for seed in range(k):
        torch.manual_seed(seed)
        agent = cls(config, OBS_DIM, ACT_DIM, budget=5.0, device=device)
        if hasattr(agent, "attach_generator"):  # CCAC's, fine-tuned in the reference recipe
            agent.attach_generator(Generator.for_dataset(ONE_EPISODE), ONE_EPISODE)
        agent.prepare_data(ONE_EPISODE)  # a fixed-threshold baseline's threshold
        agents.append(agent)
    g = torch.Generator().manual_seed(0)
    batches = [random_batch(config.batch_size, OBS_DIM, ACT_DIM, g) for _ in range(k)]
    batches = [batch.to(device) for batch in batches]
    stacked_batch = stack_batches(batches)
    stacked = cls.Stacked(agents, [torch.Generator(device).manual_seed(seed)
                                   for seed in range(k)])
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def apart():
        for agent, batch in zip(agents, batches):
            agent.update(batch)

    def together():
        stacked.update(stacked_batch)

    steppers = {"apart": apart, "stacked": together}
    compile_s = {}
    for mode in compile_modes:
        # torch.compile of the stacked update (mode "reduce-overhead" adds CUDA graphs on a
        # GPU); its first call compiles, timed apart.
        compiled = torch.compile(stacked.update, mode=mode)
        started = time.perf_counter()
        compiled(stacked_batch)
        sync()
        compile_s[mode] = time.perf_counter() - started
        steppers[f"compiled {mode}"] = lambda compiled=compiled: compiled(stacked_batch)
    for _ in range(5):  # warm-up: allocator, Adam state
        for step in steppers.values():
            step()
    sync()
    walls = {key: [] for key in steppers}
    for _ in range(repeats):
        for key, step in steppers.items():
            walls[key].append(timed(step, steps, sync))
    return {key: statistics.median(values) for key, values in walls.items()}, compile_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ks", default="1,2,4,8", help="runs per process")
    parser.add_argument("--threads", default="1", help="CPU thread counts")
    parser.add_argument("--steps", type=int, default=50, help="steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks (median)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of the algorithms measured (e.g. smaller networks)")
    parser.add_argument("--algos", default=None,
                        help="comma-separated algorithms (default: every stacked form)")
    parser.add_argument("--no-cuda", action="store_true")
    parser.add_argument("--compile", default="", metavar="MODE,...",
                        help="also time torch.compile of the stacked update in these modes "
                        "(default, reduce-overhead: CUDA graphs on a GPU)")
    parser.add_argument("--no-cpu", action="store_true",
                        help="the GPU alone (K = 64 apart on a CPU takes minutes a block)")
    args = parser.parse_args()
    # A named variant computes what its algorithm does, at the same cost: not timed again.
    names = [n for n in ALGORITHMS
             if get_algorithm(n).Stacked is not None and n not in VARIANT_OF]
    if args.algos:
        unknown = set(args.algos.split(",")) - set(names)
        if unknown:
            parser.error(f"no stacked form: {', '.join(sorted(unknown))}; stacked forms: "
                         + ", ".join(names))
        names = args.algos.split(",")
    devices = [] if args.no_cpu else [(torch.device("cpu"), f"CPU, {t} thread(s)", int(t))
                                      for t in args.threads.split(",")]
    if torch.cuda.is_available() and not args.no_cuda:
        devices.append((torch.device("cuda"), torch.cuda.get_device_name(0)[:23], None))
    modes = [mode for mode in args.compile.split(",") if mode]
    print(f"stacked forms: {', '.join(names)}; torch {torch.__version__}; settings "
          f"{' '.join(args.set) or 'the defaults'}")
    print(f"{'device':<24}{'algorithm':<10}{'K':>3}{'apart ms':>10}{'stacked ms':>12}"
          f"{'steps/s/run apart':>19}{'stacked':>9}{'speed-up':>10}")
    for device, label, threads in devices:
        if threads:
            torch.set_num_threads(threads)
        for name in names:
            for k in (int(k) for k in args.ks.split(",")):
                ms, compile_s = measure(name, k, device, args.steps, args.repeats, args.set,
                                        modes)
                print(f"{label:<24}{name:<10}{k:>3}{ms['apart']:>10.2f}{ms['stacked']:>12.2f}"
                      f"{1e3 / ms['apart']:>19.1f}{1e3 / ms['stacked']:>9.1f}"
                      f"{ms['apart'] / ms['stacked']:>9.2f}x", flush=True)
                for mode, seconds in compile_s.items():
                    compiled = ms[f"compiled {mode}"]
                    print(f"{'':<24}{'  compiled ' + mode:<40}{compiled:>9.2f} ms, "
                          f"{ms['stacked'] / compiled:.2f}x eager stacked (compiling "
                          f"{seconds:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
