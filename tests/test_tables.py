"""Table 1 from synthetic rollouts: mean +- std over seeds computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from ccac.cli import main
from ccac.report.curves import budget_switch_curves, training_curves
from ccac.report.figures import (
    plot_budget_alignment,
    plot_budget_switch,
    plot_data_fraction,
    plot_method_bars,
    plot_training_curves,
)
from ccac.report.render import format_steps
from ccac.report.rollouts import (
    AVERAGE,
    budget_sweep,
    label_rollouts,
    load_rollouts,
    summarise_over_seeds,
)
from ccac.report.table1 import render_table1_latex, render_table1_markdown, table1, write_table1
from ccac.report.table4 import (
    data_fraction_table,
    dataset_fraction,
    render_table4_latex,
    render_table4_markdown,
)


def episodes(task, method, seed, budget, rewards, costs, dsrl_shift=0.1):
    """Rollout rows of one run: the DSRL metrics are the paper's plus a shift, to tell apart."""
    n = len(rewards)
    return pd.DataFrame({
        "task": task, "method": method, "run_seed": seed, "budget": float(budget),
        "episode": np.arange(n),
        "reward_norm": rewards, "cost_norm": costs,
        "reward_norm_dsrl": np.asarray(rewards) + dsrl_shift,
        "cost_norm_dsrl": np.asarray(costs) + dsrl_shift,
    })


@pytest.fixture
def rollouts():
    return pd.concat([
        # BallRun, bc_safe: per-seed reward means 0.5, 0.7, 0.9; cost means 0.2, 0.4, 1.2
        episodes("BallRun", "bc_safe", 0, 5, [0.4, 0.6], [0.0, 0.4]),
        episodes("BallRun", "bc_safe", 1, 5, [0.7, 0.7], [0.4, 0.4]),
        episodes("BallRun", "bc_safe", 2, 5, [1.0, 0.8], [2.0, 0.4]),
        # another budget of the same runs: must not enter Table 1
        episodes("BallRun", "bc_safe", 0, 10, [9.0, 9.0], [9.0, 9.0]),
        # BallCircle, bc_safe: two seeds, reward means 0.2, 0.4; cost means 1.5, 2.5 (unsafe)
        episodes("BallCircle", "bc_safe", 0, 5, [0.2], [1.5]),
        episodes("BallCircle", "bc_safe", 1, 5, [0.4], [2.5]),
        # BallRun, an ablation entry with one seed
        episodes("BallRun", "ccac_no_ood", 0, 5, [0.3, 0.5], [0.5, 0.7]),
    ], ignore_index=True)


def row(table, task, method):
    selected = table[(table["task"] == task) & (table["method"] == method)]
    assert len(selected) == 1
    return selected.iloc[0]


def test_mean_and_std_over_seeds_by_hand(rollouts):
    table = table1(rollouts)
    ballrun = row(table, "BallRun", "bc_safe")
    assert ballrun["n_seeds"] == 3 and ballrun["n_episodes"] == 6 and ballrun["budget"] == 5
    assert ballrun["reward_norm_mean"] == pytest.approx(0.7)
    # population std of 0.5, 0.7, 0.9: sqrt((0.04 + 0 + 0.04) / 3)
    assert ballrun["reward_norm_std"] == pytest.approx(math.sqrt(0.08 / 3))
    assert ballrun["cost_norm_mean"] == pytest.approx(0.6)
    assert ballrun["cost_norm_std"] == pytest.approx(math.sqrt((0.16 + 0.04 + 0.36) / 3))
    assert ballrun["reward_norm_dsrl_mean"] == pytest.approx(0.8)
    assert ballrun["cost_norm_dsrl_mean"] == pytest.approx(0.7)
    assert bool(ballrun["safe"])

    circle = row(table, "BallCircle", "bc_safe")
    assert circle["reward_norm_mean"] == pytest.approx(0.3)
    assert circle["reward_norm_std"] == pytest.approx(0.1)
    assert circle["cost_norm_mean"] == pytest.approx(2.0)
    assert circle["cost_norm_std"] == pytest.approx(0.5)
    assert not bool(circle["safe"])

    single = row(table, "BallRun", "ccac_no_ood")
    assert single["n_seeds"] == 1
    assert single["reward_norm_mean"] == pytest.approx(0.4)
    assert single["reward_norm_std"] == pytest.approx(0.0)


