"""What a grid asks of a machine: jobs, steps, memory, CPU-hours and GPU-hours per method.

Expands a grid file with the workflow's own expansion (``ccac.grid.Grid``: tasks x a method's
tasks, filters, fractions and seeds; one generator per CCAC dataset and seed; one collection
per task and run) and prices each job as the workflow sizes it, from the measured costs in
workflow/costs.yaml:

- CPU-hours: steps x the one-thread ms per update plus the periodic evaluations (training),
  per generator step, per environment step (collection), and each rollout's act calls and
  environment steps;
- GPU-hours: no GPU has been measured, so these are estimates: an update of these small
  networks is bound by kernel launches, ops x ``gpu_launch_us``, or by its matrix products at
  ``gpu_tflops``, whichever is longer; environments step on the CPU either way, and a
  diffusion planner's rollout is left unpriced on a GPU (its act calls were not counted);
- memory: what profiles/slurm/config.yaml requests per job of the rule.

Usage: python benchmarks/grid_cost.py [config/paper.yaml] [--runs-per-job K]
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import yaml

from ccac.algos.registry import STACKED
from ccac.grid import Grid

ROOT = Path(__file__).resolve().parents[1]


def load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def price(config: dict, costs: dict, profile: dict, runs_per_job: int | None = None
          ) -> list[dict]:
    """One row per method (plus the generators and the collection): jobs, steps per job,
    memory requested per job, CPU-hours and estimated GPU-hours of training and of rollouts.
    ``runs_per_job`` (default the grid's `train.runs_per_job`) runs of a method with a stacked
    form share one batched update on a GPU, so each takes a K-th of its launches."""
    grid = Grid(config, costs)
    if runs_per_job is None:
        runs_per_job = int((config.get("train") or {}).get("runs_per_job") or 1)
    memory = {rule: spec.get("mem_mb") for rule, spec in profile["set-resources"].items()}
    rows: dict[str, dict] = defaultdict(lambda: defaultdict(float))
    generators = set()
    for run in grid.runs():
        entry = grid.entry(run.method)
        row = rows[run.method]
        own = entry.get("costs") or {}  # an entry's own measured costs, where resized
        row.update(method=run.method, algo=entry["algo"], steps=int(entry["steps"]),
                   mem_mb=memory.get("train"),
                   resized=grid.resized(run.method) and "update_ms" not in own)
        row["jobs"] = int(row["jobs"]) + 1
        row["train_cpu_h"] += grid.train_ms(run.method, run.task, on_gpu=False) / 3.6e6
        k = runs_per_job if entry["algo"] in STACKED else 1
        row["train_gpu_h"] += grid.train_ms(run.method, run.task, k, on_gpu=True) / k / 3.6e6
        row["rollout_cpu_h"] += grid.rollout_job_ms(run.method, run.task) / 3.6e6
        if grid.uses_generator(run.method):
            generators.add((run.task, run.filter, run.fraction, run.seed))
    table = [dict(row) for row in rows.values()]
    if generators:
        table.append({"method": "(generators)", "algo": "ccac",
                      "steps": int(config["generator"]["steps"]), "jobs": len(generators),
                      "mem_mb": memory.get("train_generator"),
                      "train_cpu_h": len(generators) * grid.generator_ms(on_gpu=False) / 3.6e6,
                      "train_gpu_h": len(generators) * grid.generator_ms(runs_per_job, True)
                      / runs_per_job / 3.6e6,
                      "rollout_cpu_h": 0.0})
    n_runs = int(config["data"]["collect"].get("runs", 1))
    table.append({"method": "(collection)", "algo": "-", "steps": None,
                  "jobs": n_runs * len(grid.tasks), "mem_mb": memory.get("dataset_collect_run"),
                  "train_cpu_h": sum(n_runs * grid.collect_ms(task) for task in grid.tasks)
                  / 3.6e6,
                  "train_gpu_h": None, "rollout_cpu_h": 0.0})
    for row in table:
        row["rollout_gpu_h"] = None if row["algo"] in ("fisor", "trebi", "-") else (
            # On a GPU the act calls shrink, the environments' steps do not.
            row["rollout_cpu_h"])
    return table


def markdown(table: list[dict]) -> str:
    def hours(value):
        return "-" if value is None else (f"{value:,.0f}" if value >= 10 else f"{value:.1f}")

    kinds = {"(generators)": 0, "(collection)": 0}
    for row in table:
        if row["method"] in kinds:
            kinds[row["method"]] += row["jobs"]
    runs = sum(row["jobs"] for row in table if row["method"] not in kinds)
    lines = [f"{runs:,} training runs, {kinds['(generators)']:,} generators and "
             f"{kinds['(collection)']:,} collections (the `all` row's "
             f"{sum(row['jobs'] for row in table):,} jobs), and a rollout of each training run:",
             "",
             "| method | algorithm | runs | steps per run | memory requested | training CPU-h "
             "| training GPU-h (est.) | rollouts CPU-h |",
             "|---|---|---|---|---|---|---|---|"]
    for row in table:
        steps = "-" if row["steps"] is None else f"{row['steps']:,}"
        mem = "-" if row["mem_mb"] is None else f"{row['mem_mb'] / 1000:g} GB"
        name = row["method"] + (" (priced at the default sizes)" if row.get("resized") else "")
        lines.append(f"| {name} | {row['algo']} | {row['jobs']:,} | {steps} | {mem} | "
                     f"{hours(row['train_cpu_h'])} | {hours(row['train_gpu_h'])} | "
                     f"{hours(row['rollout_cpu_h'])} |")
    total_cpu = sum(row["train_cpu_h"] + row["rollout_cpu_h"] for row in table)
    total_gpu = sum(row["train_gpu_h"] or 0.0 for row in table)
    lines.append(f"| all | | {sum(row['jobs'] for row in table):,} | | | "
                 f"{hours(sum(row['train_cpu_h'] for row in table))} | {hours(total_gpu)} | "
                 f"{hours(sum(row['rollout_cpu_h'] for row in table))} |")
    lines.append("")
    lines.append(f"CPU-hours in all: {total_cpu:,.0f} (one thread each); GPU-hours, estimated, "
                 f"{total_gpu:,.0f} for the training (rollouts stay on the CPU's environments).")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", nargs="?", default=str(ROOT / "config" / "paper.yaml"))
    parser.add_argument("--costs", default=str(ROOT / "workflow" / "costs.yaml"))
    parser.add_argument("--profile", default=str(ROOT / "profiles" / "slurm" / "config.yaml"))
    parser.add_argument("--runs-per-job", type=int, default=None, metavar="K",
                        help="runs stacked per GPU job (default: the grid's train.runs_per_job)")
    args = parser.parse_args()
    print(markdown(price(load(Path(args.grid)), load(Path(args.costs)),
                         load(Path(args.profile)), args.runs_per_job)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
