"""The prepared device benchmark runs end to end: its dry mode, on this CPU, writes every report
with the rows it promises (a GPU machine runs the same script without --dry)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_device_benchmark_dry_mode_writes_every_report(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable,
           "DATA": str(tmp_path / "absent.parquet")}  # so it collects its own small dataset
    result = subprocess.run(["bash", str(REPO / "benchmarks" / "device.sh"), "--dry"],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    reports = {name: (tmp_path / name).read_text() for name in
               ("env.txt", "algorithms.txt", "ccac-recipe.txt", "stacked.txt",
                "stacked-compiled.txt", "rollout.txt")}
    assert reports["env.txt"].startswith("device: ")
    rows = [line.split()[0] for line in reports["algorithms.txt"].splitlines()[3:]]
    assert rows == ["bc_safe", "ccac", "coptidice"], reports["algorithms.txt"]
    assert "recipe" in reports["ccac-recipe.txt"] and "pretrain" in reports["ccac-recipe.txt"]
    assert "steps/s" in reports["rollout.txt"]
    ks = [line.split()[line.split().index("bc_safe") + 1]
          for line in reports["stacked.txt"].splitlines() if " bc_safe " in line]
    assert ks == ["1", "2"], reports["stacked.txt"]
    assert "compiled default" in reports["stacked-compiled.txt"], reports["stacked-compiled.txt"]
    # Each report says which command wrote it.
    assert all(text.startswith("$ ") for name, text in reports.items() if name != "env.txt")