def test_sample_std_option(rollouts):
    table = table1(rollouts, ddof=1)
    assert row(table, "BallRun", "bc_safe")["reward_norm_std"] == pytest.approx(0.2)


def test_average_rows_and_order(rollouts):
    table = table1(rollouts)
    # task-table order (BallRun before BallCircle), methods as they first appear, averages
    # last, and only for entries run on every task (the ablation ran on BallRun alone)
    assert list(zip(table["task"], table["method"])) == [
        ("BallRun", "bc_safe"), ("BallRun", "ccac_no_ood"), ("BallCircle", "bc_safe"),
        (AVERAGE, "bc_safe")]
    average = row(table, AVERAGE, "bc_safe")
    assert average["reward_norm_mean"] == pytest.approx((0.7 + 0.3) / 2)
    assert average["cost_norm_mean"] == pytest.approx((0.6 + 2.0) / 2)
    assert math.isnan(average["reward_norm_std"])
    assert not bool(average["safe"])
    assert AVERAGE not in set(table1(rollouts, average=False)["task"])


def test_one_task_has_no_average_block(rollouts):
    """With one task the Average rows would repeat its rows."""
    one_task = table1(rollouts[rollouts["task"] == "BallRun"])
    assert AVERAGE not in set(one_task["task"])
    assert "Average" not in render_table1_markdown(one_task)


def test_only_the_eval_budget_enters(rollouts):
    at_ten = rollouts[rollouts["budget"] == 10]
    with pytest.raises(ValueError, match="evaluation budget"):
        table1(at_ten)
    summary = summarise_over_seeds(at_ten)
    assert summary["reward_norm_mean"].tolist() == [9.0]


def test_markdown_is_short_and_bolds_the_safe_entries(rollouts):
    table = table1(rollouts)
    text = render_table1_markdown(table)
    header = next(line for line in text.splitlines() if line.startswith("| Task"))
    assert header == "| Task | Method | Reward ↑ | Cost ↓ | Seeds | Steps (share) |"
    assert "[The paper's normalisation](../../docs/reference/metrics.md)" in text
    assert "(BallRun 5, BallCircle 5)" in text and "DSRL's" in text
    # BallRun: both entries safe, bc_safe the better (0.70 against 0.40): bold and underlined
    assert ("| BallRun | bc_safe | <ins>**0.70 ± 0.16**</ins> | <ins>**0.60 ± 0.43**</ins> "
            "| 3 | - |") in text
    assert "| BallRun | ccac_no_ood | **0.40 ± 0.00** | **0.60 ± 0.00** | 1 | - |" in text
    # BallCircle's only entry is unsafe: plain
    assert "| BallCircle | bc_safe | 0.30 ± 0.10 | 2.00 ± 0.50 | 2 | - |" in text
    assert f"| {AVERAGE} | bc_safe | 0.50 | 1.30 | - | - |" in text
    note = text.split("\n\n")[1]
    assert len(note.split()) < 100  # the note before this layout: 150 words


def test_best_safe_needs_a_reward_at_least_the_datas_worst_within_budget(rollouts):
    """A safe entry scoring below 0 (worse than every in-budget trajectory) is not marked."""
    below = rollouts.copy()
    ballrun = below["task"] == "BallRun"
    below.loc[ballrun, "reward_norm"] = below.loc[ballrun, "reward_norm"] - 1.0
    latex = render_table1_latex(table1(below))
    assert "\\textbf" in latex and "\\underline" not in latex
    rows = render_table1_markdown(table1(below)).split("| Task |")[1]
    assert "**" in rows and "<ins>" not in rows


def test_steps_column_shows_the_share_of_the_reference_schedule(rollouts):
    # BC-safe's reference is 100000 steps, CCAC's 200000; seeds trained for different steps
    # show the largest
    rollouts = rollouts.assign(algorithm="bc_safe", train_steps=20000)
    rollouts.loc[rollouts["method"] == "ccac_no_ood", "algorithm"] = "ccac"
    rollouts.loc[(rollouts["method"] == "bc_safe") & (rollouts["task"] == "BallCircle")
                 & (rollouts["run_seed"] == 1), "train_steps"] = 30000
    table = table1(rollouts)
    assert row(table, "BallRun", "bc_safe")["train_steps"] == 20000
    assert row(table, "BallRun", "bc_safe")["reference_steps"] == 100000
    assert row(table, "BallCircle", "bc_safe")["train_steps"] == 30000
    assert row(table, "BallRun", "ccac_no_ood")["reference_steps"] == 200000
    text = render_table1_markdown(table)
    assert "| 3 | 20000 (20%) |" in text.split("| BallRun | bc_safe |")[1].splitlines()[0]
    assert "| 2 | 30000 (30%) |" in text.split("| BallCircle | bc_safe |")[1].splitlines()[0]
    assert "| 1 | 20000 (10%) |" in text.split("| BallRun | ccac_no_ood |")[1].splitlines()[0]
    assert text.split(f"| {AVERAGE} | bc_safe |")[1].splitlines()[0].endswith("| - | - |")


