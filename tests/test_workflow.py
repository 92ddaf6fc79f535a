"""The Snakemake workflow: lint, config validation, the DSRL branch and the real smoke run (the
dry runs of the grids are in test_workflow_dry_runs.py).

Every run happens in a temporary working directory (``--directory``), so nothing lands in the
repository's results/. $DSRL_DATASET_DIR points at an empty directory unless a test fills it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from ccac.data import dataset
from ccac.provenance import read_provenance, source_commit
from ccac.tasks import TASKS

from workflow_support import (ADDONS, REPO, SCHEMA, SMOKE_CONFIG, SNAKEFILE, DEFAULT_CONFIG, dry_run,
                              job_counts, snakemake, write_config)


# ---------------------------------------------------------------------------------------------
# (a) lint


def test_lint_reports_nothing():
    result = snakemake("--lint", cwd=REPO)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "Lints for" not in output, output
    assert "Congratulations" in output, output


# ---------------------------------------------------------------------------------------------
# (c) a bad config fails validation, naming the key


@pytest.mark.parametrize("changes, expected", [
    ({"tasks": ["BallRunn"]}, ["'BallRunn' is not one of", "instance['tasks']"]),
    ({"methods": {"bc_safe": {"algo": "bc_safe", "steps": -5}}},
     ["-5 is less than the minimum of 1", "instance['methods']['bc_safe']['steps']"]),
    ({"filters": ["full", "partiall"]}, ["'partiall' is not one of", "instance['filters']"]),
    ({"fractions": [1.5]}, ["1.5 is greater than the maximum of 1", "instance['fractions']"]),
    ({"seedz": [1]}, ["'seedz' was unexpected"]),
    ({"methods": {"bc_safe": {"algo": "bc_safe", "steps": 10, "stepz": 3}}},
     ["'stepz' was unexpected", "instance['methods']['bc_safe']"]),
    ({"data.collect.steps": {"BallRun": 0}},
     ["0 is less than the minimum of 1", "instance['data']['collect']['steps']['BallRun']"]),
])
def test_bad_config_fails_validation(tmp_path, changes, expected):
    config = write_config(tmp_path / "bad.yaml", **changes)
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "Error validating config file" in output, output
    for text in expected:
        assert text in output, output


@pytest.mark.parametrize("overrides, expected", [
    ({"no_such_setting": 1}, "config: methods.broken.overrides: unknown setting 'no_such_setting'"),
    ({"lr": "nan"}, "config: methods.broken.overrides: setting 'lr': 'nan' is not a finite"),
    ({"batch_size": 0}, "config: methods.broken.overrides: batch_size must be positive"),
])
def test_a_bad_override_fails_before_any_job_runs(tmp_path, overrides, expected):
    """An override its algorithm does not have, or a value it refuses, stops the workflow when
    it loads the config, naming the entry, instead of failing that method's first job."""
    config = write_config(tmp_path / "bad.yaml", methods={
        "bc_safe": {"algo": "bc_safe", "steps": 5, "overrides": {}},
        "broken": {"algo": "bc_safe", "steps": 5, "overrides": overrides}})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert expected in output, output
    assert not (tmp_path / "results").exists()


def test_dsrl_density_mode_reaches_the_filter_and_needs_presets(tmp_path):
    config = write_config(tmp_path / "dsrl.yaml", fractions=[1.0, 0.5], filters=["full"],
                          **{"data.density_mode": "dsrl"})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "--fraction 0.5 --density-mode dsrl" in output
    config = write_config(tmp_path / "no-preset.yaml", fractions=[1.0, 0.25], filters=["full"],
                          **{"data.density_mode": "dsrl"})
    result = dry_run(tmp_path, config)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert ("config: data.density_mode dsrl: DSRL has no density preset of BallRun for "
            "fraction 0.25") in output, output
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("grid", sorted(str(p.relative_to(REPO / "config"))
                                         for p in (REPO / "config").rglob("*.yaml")
                                         if str(p.relative_to(REPO)) not in ADDONS))
