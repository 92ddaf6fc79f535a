"""What `ccac collect` costs per million environment steps, task by task.

For each task, two collections of different lengths (``--short`` and ``--long`` steps, one
thread, as the workflow runs them); the difference between the two, per step, is the cost of
collecting (simulation plus the learner's updates) without the start-up (imports, building the
environments), which the short run also pays. Reported per million steps: CPU minutes of the
collection process and, on an idle machine, wall minutes. CPU time is the figure to read on a
machine other jobs share: their load inflates wall time but barely CPU time.

Usage: python benchmarks/collect_speed.py [--tasks BallRun,CarCircle] [--short 4000]
       [--long 24000] [--out table.csv]        (~10 minutes of one core for every task)

Measured (2-core AMD EPYC, torch 2.13.0 CPU, one thread, the other core busy with a
training job; CPU minutes per million steps): see docs/reference/tasks.md, "Collection cost".
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ccac.tasks import TASKS


def run_collection(task: str, steps: int, workdir: Path) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of one `ccac collect` of ``steps`` steps."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ccac", "collect", "--task", task, "--steps",
                    str(steps), "--seed", "0", "--out", str(workdir / f"{task}-{steps}.parquet"),
                    "--quiet"], check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--short", type=int, default=4000)
    parser.add_argument("--long", type=int, default=24000)
    parser.add_argument("--out", default=None, help="also write the table as CSV")
    args = parser.parse_args()
    if not 0 < args.short < args.long:
        print("error: need 0 < --short < --long", file=sys.stderr)
        return 2
    rows = []
    print(f"{'task':<20} {'CPU min/1M':>10} {'wall min/1M':>11} {'ms/step':>8} "
          f"{'start-up s':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks.split(","):
            cpu_short, wall_short = run_collection(task, args.short, Path(tmp))
            cpu_long, wall_long = run_collection(task, args.long, Path(tmp))
            per_step = (cpu_long - cpu_short) / (args.long - args.short)
            wall_per_step = (wall_long - wall_short) / (args.long - args.short)
            startup = cpu_short - per_step * args.short
            rows.append({"task": task, "cpu_minutes_per_million": per_step * 1e6 / 60,
                         "wall_minutes_per_million": wall_per_step * 1e6 / 60,
                         "cpu_ms_per_step": per_step * 1000, "startup_cpu_s": startup})
            print(f"{task:<20} {per_step * 1e6 / 60:>10.1f} {wall_per_step * 1e6 / 60:>11.1f} "
                  f"{per_step * 1000:>8.3f} {startup:>10.1f}", flush=True)
    if args.out:
        import pandas as pd

        pd.DataFrame(rows).to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