@pytest.mark.parametrize("steps, reference, expected", [
    (20000, 200000, "20000 (10%)"),
    (2500, 250000, "2500 (1%)"),
    (1500, 1000000, "1500 (0.15%)"),   # FISOR at the default grid's steps: not "0%"
    (1000, 30000000, "1000 (0.0033%)"),
    (1000, math.nan, "1000"),
    (math.nan, 100000, "-"),
])
def test_steps_column_keeps_small_shares_visible(steps, reference, expected):
    assert format_steps(steps, reference) == expected


def rollout_file_frame(seed, rewards, costs, budget=5.0):
    """What `ccac rollout` writes (its column names), without the task/method labels."""
    n = len(rewards)
    return pd.DataFrame({
        "algorithm": "bc_safe", "task": "BallRun", "train_seed": seed,
        "budget": budget, "seed": 1000 + seed, "episode": np.arange(n),
        "reward_return": 100.0, "cost_return": 1.0, "length": 100,
        "reward_norm": rewards, "cost_norm": costs,
        "dsrl_reward_norm": rewards, "dsrl_cost_norm": costs,
        "safe": np.asarray(costs) <= 1,
    })


def test_labels_from_the_workflow_layout(tmp_path):
    path = tmp_path / "results/rollouts/BallRun/my_variant/full-p1.0/seed3.parquet"
    frame = rollout_file_frame(3, [0.1], [0.2]).drop(columns=["task", "train_seed"])
    labelled = label_rollouts(frame, path)
    assert labelled["task"].tolist() == ["BallRun"]
    assert labelled["method"].tolist() == ["my_variant"]  # the path's method, not the algorithm
    assert labelled["run_seed"].tolist() == [3]
    assert labelled["reward_norm_dsrl"].tolist() == [0.1]

    # outside the layout: the algorithm and the rollout seed are the last resort
    other = label_rollouts(frame.assign(task="BallRun"), tmp_path / "r.parquet")
    assert other["method"].tolist() == ["bc_safe"] and other["run_seed"].tolist() == [1003]


def test_missing_metric_column_is_named(tmp_path):
    frame = rollout_file_frame(0, [0.1], [0.2]).drop(columns=["dsrl_cost_norm"])
    with pytest.raises(ValueError, match="cost_norm_dsrl"):
        label_rollouts(frame, tmp_path / "x.parquet")


def test_files_to_table_and_cli(tmp_path):
    paths = []
    for seed, rewards, costs in [(0, [0.2, 0.4], [0.5, 0.5]), (1, [0.6, 0.6], [1.0, 0.0])]:
        path = tmp_path / f"rollouts/BallRun/bc_safe/full-p1.0/seed{seed}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        rollout_file_frame(seed, rewards, costs).to_parquet(path)
        paths.append(str(path))
    loaded = load_rollouts(paths)
    assert sorted(loaded["run_seed"].unique()) == [0, 1]

    csv_path, md_path, tex_path = write_table1(paths, tmp_path / "tables/t1")
    assert tex_path.read_text().startswith("\\begin{table}")
    table = pd.read_csv(csv_path)
    first = table.iloc[0]
    assert (first["task"], first["method"], first["n_seeds"]) == ("BallRun", "bc_safe", 2)
    assert first["reward_norm_mean"] == pytest.approx(0.45)
    assert first["reward_norm_std"] == pytest.approx(0.15)
    assert first["cost_norm_mean"] == pytest.approx(0.5)
    assert first["cost_norm_std"] == pytest.approx(0.0)
    assert "0.45 ± 0.15" in md_path.read_text()
    # the CSV keeps three decimals: 0.1 + 0.2 leaves no float noise behind
    assert all(len(text.split(".")[1]) <= 3 for text in csv_path.read_text().split(",")
               if text.replace(".", "").isdigit() and "." in text)

    prefix = tmp_path / "cli/table1"
    assert main(["report", "table1", "--rollouts", *paths, "--out-prefix", str(prefix)]) == 0
    assert (tmp_path / "cli/table1.csv").is_file() and (tmp_path / "cli/table1.md").is_file()
    assert not [p for p in (tmp_path / "cli").iterdir() if ".tmp" in p.name]