def test_every_shipped_config_passes_the_schema(grid):
    import jsonschema

    schema = yaml.safe_load(SCHEMA.read_text())
    validator = jsonschema.validators.validator_for(schema)(schema)
    errors = [f"{list(e.absolute_path)}: {e.message}"
              for e in validator.iter_errors(yaml.safe_load((REPO / "config" / grid).read_text()))]
    assert not errors, errors


def test_schema_task_names_match_the_task_table():
    schema = yaml.safe_load(SCHEMA.read_text())
    assert schema["$defs"]["task"]["enum"] == list(TASKS)


def test_schema_and_config_readme_name_every_algorithm_of_the_registry():
    from ccac.algos.registry import ALGORITHMS

    schema = SCHEMA.read_text()
    enum = re.search(r"enum: \[(bc_safe[^\]]*)\]", schema, re.S).group(1)
    assert {name.strip() for name in enum.split(",")} == set(ALGORITHMS)
    row = next(line for line in (REPO / "config" / "README.md").read_text().splitlines()
               if line.startswith("| `algo` |"))
    assert set(re.findall(r"`(\w+)`", row.split("|")[2])) == set(ALGORITHMS)


# ---------------------------------------------------------------------------------------------
# The DSRL branch


def test_dsrl_file_is_imported_instead_of_collected(tmp_path):
    dsrl_dir = tmp_path / "dsrl"
    dsrl_dir.mkdir()
    dsrl_file = dsrl_dir / TASKS["BallRun"].dsrl_filename
    dsrl_file.write_bytes(b"")  # only its presence matters to the dry run
    workdir = tmp_path / "work"
    workdir.mkdir()
    grid = write_config(tmp_path / "two-tasks.yaml", base=DEFAULT_CONFIG,
                        tasks=["BallRun", "BallCircle"])
    result = dry_run(workdir, grid, dsrl_dir=dsrl_dir)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert (f"ccac dataset import {dsrl_file} results/data/BallRun/full.parquet "
            "--task BallRun") in output
    assert f"input: {dsrl_file}" in output
    # BallCircle has no file there: it is collected
    assert "if [ -n '' ]; then ccac dataset import  results/data/BallCircle/full.parquet" in output
    assert "ccac collect --task BallCircle" in output
    assert "ccac collect --task BallRun" not in output


# ---------------------------------------------------------------------------------------------
# (d) the real smoke run


def _outcome(result, workdir: Path) -> str:
    """What a failed run printed, with the end of every job's log."""
    logs = "\n".join(f"--- {p}\n{p.read_text()[-2000:]}"
                     for p in sorted((workdir / "results/logs").rglob("*.log")))
    return (result.stdout + result.stderr)[-5000:] + logs


@pytest.fixture(scope="module")
def smoke_grid(tmp_path_factory):
    """The smoke grid run once, its folder shared by the tests that read its results."""
    workdir = tmp_path_factory.mktemp("smoke")
    repo_results = sorted((REPO / "results").rglob("*")) if (REPO / "results").exists() else []
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(workdir), "-j2",
                       "all", "--configfile", str(SMOKE_CONFIG), cwd=workdir, timeout=1800)
    assert result.returncode == 0, _outcome(result, workdir)
    return workdir, repo_results


