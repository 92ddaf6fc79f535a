"""Every report output says what made it: the commit, the grid's digest, the date."""

from __future__ import annotations

import pandas as pd
import pytest

from ccac.cli import main
from ccac.provenance import (Provenance, grid_digest, read_provenance, sidecar_path,
                             source_commit)
from ccac.report.figures import plot_training_curves
from ccac.report.render import write_table


def test_grid_digest_names_the_settings_not_the_layout():
    grid = {"tasks": ["BallRun"], "seeds": [0, 1], "methods": {"ccac": {"steps": 15000}}}
    reordered = {"methods": {"ccac": {"steps": 15000}}, "seeds": [0, 1], "tasks": ["BallRun"]}
    assert grid_digest(grid) == grid_digest(reordered)
    assert len(grid_digest(grid)) == 12 and int(grid_digest(grid), 16) >= 0
    changed = {**grid, "seeds": [0, 1, 2]}
    assert grid_digest(changed) != grid_digest(grid)


def test_commit_of_this_checkout():
    commit = source_commit()
    assert commit == "unknown" or len(commit.removesuffix("-dirty")) == 12


def test_tables_carry_it_in_each_file(tmp_path):
    made = Provenance(commit="0123456789ab", grid="fedcba987654", date="2026-01-02T03:04:05Z")
    table = pd.DataFrame({"x": [1.0]})
    csv, md, tex = write_table(table, "# T\n\nrows\n", tmp_path / "t", latex="\\begin{x}\n",
                               provenance=made)
    assert md.read_text().endswith(
        "Made by ccac at commit `0123456789ab` from grid `fedcba987654` on 2026-01-02T03:04:05Z.\n")
    for path in (csv, md, tex):
        assert read_provenance(path) == made
    assert sidecar_path(csv).name == "t.csv.provenance.json"
    assert pd.read_csv(csv)["x"].tolist() == [1.0]  # the CSV itself stays plain


@pytest.mark.parametrize("suffix", [".png", ".pdf"])
def test_figures_carry_it_in_their_metadata(tmp_path, suffix):
    made = Provenance(commit="0123456789ab", grid="fedcba987654", date="2026-01-02T03:04:05Z")
    curves = pd.DataFrame({"task": "BallRun", "method": "ccac", "step": [1, 2], "budget": 5.0,
                           "reward_return_mean": [1.0, 2.0], "reward_return_std": 0.0,
                           "cost_return_mean": [3.0, 4.0], "cost_return_std": 0.0})
    out = tmp_path / f"fig{suffix}"
    plot_training_curves(curves, out, provenance=made)
    assert read_provenance(out) == made


def test_a_file_without_it_is_named(tmp_path):
    plain = tmp_path / "plain.md"
    plain.write_text("# nothing here\n")
    with pytest.raises(ValueError, match="plain.md: records no provenance"):
        read_provenance(plain)


def test_the_command_line_records_the_grid_it_is_given(tmp_path):
    run = tmp_path / "runs" / "BallRun" / "ccac" / "full-p1.0" / "seed0"
    run.mkdir(parents=True)
    pd.DataFrame({"step": [100, 200], "budget": [5.0, 5.0], "reward_return": [1.0, 3.0],
                  "cost_return": [4.0, 2.0]}).to_csv(run / "eval_log.csv", index=False)
    out, csv = tmp_path / "fig9.png", tmp_path / "fig9.csv"
    assert main(["report", "fig9", "--runs", str(run), "--out", str(out), "--table-out",
                 str(csv), "--grid-digest", "abcdefabcdef"]) == 0
    for path in (out, csv):
        made = read_provenance(path)
        assert made.grid == "abcdefabcdef" and made.commit == source_commit()