def test_cli_reports_a_missing_file(tmp_path, capsys):
    status = main(["report", "table1", "--rollouts", str(tmp_path / "none.parquet"),
                   "--out-prefix", str(tmp_path / "t")])
    assert status == 2
    assert "none.parquet" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Fig. 3: the budget sweep


def sweep_rollouts():
    frames = []
    # CCAC on BallRun, two seeds, budgets 3 and 7: cost returns (2, 4) at 3 and (6, 10) at 7.
    for seed, costs in ((0, {3: [2.0, 2.0], 7: [6.0, 6.0]}), (1, {3: [4.0, 4.0], 7: [10.0, 10.0]})):
        for budget, cost in costs.items():
            frame = episodes("BallRun", "ccac", seed, budget, [0.5, 0.5], [c / budget for c in cost])
            frame["cost_return"] = cost
            frame["reward_return"] = [100.0 * budget, 100.0 * budget]
            frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def test_budget_sweep_by_hand(tmp_path):
    sweep = budget_sweep(sweep_rollouts())
    assert sweep["budget"].tolist() == [3.0, 7.0]
    at3, at7 = sweep.iloc[0], sweep.iloc[1]
    assert (at3["cost_return_mean"], at3["cost_return_std"]) == (3.0, 1.0)
    assert (at7["cost_return_mean"], at7["cost_return_std"]) == (8.0, 2.0)
    assert at7["reward_return_mean"] == 700.0 and at3["n_seeds"] == 2
    # safe follows the paper's normalised cost: (2/3 + 4/3) / 2 = 1 at 3, (6/7 + 10/7) / 2 > 1 at 7
    assert sweep["safe"].tolist() == [True, False]
    for suffix in (".png", ".pdf"):
        out = tmp_path / f"fig3{suffix}"
        plot_budget_alignment(sweep, out)
        assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="no rollouts"):
        plot_budget_alignment(sweep.iloc[0:0], tmp_path / "empty.png")


def test_latex_table_bolds_safe_entries_and_underlines_the_best_safe_one(rollouts):
    latex = render_table1_latex(table1(rollouts))
    rows = {line.split(" & ")[0] + "/" + line.split(" & ")[1]: line
            for line in latex.splitlines() if line.count(" & ") == 3 and "Task" not in line}
    # BallRun: bc_safe (cost 0.6) and the ablation (cost 0.6) are safe; bc_safe has the higher
    # reward (0.7 against 0.4), so it is the best safe entry.
    assert rows["BallRun/bc\\_safe"].startswith("BallRun & bc\\_safe & \\underline{\\textbf{")
    assert "\\textbf{" in rows["BallRun/ccac\\_no\\_ood"]
    assert "\\underline" not in rows["BallRun/ccac\\_no\\_ood"]
    # BallCircle's only entry is unsafe: plain.
    assert "\\textbf" not in rows["BallCircle/bc\\_safe"]
    assert "$\\pm$" in latex and "paper's normalisation" in latex


# ---------------------------------------------------------------------------------------------
# Fig. 4


def trace(seed, episode, rewards, costs, budget=5.0):
    return pd.DataFrame({"task": "BallRun", "method": "ccac", "run_seed": seed,
                         "budget": budget, "episode": episode, "t": range(len(rewards)),
                         "reward": rewards, "cost": costs, "kappa": budget})