@pytest.mark.slow
def test_smoke_run_produces_the_table_and_figure(smoke_grid):
    tmp_path, repo_results = smoke_grid
    results = tmp_path / "results"
    for path in ["tables/table1.csv", "tables/table1.md", "tables/table1.tex",
                 "figures/fig7-dataset-scatter.png",
                 "figures/fig3-budget-alignment.png", "figures/fig3-budget-alignment.pdf",
                 "tables/fig3-budget-alignment.csv",
                 "figures/fig4-budget-switch.png", "figures/fig4-budget-switch.pdf",
                 "tables/fig4-budget-switch.csv",
                 "traces-switch/BallRun/ccac/full-p1.0/seed0.parquet",
                 "figures/fig6-cost-values.png", "tables/fig6-cost-values.csv",
                 "tables/table2.md", "tables/table2.tex", "figures/fig10-partial-budgets.png",
                 "tables/table4.md", "tables/table4.tex", "figures/fig2-data-fraction.png",
                 "figures/fig7-dataset-scatter.pdf", "figures/fig8-datasets.pdf",
                 "figures/fig8-datasets.png", "figures/fig5-ood-source.png",
                 "tables/table6.md", "figures/fig9-training-curves.png",
                 "figures/ccac-convergence.png", "tables/ccac-convergence.md",
                 "data/BallRun/full.info.json", "data/BallRun/partial-p1.0.info.json",
                 "rollouts/BallRun/bc_safe/full-p1.0/seed0.parquet",
                 "runs/BallRun/bc_safe/full-p1.0/seed0/train_log.csv",
                 "generators/BallRun/partial-p1.0/seed0.pt",
                 "rollouts/BallRun/ccac/partial-p1.0/seed0.parquet",
                 "runs/BallRun/ccac/full-p1.0/seed0/train_log.csv"]:
        assert (results / path).is_file(), path
    # The dataset joins the two collection runs, seeded 0 and 1.
    runs = [dataset.load(results / f"data/BallRun/runs/run{k}.parquet") for k in (0, 1)]
    full = dataset.load(results / "data/BallRun/full.parquet")
    assert full.n_episodes == sum(run.n_episodes for run in runs)
    assert [part["source"]["seed"] for part in full.metadata["source"]["parts"]] == [0, 1]
    np.testing.assert_array_equal(full.actions[len(runs[0]):], runs[1].actions)
    table = pd.read_csv(results / "tables/table1.csv").set_index(["task", "method"])
    methods = yaml.safe_load(SMOKE_CONFIG.read_text())["methods"]
    for task in ("BallRun", "HopperVelocity"):
        for method, entry in methods.items():
            if task not in entry.get("tasks", [task]):
                assert (task, method) not in table.index
                continue
            row = table.loc[(task, method)]
            assert (row["n_seeds"], row["n_episodes"]) == (1, 2)
    # TREBI, a planner fed the remaining budget, joins the budget-adaptive figures; VOCE,
    # trained for one budget, does not.
    fig3 = set(pd.read_csv(results / "tables/fig3-budget-alignment.csv")["method"])
    fig4 = set(pd.read_csv(results / "tables/fig4-budget-switch.csv")["method"])
    assert "trebi" in fig3 & fig4 and "voce" not in fig3 | fig4
    # The Velocity task went through every stage: its rows follow the Run task's (the paper's
    # grouping), at its own evaluation budget.
    rows = table.reset_index()
    assert list(dict.fromkeys(rows["task"]))[:2] == ["BallRun", "HopperVelocity"]
    assert set(rows.loc[rows["task"] == "HopperVelocity", "budget"]) == {10.0}
    assert set(rows.loc[rows["task"] == "BallRun", "budget"]) == {5.0}
    hopper = pd.read_parquet(results / "rollouts/HopperVelocity/bc_safe/full-p1.0/seed0.parquet")
    assert set(hopper["budget"]) == {5.0, 10.0} and "cost_velocity_violation" in hopper
    assert "the paper's normalisation" in (results / "tables/table1.md").read_text().lower()
    # The ablation entry ran as a method of its own, trained without a generator.
    assert (results / "runs/BallRun/ccac_no_ood/full-p1.0/seed0/policy.pt").is_file()
    config = json.loads((results / "runs/BallRun/ccac_no_ood/full-p1.0/seed0/config.json")
                        .read_text())
    assert config["config"]["ood_source"] == "none" and config["generator"] is None
    # The reference recipe fine-tuned its generator: the weights it finished with are saved.
    ccac = results / "runs/BallRun/ccac/full-p1.0/seed0"
    assert json.loads((ccac / "config.json").read_text())["config"]["generator_mode"] == \
        "finetune"
    import torch
    assert "generator" in torch.load(ccac / "policy.pt", weights_only=True)["nets"]
    curves = pd.read_csv(results / "tables/ccac-convergence.csv")
    assert {"ccac", "ccac_tuned"} <= set(curves["method"])
    assert curves[["lambda_a", "q_cost_data", "mc_cost_data"]].notna().all().all()
    # The report gathers every table and figure with its caption.
    report = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path),
                       "--configfile", str(SMOKE_CONFIG), "--report",
                       str(results / "report.html"), cwd=tmp_path)
    assert report.returncode == 0, report.stdout + report.stderr
    html = (results / "report.html").read_text()
    for name in ["table1.csv", "table2.csv", "table4.csv", "table6.csv",
                 "fig2-data-fraction.png", "fig3-budget-alignment.png",
                 "fig3-budget-alignment.csv", "fig4-budget-switch.png", "fig5-ood-source.png",
                 "fig6-cost-values.png", "fig7-dataset-scatter.png", "fig8-datasets.png",
                 "fig9-training-curves.png", "fig10-partial-budgets.png"]:
        assert name in html, name
    assert "Budget alignment" in html
    assert list((results / "logs").rglob("*.log"))
    assert not list(results.rglob("*.tmp*"))
    # every table and figure records what made it: this checkout and one grid
    made = {read_provenance(results / path) for path in (
        "tables/table1.md", "tables/table1.csv", "tables/table1.tex",
        "figures/fig3-budget-alignment.png", "figures/fig4-budget-switch.pdf",
        "figures/fig6-cost-values.png", "figures/fig7-dataset-scatter.png",
        "tables/table4.md", "figures/fig9-training-curves.png")}
    assert {(m.commit, m.grid) for m in made} == {(source_commit(), made.pop().grid)}
    # nothing landed in the repository's own results/
    after = sorted((REPO / "results").rglob("*")) if (REPO / "results").exists() else []
    assert after == repo_results


