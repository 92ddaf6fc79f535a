"""The generator's warm-up curve: snapshots, the measures by hand, the settling rule, the CLI."""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from ccac import cli
from ccac.algos.ccac.diagnostics import edge_actions, generator_warmup_metrics, rank_auc
from ccac.algos.ccac.generator import Generator, GeneratorConfig
from ccac.algos.ccac.generator_file import load_generator
from ccac.algos.ccac.pretrain import snapshot_path, train_generator
from ccac.data import dataset
from ccac.report.warmup import (SettleRule, render_settle_markdown, settle_step, settle_table,
                                warmup_curve)

SMALL_SETTINGS = ["latent_dim=8", "hidden_dim=32", "batch_size=64"]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def ten_episodes(make_dataset):
    """Ten ten-step episodes with cost returns 0..9."""
    return make_dataset([[1.0] * k + [0.0] * (10 - k) for k in range(10)])


def last_linear(net: nn.Module) -> nn.Linear:
    return [m for m in net.modules() if isinstance(m, nn.Linear)][-1]


def constant_output(net: nn.Module, bias) -> None:
    layer = last_linear(net)
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(torch.as_tensor(bias, dtype=torch.float32))


# ---------------------------------------------------------------------------------------------
# the measures


def test_rank_auc_by_hand():
    # Positives 0.35 and 0.8 against negatives 0.1 and 0.4: 3 of the 4 pairs ordered right.
    assert rank_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert rank_auc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5  # a tie counts one half
    assert rank_auc(np.array([0.2, 0.9, 0.9]), np.array([0, 1, 0])) == 0.75
    assert math.isnan(rank_auc(np.array([0.1, 0.2]), np.array([1, 1])))


def test_edge_actions_by_hand():
    edges = edge_actions(torch.tensor([[0.2, -0.3]]))
    expected = torch.tensor([[[-1.0, -0.3], [1.0, -0.3], [0.2, -1.0], [0.2, 1.0], [1.0, -1.0]]])
    assert torch.equal(edges, expected)


def test_warmup_metrics_of_constant_networks_by_hand(ten_episodes):
    """A classifier that scores every pair sigmoid(1) = 0.73 flags all of them; a decoder whose
    action output is (1.5, 0) (clamped to the edge) puts every decoded pair at the edge, one
    whose output is (0.5, 0.5) none."""
    generator = Generator.for_dataset(ten_episodes, GeneratorConfig(latent_dim=4, hidden_dim=8,
                                                                    holdout_fraction=0.2))
    obs_dim = ten_episodes.obs_dim
    constant_output(generator.classifier.net, [1.0])
    constant_output(generator.cvae.decoder, [0.0] * obs_dim + [1.5, 0.0])
    report = generator_warmup_metrics(generator, ten_episodes, [3, 5], seed=0, samples=64)
    score = 1 / (1 + math.exp(-1.0))
    for budget in ("3", "5"):
        assert report[f"generated_flagged@{budget}"] == 1.0
        assert report[f"generated_edge@{budget}"] == 1.0
        assert report[f"start_data_score@{budget}"] == pytest.approx(score)
        assert report[f"start_edge_score@{budget}"] == pytest.approx(score)
        assert report[f"start_edge_flagged@{budget}"] == 1.0
    # Every score equal: the AUC of a classifier that cannot rank is one half.
    assert report["holdout_classifier_auc"] == 0.5
    constant_output(generator.classifier.net, [-1.0])
    constant_output(generator.cvae.decoder, [0.0] * obs_dim + [0.5, 0.5])
    report = generator_warmup_metrics(generator, ten_episodes, [5], seed=0, samples=64)
    assert report["generated_flagged@5"] == 0.0 and report["generated_edge@5"] == 0.0
    assert report["start_edge_flagged@5"] == 0.0


def test_a_classifier_that_reads_kappa_scores_by_the_label(make_dataset):
    """With the pair's cost-to-go written into its state, a classifier scoring
    state[0] x 10 - kappa_bar ranks every over-budget pair above every within-budget one."""
    data = make_dataset([[1.0] * (k % 10) + [0.0] * (10 - k % 10) for k in range(40)])
    observations = data.observations.copy()
    observations[:, 0] = data.kappa / 10.0
    from dataclasses import replace
    data = replace(data, observations=observations)
    generator = Generator.for_dataset(data, GeneratorConfig(latent_dim=4, hidden_dim=8))

    class ReadsKappa(nn.Module):
        def forward(self, x):
            # Half a unit above the budget: labels are kappa > kappa_bar on whole-unit costs.
            return (100 * (x[:, :1] * 10 - x[:, -1:] - 0.5))

    generator.classifier.net = ReadsKappa()
    report = generator_warmup_metrics(generator, data, [5], seed=0, samples=16)
    assert report["holdout_classifier_auc"] == 1.0
    assert report["holdout_classifier_acc"] == 1.0


# ---------------------------------------------------------------------------------------------
# the rule