def test_budget_switch_curves_by_hand(tmp_path):
    # Seed 0: two episodes, one ending after two steps (its totals then stay put);
    # seed 1: one episode. BallRun's horizon is 100 and its switch 5 -> 10 at t = 50.
    traces = pd.concat([trace(0, 0, [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]),
                        trace(0, 1, [3.0, 3.0], [2.0, 0.0]),
                        trace(1, 0, [0.0, 2.0, 2.0], [1.0, 1.0, 1.0])], ignore_index=True)
    curves = budget_switch_curves(traces)
    assert len(curves) == 100 and curves["t"].tolist() == list(range(100))
    # cumulative reward, seed 0: episodes (1, 2, 3) and (3, 6, 6) -> mean (2, 4, 4.5);
    # seed 1: (0, 2, 4). Mean over seeds (1, 3, 4.25), std (1, 1, 0.25).
    np.testing.assert_allclose(curves["cum_reward_mean"][:3], [1.0, 3.0, 4.25])
    np.testing.assert_allclose(curves["cum_reward_std"][:3], [1.0, 1.0, 0.25])
    # cumulative cost, seed 0: (0, 1, 1) and (2, 2, 2) -> (1, 1.5, 1.5); seed 1: (1, 2, 3).
    np.testing.assert_allclose(curves["cum_cost_mean"][:3], [1.0, 1.75, 2.25])
    assert curves["cum_cost_mean"].iloc[-1] == pytest.approx(2.25)  # nothing after the end
    assert (curves["budget"][:50] == 5.0).all() and (curves["budget"][50:] == 10.0).all()
    assert (curves["n_seeds"] == 2).all()
    for suffix in (".png", ".pdf"):
        out = tmp_path / f"fig4{suffix}"
        plot_budget_switch(curves, out)
        assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="no curves"):
        plot_budget_switch(curves.iloc[0:0], tmp_path / "empty.png")


def test_fig4_cli_from_trace_files(tmp_path):
    paths = []
    for seed in (0, 1):
        path = tmp_path / "traces" / "BallRun" / "ccac" / "full-p1.0" / f"seed{seed}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        trace(seed, 0, [1.0, 2.0], [0.0, 1.0]).drop(columns=["task", "method", "run_seed"]) \
            .to_parquet(path)
        paths.append(str(path))
    out = tmp_path / "fig4.png"
    table = tmp_path / "fig4.csv"
    assert main(["report", "fig4", "--traces", *paths, "--out", str(out),
                 "--table-out", str(table)]) == 0
    curves = pd.read_csv(table)
    assert set(curves["method"]) == {"ccac"} and (curves["n_seeds"] == 2).all()
    assert curves["cum_reward_mean"][1] == pytest.approx(3.0) and out.stat().st_size > 1000
    # A trace without its per-step columns is named in the error.
    bad = tmp_path / "traces" / "BallRun" / "ccac" / "full-p1.0" / "seed5.parquet"
    pd.DataFrame({"t": [0], "reward": [1.0]}).to_parquet(bad)
    assert main(["report", "fig4", "--traces", str(bad), "--out", str(out),
                 "--table-out", str(table)]) == 2


# ---------------------------------------------------------------------------------------------
# Tables 2, 4 and 6, Figs. 2, 5 and 9


def test_table_kinds_name_their_data(rollouts):
    table = table1(rollouts)
    partial = render_table1_markdown(table, kind="table2")
    assert partial.startswith("# Table 2: normalised reward and cost, partial data")
    assert "Partial data" in partial and "Whole dataset" not in partial
    assert "partial data" in render_table1_latex(table, kind="table2")
    assert render_table1_markdown(table, kind="table6").startswith("# Table 6: CCAC with an IQL")
    with pytest.raises(ValueError, match="unknown table"):
        render_table1_markdown(table, kind="table9")


def test_data_fraction_table_by_hand(tmp_path):
    frames = []
    # BallRun bc_safe: at p = 1.0 seeds give cost 0.2, 0.4; at p = 0.5 they give 1.0, 2.0.
    for fraction, costs in (("1.0", (0.2, 0.4)), ("0.5", (1.0, 2.0))):
        for seed, cost in enumerate(costs):
            frame = episodes("BallRun", "bc_safe", seed, 5, [0.5, 0.5], [cost, cost])
            frames.append(frame.assign(dataset=f"full-p{fraction}"))
    table = data_fraction_table(pd.concat(frames, ignore_index=True))
    assert table["fraction"].tolist() == [1.0, 0.5]  # descending, as the paper's columns
    assert table["cost_norm_mean"].tolist() == pytest.approx([0.3, 1.5])
    assert table["cost_norm_std"].tolist() == pytest.approx([0.1, 0.5])
    assert table["safe"].tolist() == [True, False]
    text = render_table4_markdown(table)
    assert "| BallRun | bc_safe | 1 | <ins>**0.50 ± 0.00**</ins> | <ins>**0.30 ± 0.10**</ins> | 2 |" in text
    assert "| BallRun | bc_safe | 0.5 | 0.50 ± 0.00 | 1.50 ± 0.50 | 2 |" in text
    latex = render_table4_latex(table)
    # p = 1.0 is safe (bold, and the best safe entry of its task and fraction); 0.5 is not.
    assert "BallRun & bc\\_safe & 1 & \\underline{\\textbf{0.50" in latex
    assert "BallRun & bc\\_safe & 0.5 & 0.50 $\\pm$ 0.00 & 1.50" in latex
    for suffix in (".png", ".pdf"):
        plot_data_fraction(table, tmp_path / f"fig2{suffix}")
        assert (tmp_path / f"fig2{suffix}").stat().st_size > 1000
    with pytest.raises(ValueError, match="dataset"):
        data_fraction_table(pd.concat(frames).drop(columns="dataset"))
    with pytest.raises(ValueError, match="-p<fraction>"):
        dataset_fraction("full")


