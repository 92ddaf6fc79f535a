"""The prepared device benchmark runs end to end: its dry mode, on this CPU, writes every report
with the rows it promises (a GPU machine runs the same script without --dry)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


REPORTS = ("compile-graphs.txt", "stacked-loop.txt", "compile-default.txt", "algorithms.txt",
           "ccac-recipe.txt", "stacked.txt", "rollout-fisor.txt", "rollout.txt")


@pytest.mark.slow
def test_device_benchmark_dry_mode_writes_every_report(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable,
           "DATA": str(tmp_path / "absent.parquet")}  # so it collects its own small dataset
    result = subprocess.run(["bash", str(REPO / "benchmarks" / "device.sh"), "--dry"],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    reports = {name: (tmp_path / name).read_text() for name in ("env.txt", *REPORTS)}
    assert reports["env.txt"].startswith("device: ")
    rows = [line.split()[0] for line in reports["algorithms.txt"].splitlines()[3:]]
    assert rows == ["bc_safe", "ccac", "coptidice"], reports["algorithms.txt"]
    assert "recipe" in reports["ccac-recipe.txt"] and "pretrain" in reports["ccac-recipe.txt"]
    assert "steps/s" in reports["rollout.txt"]
    assert "fisor on cpu" in reports["rollout-fisor.txt"]
    assert "whole loop:" in reports["stacked-loop.txt"]
    ks = [line.split()[line.split().index("bc_safe") + 1]
          for line in reports["stacked.txt"].splitlines() if " bc_safe " in line]
    assert ks == ["1", "2"], reports["stacked.txt"]
    assert "compiled reduce-overhead" in reports["compile-graphs.txt"]
    assert "compiled default" in reports["compile-default.txt"]
    # Each report says which command wrote it, and none failed.
    assert all(text.startswith("$ ") for name, text in reports.items() if name != "env.txt")
    assert "FAILED" not in (tmp_path / "summary.txt").read_text()


def test_a_failing_device_benchmark_fails_alone(tmp_path, make_dataset):
    """A Python that fails the two benchmarks of stacked_speed.py and algorithm_speed.py and
    stands in for the rest: every report is still written, the failures' reports say why, the
    summary lists them, and the script exits non-zero only at its end."""
    from ccac.data import dataset

    data = tmp_path / "data.parquet"
    dataset.save(make_dataset([[0.0] * 5, [1.0] * 5]), data)
    shim = tmp_path / "python"
    shim.write_text(f"""#!/usr/bin/env bash