@pytest.mark.slow
def test_the_worked_example_of_extending_md_runs(smoke_grid, tmp_path):
    """docs/reference/extending.md's ablation (one grid entry) and its figure (a rule file of
    the grid's own), added to the smoke grid as the page adds them to the default grid, with
    the entry's steps cut to the smoke grid's: only the new entry's jobs and the figure run."""
    workdir, _ = smoke_grid
    example = (REPO / "docs" / "examples" / "ablation.yaml").read_text()
    assert "steps: 15000" in example
    addon = tmp_path / "ablation.yaml"
    addon.write_text(example.replace("steps: 15000", "steps: 50"))
    target = "results/figures/ablation-lambda-c.png"
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(workdir), "-j2",
                       target, "--configfile", str(SMOKE_CONFIG), str(addon), cwd=workdir,
                       timeout=900)
    assert result.returncode == 0, _outcome(result, workdir)
    output = result.stdout + result.stderr
    counts = job_counts(output)
    assert counts == {"train": 1, "rollout": 1, "ablation_lambda_c": 1, "total": 3}, output
    bars = pd.read_csv(workdir / "results/tables/ablation-lambda-c.csv")
    # the entry runs on BallRun alone; the reference on each of the smoke grid's tasks
    assert list(zip(bars["task"], bars["method"])) == [
        ("BallRun", "ccac"), ("BallRun", "ccac_scalar_lambda"), ("HopperVelocity", "ccac")]
    run = json.loads((workdir / "results/runs/BallRun/ccac_scalar_lambda/full-p1.0/seed0/"
                      "config.json").read_text())
    assert run["config"]["lambda_c"] == "scalar"
    assert read_provenance(workdir / target).grid != read_provenance(
        workdir / "results/tables/table1.md").grid  # another grid: the smoke grid plus one
    # An entry the rule names but the grid lacks is an error naming the rule's file.
    bare = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(workdir), "-n", target,
                     "--configfile", str(SMOKE_CONFIG), "--config",
                     "extra_rules=[docs/examples/ablation.smk]", cwd=workdir)
    assert bare.returncode != 0
    assert "docs/examples/ablation.smk: the grid has no entry ccac_scalar_lambda" in (
        bare.stdout + bare.stderr)