def test_settle_step_by_hand():
    steps = [5, 10, 15, 20]
    assert settle_step(steps, [1.0, 0.5, 0.52, 0.5], 0.05) == 10
    assert settle_step(steps, [1.0, 0.5, 0.6, 0.5], 0.05) == 20  # only the last is
    assert settle_step(steps, [0.5, 0.5, 0.5, 0.5], 0.0) == 5
    assert settle_step([20, 5, 15, 10], [0.5, 1.0, 0.52, 0.5], 0.05) == 10  # any order


def test_settle_table_uses_relative_and_absolute_tolerances():
    curve = pd.DataFrame({"step": [10, 20, 30, 40],
                          # 5% of 1.0: 1.04 at 30 is within, 1.2 at 20 is not.
                          "holdout_recon_loss": [2.0, 1.2, 1.04, 1.0],
                          # 0.02 absolute: 0.5 at 20 is 0.03 off.
                          "generated_flagged@5": [0.9, 0.5, 0.52, 0.53]})
    table = settle_table(curve, SettleRule(after=20)).set_index("measure")
    assert table.loc["holdout_recon_loss", "settles_at"] == 30
    assert table.loc["holdout_recon_loss", "tolerance"] == pytest.approx(0.05)
    assert table.loc["generated_flagged@5", "settles_at"] == 30
    assert table.loc["generated_flagged@5", "at_after"] == 0.5
    assert table["changing_after"].all()
    assert not settle_table(curve, SettleRule(after=30))["changing_after"].any()
    verdicts = {after: render_settle_markdown(settle_table(curve, SettleRule(after=after)), 40,
                                              SettleRule(after=after))
                for after in (20, 30, 40)}
    assert ("Verdict: still changing after step 20 (holdout_recon_loss, generated_flagged@5)."
            in verdicts[20])
    assert "Verdict: settled by step 30 (every measure)." in verdicts[30]
    assert "Verdict: none yet: the curve ends at step 40" in verdicts[40]


# ---------------------------------------------------------------------------------------------
# snapshots and the report


@pytest.fixture
def data_file(tmp_path, ten_episodes):
    path = tmp_path / "data.parquet"
    dataset.save(ten_episodes, path)
    return path


def test_a_snapshot_is_the_generator_of_a_run_that_long(tmp_path, data_file):
    common = {"data_path": data_file, "seed": 2, "overrides": SMALL_SETTINGS, "device": "cpu",
              "progress": False, "log_every": 3}
    out = tmp_path / "long" / "G.pt"
    train_generator(out=out, steps=6, snapshot_every=3, **common)
    assert sorted(p.name for p in out.parent.glob("G.step*.pt")) == ["G.step000003.pt",
                                                                     "G.step000006.pt"]
    short = train_generator(out=tmp_path / "short" / "G.pt", steps=3, **common)
    for path, expected in ((snapshot_path(out, 3), short), (snapshot_path(out, 6),
                                                          load_generator(out))):
        snapshot = load_generator(path)
        for key, value in expected.state_dict().items():
            assert torch.equal(value.cpu(), snapshot.state_dict()[key]), (path, key)
    with pytest.raises(ValueError, match="snapshot_every must be positive"):
        train_generator(out=tmp_path / "x" / "G.pt", steps=2, snapshot_every=0, **common)


def test_report_writes_the_curve_its_verdict_and_figure(tmp_path, data_file, capsys):
    out = tmp_path / "gen" / "G.pt"
    train_generator(data_path=data_file, out=out, steps=4, seed=0, overrides=SMALL_SETTINGS,
                    device="cpu", progress=False, log_every=2, snapshot_every=2)
    snapshots = sorted(str(p) for p in out.parent.glob("G.step*.pt"))
    csv, md, png = tmp_path / "curve.csv", tmp_path / "curve.md", tmp_path / "curve.png"
    code = cli.main(["report", "generator-warmup", "--data", str(data_file), "--generators",
                     *snapshots, "--budgets", "3,5", "--after", "2", "--mark", "2",
                     "--table-out", str(csv), "--check-out", str(md), "--out", str(png)])
    assert code == 0
    curve = pd.read_csv(csv)
    assert curve["step"].tolist() == [2, 4]
    assert {"holdout_recon_loss", "holdout_classifier_auc", "generated_flagged@3",
            "start_edge_score@5"} <= set(curve.columns)
    assert re.search(r"Verdict: (still changing after step 2 \(|settled by step 2 )",
                     md.read_text())
    assert png.stat().st_size > 0
    # Snapshots of two runs are not one curve.
    other = tmp_path / "other" / "G.pt"
    train_generator(data_path=data_file, out=other, steps=2, seed=1, overrides=SMALL_SETTINGS,
                    device="cpu", progress=False, log_every=2)
    with pytest.raises(ValueError, match="not a snapshot of the same run"):
        warmup_curve([snapshots[0], other], dataset.load(data_file), [5])