case "${{1:-}}" in
  benchmarks/stacked_speed.py|benchmarks/algorithm_speed.py) echo "broken on purpose" >&2; exit 3;;
  benchmarks/*) echo "ran $1"; exit 0;;
  *) exec {sys.executable} "$@";;
esac
""")
    shim.chmod(0o755)
    env = {**os.environ, "OUT": str(tmp_path / "out"), "PYTHON": str(shim), "DATA": str(data)}
    result = subprocess.run(["bash", str(REPO / "benchmarks" / "device.sh"), "--dry"],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    out = tmp_path / "out"
    failing = {"compile-graphs.txt", "compile-default.txt", "algorithms.txt", "stacked.txt"}
    for name in REPORTS:
        text = (out / name).read_text()
        assert text.startswith("$ "), name
        if name in failing:
            assert "broken on purpose" in text and text.endswith("FAILED: exit 3\n"), name
        else:
            assert "ran benchmarks/" in text and "FAILED" not in text, name
    summary = (out / "summary.txt").read_text()
    assert sorted(line for line in summary.splitlines() if line.startswith("FAILED")) == sorted(
        f"FAILED: {name} (exit 3)" for name in failing)


def _compare_osrl():
    """benchmarks/peer/compare_osrl.py as a module (it imports OSRL only inside its drivers)."""
    import importlib.util
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "peer" / "compare_osrl.py"
    spec = importlib.util.spec_from_file_location("compare_osrl", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_parity_rule_against_hand_computed_cases():
    """The OSRL parity rule: |difference of the seed means| within 2 sqrt(s_a^2/n_a +
    s_b^2/n_b), or within the floor (1 cost unit, 0.05 reward); each setting of ours apart,
    an algorithm without OSRL rows skipped."""
    import pandas as pd
    rows = [("osrl", "bcq_lag", "", 4.0, 1.04), ("osrl", "bcq_lag", "", 8.0, 1.04),
            ("ours", "bcq_lag", "", 0.0, 1.0), ("ours", "bcq_lag", "", 2.0, 1.0),
            ("ours", "bcq_lag", "phi=0.1", 5.0, 1.0), ("ours", "bcq_lag", "phi=0.1", 7.0, 1.0),
            ("ours", "cpq", "", 3.0, 1.0), ("ours", "cpq", "", 3.0, 1.0)]
    table = pd.DataFrame(rows, columns=["code", "algo", "settings", "cost_return",
                                        "reward_norm"])
    judged = _compare_osrl().verdicts(table).set_index(["settings", "metric"])
    assert set(judged["algo"]) == {"bcq_lag"}
    # Default: means 1 vs 6, variances 2 and 8 -> 2 sqrt(2/2 + 8/2) = 2 sqrt(5) < 5.
    cost = judged.loc[("", "cost_return")]
    assert cost["difference"] == pytest.approx(5.0)
    assert cost["two_se"] == pytest.approx(2 * 5 ** 0.5)
    assert not cost["agrees"]
    # Rewards 0.04 apart with no spread: only the 0.05 floor makes them agree.
    reward = judged.loc[("", "reward_norm")]
    assert reward["two_se"] == pytest.approx(0.0) and reward["agrees"]
    # The variant: means 6 vs 6.
    assert judged.loc[("phi=0.1", "cost_return")]["difference"] == pytest.approx(0.0)
    assert judged.loc[("phi=0.1", "cost_return")]["agrees"]
    assert judged.loc[("phi=0.1", "cost_return")]["seeds"] == "2/2"


def test_osrl_step_recorder_windows_match_our_log_intervals():
    """OSRL's per-update statistics, averaged over windows of K updates stamped with the
    window's last step as our train_log.csv stamps its log intervals (a short last window
    included), and the PID controller's input recorded beside them."""
    import torch
    recorder = _compare_osrl().StepRecorder()

    class Controller:
        def control(self, qc):
            return qc.max()

    controller = Controller()
    recorder.watch(controller)
    for step in range(1, 6):
        recorder.store(**{"loss/lagrangian": float(step)})
        assert controller.control(torch.tensor([0.0, 2.0 * step])) == 2.0 * step
        recorder.store(**{"loss/actor_loss": -float(step)})
        recorder.end_step()
    windows = recorder.windows(2)
    assert windows["step"].tolist() == [2, 4, 5]
    assert windows["loss/lagrangian"].tolist() == [1.5, 3.5, 5.0]
    assert windows["loss/actor_loss"].tolist() == [-1.5, -3.5, -5.0]
    assert windows["qc_pi"].tolist() == [1.5, 3.5, 5.0]  # the mean of (0, 2 step)


def test_trace_summary_sign_test_and_run_summaries_by_hand():
    """The paired sign test (two-sided, exact, ties dropped) and a run's summaries: the
    multiplier's mean over the trace, the Q values over the last ``tail`` updates; OSRL's Q_r
    is its cost penalty minus its actor loss."""
    import importlib.util

    import pandas as pd
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "peer" / "trace_summary.py"
    spec = importlib.util.spec_from_file_location("trace_summary", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    # 9 of 10 one way: 2 (1 + 10) / 2^10; 8 of 8: 2 / 2^8; a tie is dropped; 5 of 10: p 1.
    assert module.sign_test([1] * 9 + [-1]) == (9, 10, pytest.approx(22 / 1024))
    assert module.sign_test([-2] * 8 + [0]) == (0, 8, pytest.approx(2 / 256))
    assert module.sign_test([1, -1] * 5)[2] == 1.0
    osrl = pd.DataFrame({"step": [20, 40, 60], "loss/lagrangian": [0.0, 0.3, 0.6],
                         "qc_pi": [1.0, 2.0, 4.0], "loss/qc_penalty": [0.0, 0.1, 0.2],
                         "loss/actor_loss": [-1.0, -1.9, -2.8]})
    summary = module.summarise(module.in_our_names(osrl, "osrl"), tail=40)
    assert summary["lagrangian_mean"] == pytest.approx(0.3)
    assert summary["q_cost_tail"] == pytest.approx(3.0)       # steps 40 and 60
    assert summary["q_reward_tail"] == pytest.approx(2.5)     # (2.0 + 3.0) / 2
    assert module.run_stem("ours", "bcq_lag", 3, "phi=0.1 batch_seed_offset=7") == \
        "ours-bcq_lag-seed3-phi0.1-batch_seed_offset7"