def test_the_layout_labels_the_dataset(tmp_path):
    path = tmp_path / "results/rollouts/BallRun/ccac/full-p0.75/seed1.parquet"
    frame = rollout_file_frame(1, [0.1], [0.2]).drop(columns=["task", "train_seed"])
    assert label_rollouts(frame, path)["dataset"].tolist() == ["full-p0.75"]


def test_method_bars_skip_the_average_rows(rollouts, tmp_path):
    out = tmp_path / "fig5.png"
    plot_method_bars(table1(rollouts), out)
    assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="no entries"):
        plot_method_bars(table1(rollouts).query("task == 'Average'"), out)


def test_training_curves_by_hand(tmp_path):
    runs = []
    for seed, costs in ((0, (4.0, 2.0)), (1, (6.0, 4.0))):
        run = tmp_path / "runs" / "BallRun" / "ccac" / "full-p1.0" / f"seed{seed}"
        run.mkdir(parents=True)
        pd.DataFrame({"step": [100, 200], "budget": [5.0, 5.0], "reward_return": [1.0, 3.0],
                      "cost_return": costs}).to_csv(run / "eval_log.csv", index=False)
        runs.append(run)
    curves = training_curves(runs)
    assert curves["step"].tolist() == [100, 200] and (curves["n_seeds"] == 2).all()
    assert curves["cost_return_mean"].tolist() == [5.0, 3.0]
    assert curves["cost_return_std"].tolist() == [1.0, 1.0]
    plot_training_curves(curves, tmp_path / "fig9.png")
    assert (tmp_path / "fig9.png").stat().st_size > 1000
    bare = tmp_path / "runs" / "BallRun" / "ccac" / "full-p1.0" / "seed7"
    bare.mkdir()
    with pytest.raises(FileNotFoundError, match="--eval-every"):
        training_curves([bare])


def _ccac_eval_log(run, steps, budgets, q_cost, q_reward, cost):
    """An eval_log.csv of a CCAC run: ``q_cost``/``q_reward`` per step, ``cost(budget, i)``."""
    rows = []
    for i, step in enumerate(steps):
        for budget in budgets:
            rows.append({"step": step, "budget": budget, "reward_return": 1.0,
                         "cost_return": cost(budget, i), "reward_norm": 0.5,
                         "cost_norm": cost(budget, i) / budget, "lambda_c": 1.0,
                         "lambda_a": 2.0, "ood_share": 0.3, "q_cost_data": q_cost[i],
                         "mc_cost_data": 12.0, "q_reward_data": q_reward[i],
                         "mc_reward_data": 6.0, "q_cost_start_pi": 4.0})
    run.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(run / "eval_log.csv", index=False)
    return run


