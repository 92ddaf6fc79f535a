"""What the workflow tests share: paths, running Snakemake in a working directory, reading a dry
run's jobs and commands, and writing grid files."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import yaml


REPO = Path(__file__).resolve().parents[1]
SNAKEFILE = REPO / "Snakefile"
DEFAULT_CONFIG = REPO / "config" / "config.yaml"
SMOKE_CONFIG = REPO / "config" / "smoke.yaml"
SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"

# Add-ons: files that add entries to the grid given before them, not grids of their own.
ADDONS = ["config/experiments/corrected_baselines.yaml", "docs/examples/ablation.yaml",
          "config/experiments/gpu.yaml"]


def snakemake(*args, cwd=REPO, dsrl_dir=None, timeout=300):
    env = dict(os.environ)
    env["DSRL_DATASET_DIR"] = str(dsrl_dir) if dsrl_dir is not None else str(cwd / "no-dsrl")
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return subprocess.run([sys.executable, "-m", "snakemake", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def dry_run(workdir, configfile, *extra, dsrl_dir=None):
    return snakemake("--snakefile", str(SNAKEFILE), "--directory", str(workdir), "-n", "-p",
                     "all", "--configfile", str(configfile), *extra, cwd=workdir,
                     dsrl_dir=dsrl_dir)


def job_counts(output: str) -> dict[str, int]:
    """The dry run's "Job stats" table as {rule: count}."""
    lines = output[output.index("Job stats:"):].splitlines()[3:]
    counts = {}
    for line in lines:
        match = re.fullmatch(r"(\w+)\s+(\d+)", line.strip())
        if match is None:
            break
        counts[match.group(1)] = int(match.group(2))
    return counts


def write_config(path: Path, base: Path = SMOKE_CONFIG, **changes) -> Path:
    """``base`` with the dotted keys of ``changes`` replaced; on BallRun alone unless
    ``tasks`` is given."""
    config = yaml.safe_load(base.read_text())
    config["tasks"] = ["BallRun"]
    for dotted, value in changes.items():
        node = config
        *parents, last = dotted.split(".")
        for key in parents:
            node = node[key]
        node[last] = value
    path.write_text(yaml.safe_dump(config))
    return path


def as_from_the_repository(workdir: Path) -> None:
    """Lay the default grid where a run from a checkout finds it, config/config.yaml of the
    working directory, so a dry run there would see it if the workflow merged it in."""
    (workdir / "config").mkdir(exist_ok=True)
    (workdir / "config" / "config.yaml").write_text(DEFAULT_CONFIG.read_text())


def train_commands(output: str) -> dict[tuple, dict]:
    """Every `ccac train` command of a dry run, keyed by (task, method, filter, fraction, seed):
    its --algo, --steps and --set options."""
    commands = {}
    for line in output.splitlines():
        if "ccac train --algo " not in line:
            continue
        run = re.search(r"--out results/runs/(\w+)/(\w+)/(\w+)-p([0-9.]+)/seed(\d+)", line)
        assert run, line
        task, method, data, fraction, seed = run.groups()
        commands[(task, method, data, float(fraction), int(seed))] = {
            "algo": re.search(r"--algo (\w+)", line).group(1),
            "steps": int(re.search(r"--steps (\d+)", line).group(1)),
            "sets": sorted(option.strip("'") for option in re.findall(r"--set (\S+)", line)),
        }
    return commands


def assert_lists_exactly_its_runs(output: str, config: dict) -> None:
    """The dry run trains the grid file's runs and nothing else, each with its own algorithm,
    steps and settings: nothing of another grid (the default) is merged in."""
    expected = {}
    for name, entry in config["methods"].items():
        for task in config["tasks"]:
            if task not in entry.get("tasks", config["tasks"]):
                continue
            for data in config["filters"]:
                if data not in entry.get("filters", config["filters"]):
                    continue
                for fraction in config["fractions"]:
                    if fraction not in entry.get("fractions", config["fractions"]):
                        continue
                    for seed in config["seeds"]:
                        expected[(task, name, data, float(fraction), seed)] = {
                            "algo": entry["algo"], "steps": entry["steps"],
                            "sets": sorted(f"{key}={value}" for key, value
                                           in (entry.get("overrides") or {}).items()),
                        }
    listed = train_commands(output)
    assert set(listed) == set(expected), sorted(set(listed) ^ set(expected))[:10]
    for run, command in listed.items():
        assert command == expected[run], (run, command, expected[run])