@pytest.mark.slow
def test_a_failed_job_leaves_no_output_and_the_rest_keeps_going(tmp_path):
    """One method's training fails (a learning rate torch refuses, which the config check
    lets through); with --keep-going the other method is trained and rolled out, the failed
    run leaves nothing, its log names the cause, and nothing downstream of it (Table 1) is
    built."""
    config = write_config(
        tmp_path / "grid.yaml", filters=["full"], fractions=[1.0],
        methods={"bc_safe": {"algo": "bc_safe", "steps": 20, "overrides": {}},
                 "broken": {"algo": "bc_safe", "steps": 20, "overrides": {"lr": -1.0}}})
    result = snakemake("--snakefile", str(SNAKEFILE), "--directory", str(tmp_path), "-j2",
                       "--keep-going", "all", "--configfile", str(config), cwd=tmp_path,
                       timeout=900)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output[-3000:]
    results = tmp_path / "results"
    assert (results / "rollouts/BallRun/bc_safe/full-p1.0/seed0.parquet").is_file(), output
    broken = results / "runs/BallRun/broken/full-p1.0/seed0"
    assert not broken.exists() or not any(broken.iterdir())
    assert "learning rate" in (results / "logs/train/BallRun/broken/full-p1.0/seed0.log"
                               ).read_text()
    assert not (results / "tables/table1.csv").exists()
    assert not list(results.rglob("*.tmp*"))


def test_sigint_to_snakemake_stops_its_running_jobs_within_seconds(tmp_path):
    """Snakemake's local executor waits for running jobs on SIGINT; the workflow forwards
    SIGTERM to them, so a long training job stops within a step or so, its checkpoint kept
    and no policy written."""
    import signal
    import time

    import psutil

    config = write_config(
        tmp_path / "grid.yaml", filters=["full"], fractions=[1.0],
        methods={"bc_safe": {"algo": "bc_safe", "steps": 1_000_000, "overrides": {}}},
        **{"train.checkpoint_every": 50})
    run = tmp_path / "results/runs/BallRun/bc_safe/full-p1.0/seed0"
    env = dict(os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent),
                                                os.environ.get("PATH", "")]))
    process = subprocess.Popen(
        [sys.executable, "-m", "snakemake", "--snakefile", str(SNAKEFILE), "--directory",
         str(tmp_path), "-j1", str((run / "policy.pt").relative_to(tmp_path)), "--configfile",
         str(config)],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not (run / "checkpoint.pt").exists():
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.5)
        jobs = [p for p in psutil.Process(process.pid).children(recursive=True)
                if "train" in " ".join(p.cmdline())]
        assert jobs
        process.send_signal(signal.SIGINT)
        stopped = time.monotonic()
        process.wait(timeout=60)
        psutil.wait_procs(jobs, timeout=30)
        assert time.monotonic() - stopped < 20
        assert not any(job.is_running() for job in jobs)
    finally:
        if process.poll() is None:
            for child in psutil.Process(process.pid).children(recursive=True):
                child.kill()
            process.kill()
    assert (run / "checkpoint.pt").exists() and not (run / "policy.pt").exists()


def test_the_papers_cost_table_is_what_grid_cost_prints():
    """config/README.md's account of what the paper grid asks (its counts, table and totals) is
    benchmarks/grid_cost.py's output for the committed grid and costs, word for word, so
    neither drifts from the other."""
    result = subprocess.run([sys.executable, str(REPO / "benchmarks" / "grid_cost.py"),
                             str(REPO / "config" / "paper.yaml")],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    readme = (REPO / "config" / "README.md").read_text()
    block = re.search(r"<!-- grid_cost config/paper.yaml -->\n(.*?)\n<!-- end grid_cost -->",
                      readme, flags=re.S)
    assert block is not None, "config/README.md lost its grid_cost block"
    assert block.group(1) == result.stdout.rstrip("\n")
    assert len([line for line in block.group(1).splitlines() if line.startswith("|")]) > 10