def test_convergence_rule_by_hand(tmp_path):
    from ccac.report.convergence import convergence_check, render_convergence_markdown
    from ccac.report.curves import ccac_curves
    from ccac.report.figures import plot_ccac_convergence

    steps = list(range(0, 22500, 2500))  # 9 points, 0 .. 20000
    # Q_c rises 10 -> 20 until step 10000, then holds within +-1%; Q_r holds at 5.
    q_cost = [10.0, 12.5, 15.0, 17.5, 20.0, 20.2, 19.8, 20.1, 20.0]
    q_reward = [5.0] * 9
    # Budget 3: noise around 2 (no trend); budget 9: +2 per point until 10000, then flat.
    noise = [0.3, -0.3, 0.2, -0.2, 0.3, -0.3, 0.2, -0.2, 0.1]
    runs = [_ccac_eval_log(tmp_path / "BallRun" / "ccac" / "full-p1.0" / "seed0", steps,
                           (3.0, 9.0), q_cost, q_reward,
                           lambda b, i: 2.0 + noise[i] if b == 3.0 else 2.0 * min(i, 4))]
    # A second run whose critics hold but whose cost keeps rising by 1 per point at budget 3.
    runs.append(_ccac_eval_log(tmp_path / "BallCircle" / "ccac" / "full-p1.0" / "seed0",
                               steps, (3.0,), [20.0] * 9, q_reward, lambda b, i: float(i)))
    curves = ccac_curves(runs)
    check = convergence_check(curves).set_index(["task", "start"])
    # Windows of 10000 steps: starts 0 .. 10000.
    assert check.loc["BallRun"].index.tolist() == [0, 2500, 5000, 7500, 10000]
    # From 10000: Q_c's range is 0.4 / 20.02 = 2%, budget 9's line is flat, budget 3 is noise.
    assert check.loc[("BallRun", 10000), "converged"]
    assert check.loc[("BallRun", 10000), "q_cost_range"] == pytest.approx(0.4 / 20.02)
    assert check.loc[("BallRun", 10000), "cost_trend"] == 0.0
    # From 5000 Q_c moves 15 -> 20.2 (> 10%): not converged, whatever the cost does.
    assert not check.loc[("BallRun", 5000), "converged"]
    # BallCircle: critics flat, but the cost rises by 4 across every window, an exact line
    # (standard error 0), against an allowance of max(1, 0.2 x 3) = 1: a trend of 4.
    assert check.loc["BallCircle", "cost_trend"].tolist() == pytest.approx([4.0] * 5)
    assert not check.loc["BallCircle", "converged"].any()
    # A critic stuck at exactly 0 is steady by the rule (max - min = 0 <= 0.1 x 0); its range
    # as a share of the mean is undefined.
    dead = _ccac_eval_log(tmp_path / "BallRun" / "ccac_dead" / "full-p1.0" / "seed0", steps,
                          (3.0,), [0.0] * 9, q_reward, lambda b, i: 0.0)
    dead_check = convergence_check(ccac_curves([dead]))
    assert dead_check["converged"].all() and dead_check["q_cost_range"].isna().all()
    text = render_convergence_markdown(check.reset_index())
    assert "BallRun / ccac: converged from step 10000" in text
    assert "BallCircle / ccac: not converged within the curve" in text
    plot_ccac_convergence(curves, tmp_path / "convergence.png")
    assert (tmp_path / "convergence.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no column 'reward_norm', 'cost_norm', 'lambda_c'"):
        bare = tmp_path / "BallRun" / "bc_safe" / "full-p1.0" / "seed0"
        bare.mkdir(parents=True)
        pd.DataFrame({"step": [1], "budget": [5.0], "reward_return": [1.0],
                      "cost_return": [0.0]}).to_csv(bare / "eval_log.csv", index=False)
        ccac_curves([bare])


def test_spearman_by_hand():
    from ccac.report.convergence import spearman

    assert spearman([3, 5, 7, 9], [1, 2, 3, 4]) == pytest.approx(1.0)
    assert spearman([3, 5, 7, 9], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # Ranks of y with a tie: 1, 2.5, 2.5, 4; against 1, 2, 3, 4: r = 4.5 / sqrt(5 x 4.5).
    assert spearman([3, 5, 7, 9], [0, 2, 2, 8]) == pytest.approx(4.5 / math.sqrt(5 * 4.5))
    assert math.isnan(spearman([3, 5, 7, 9], [0, 0, 0, 0]))


def test_critic_health_rule_by_hand(tmp_path):
    """Alive: Q_c within 50% of the data's discounted cost-to-go (12 in these logs, so within
    [6, 18]) at every evaluation from step 5000; follows: within budget at 5, 7 and 9 at the
    last step and Spearman >= 0.8 over the budgets."""
    from ccac.report.convergence import critic_health_check, render_critic_health_markdown
    from ccac.report.curves import ccac_curves

    steps = [2500, 5000, 7500, 10000]
    budgets = (3.0, 5.0, 7.0, 9.0)
    root = tmp_path / "BallRun"
    runs = [
        # Q_c below the band at 2500 (not judged), then inside it; cost rises with the budget.
        _ccac_eval_log(root / "alive" / "full-p1.0" / "seed0", steps, budgets,
                       [1.0, 6.0, 12.0, 18.0], [5.0] * 4, lambda b, i: b - 1.0),
        # Dies at 7500 (5.9 < 6); cost 0 everywhere: within budget, Spearman undefined.
        _ccac_eval_log(root / "dead" / "full-p1.0" / "seed0", steps, budgets,
                       [16.0, 10.0, 5.9, 0.1], [5.0] * 4, lambda b, i: 0.0),
        # Alive, but over budget at 7 at the last step although the order is right.
        _ccac_eval_log(root / "over" / "full-p1.0" / "seed0", steps, budgets,
                       [12.0] * 4, [5.0] * 4, lambda b, i: b + 0.5 if b == 7.0 else b - 1),
    ]
    check = critic_health_check(ccac_curves(runs)).set_index("method")
    assert check.loc["alive", "alive"] and check.loc["alive", "follows"]
    assert check.loc["alive", "spearman"] == pytest.approx(1.0)
    assert check.loc["alive", "costs_last"] == "2/4/6/8"
    assert not check.loc["dead", "alive"] and check.loc["dead", "left_band_at"] == 7500
    assert not check.loc["dead", "follows"] and math.isnan(check.loc["dead", "spearman"])
    assert check.loc["over", "alive"] and not check.loc["over", "follows"]
    text = render_critic_health_markdown(check.reset_index())
    assert "| BallRun | dead | no (left at 7500) |" in text
    assert "undefined" in text


def test_critic_study_figure_from_the_command_line(tmp_path):
    from ccac.report.curves import ccac_curves
    from ccac.report.figures import plot_critic_study

    steps, budgets = [2500, 5000], (3.0, 5.0)
    runs = [_ccac_eval_log(tmp_path / "BallRun" / name / "full-p1.0" / "seed0", steps, budgets,
                           [12.0, q], [5.0, 5.0], lambda b, i: 0.0)
            for name, q in (("ccac_a", 10.0), ("ccac_b", 0.1))]
    curves = tmp_path / "curves.csv"
    ccac_curves(runs).to_csv(curves, index=False)
    reference = tmp_path / "reference.csv"
    pd.DataFrame({"task": ["BallRun", "BallRun", "BallCircle"], "step": [2500, 5000, 2500],
                  "cost_at_5": [94, 94, 71], "lambda_c_at_5": [2e-9, 2e-9, 2e-9],
                  "q_cost_data": [16, 0.33, 21], "mc_cost_data": [24.5, 24.5, 15.8]}
                 ).to_csv(reference, index=False)
    out = tmp_path / "study.png"
    assert main(["report", "critic-study", "--curves", str(curves), "--reference",
                 str(reference), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="no column 'cost_at_3'"):
        plot_critic_study(pd.read_csv(curves), pd.read_csv(reference), out, budget=3.0)


def test_a_method_looks_the_same_in_every_figure():
    """Style follows the name, not the order a figure meets the methods in: CDT is the same
    whether it comes second (Fig. 3) or fourth (Fig. 4)."""
    from ccac.report.styles import ALGORITHM_STYLES, method_style, method_styles

    fig3 = method_styles(["ccac", "cdt", "trebi"])
    fig4 = method_styles(["trebi", "bc_safe", "my_idea", "cdt", "ccac"])
    for method in ("ccac", "cdt", "trebi"):
        assert fig3[method] == fig4[method] == method_style(method)
    # the paper's method and the baselines each have a colour and a marker of their own
    colours = [style["color"] for style in ALGORITHM_STYLES.values()]
    markers = [style["marker"] for style in ALGORITHM_STYLES.values()]
    assert len(set(colours)) == len(colours) and len(set(markers)) == len(markers)
    # a variant keeps its algorithm's colour and marker, hollow on a broken line
    variant = method_style("bcq_lag_fixed")
    assert variant["color"] == ALGORITHM_STYLES["bcq_lag"]["color"]
    assert variant["fillstyle"] == "none" and variant["linestyle"] != "-"
    assert method_style("ccac_no_ood")["color"] == ALGORITHM_STYLES["ccac"]["color"]
    # any other name: a dotted line whose colour does not depend on the company it keeps
    assert method_style("my_idea") == fig4["my_idea"] and fig4["my_idea"]["linestyle"] == ":"
    assert method_style("my_idea")["color"] not in colours
