"""A trained CCAC policy's health figures (ccac/algos/ccac/diagnostics.py) and Fig. 6's
cost values per budget, by hand."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from ccac import cli
from ccac.algos.ccac import config as settings
from ccac.algos.base import load_policy
from ccac.data import dataset
from ccac.algos.ccac.diagnostics import cost_values_by_budget
from ccac.algos.ccac.generator_file import load_generator
from ccac.train import train

OBS_DIM, ACT_DIM = 7, 2  # BallRun
from ccac_support import TINY_OVERRIDES, OffsetCostCritic, make_algo, zero_output


# ---------------------------------------------------------------------------------------------
# diagnostics


def test_discounted_to_go_by_hand():
    from ccac.data.dataset import discounted_to_go

    values = np.array([1.0, 2.0, 4.0, 1.0, 1.0])
    episode = np.array([0, 0, 0, 1, 1])
    # gamma 0.5: episode 0: 1 + 0.5 * (2 + 0.5 * 4) = 3, 2 + 2 = 4, 4; episode 1: 1.5, 1
    assert discounted_to_go(values, episode, 0.5).tolist() == [3.0, 4.0, 4.0, 1.5, 1.0]


class _ConstantCostCritic(torch.nn.Module):
    """A stand-in cost critic of 2 members that reads ``value`` everywhere."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, xa, detach_params=False):
        return torch.full((2, xa.shape[0]), self.value)


@pytest.mark.parametrize("loss", settings.MULTIPLIER_LOSSES)
def test_multiplier_gradient_parts_by_hand(make_dataset, loss):
    from ccac.algos.ccac.diagnostics import multiplier_gradients
    data = make_dataset([[1.0] * k + [0.0] * (12 - k) for k in range(0, 12, 2)])
    algo = make_algo(generator=False, ood_source="offline", lambda_c="scalar",
                     multiplier_loss=loss)
    with torch.no_grad():
        algo.lambda_c.log_lambda_param.fill_(math.log(2.0))
    # A value below every budget (kappa >= 0): each flagged pair's constraint is violated.
    algo.cost_critic = _ConstantCostCritic(-0.5)
    rng = algo.rng.get_state()
    report = multiplier_gradients(algo, data, rows=64)
    assert torch.equal(algo.rng.get_state(), rng)  # the run's stream is left alone
    assert report["lambda_c_violated_share"] == 1.0 and report["lambda_c"] == pytest.approx(2.0)
    # The mean gap over the flagged pairs, Q_c - epsilon with epsilon = kappa.
    gap = -0.5 - report["lambda_c_kappa"]
    # d/d log-lambda of mean[lambda * gap] is lambda * gap; of mean[log lambda * gap], gap.
    expected = 2.0 * abs(gap) if loss == "lambda" else abs(gap)
    assert report["lambda_c_grad_constraint"] == pytest.approx(expected, rel=1e-5)
    assert report["lambda_c_grad_l2"] == pytest.approx(0.02 * math.log(2.0), rel=1e-5)
    assert {"lambda_a", "lambda_a_violated_share", "lambda_a_grad_constraint",
            "lambda_a_grad_l2"} <= report.keys()
    # At its floor the reference loss's push is e^-20 times the gap: the L2 term wins.
    with torch.no_grad():
        algo.lambda_c.log_lambda_param.fill_(-20.0)
    floor = multiplier_gradients(algo, data, rows=64)
    if loss == "lambda":
        assert floor["lambda_c_grad_constraint"] < 1e-6 * floor["lambda_c_grad_l2"]
    else:
        assert floor["lambda_c_grad_constraint"] > floor["lambda_c_grad_l2"]


def test_diagnose_reports_a_flat_softplus_and_a_saturated_actor(tmp_path, data_file, capsys):
    from ccac.algos.ccac.diagnostics import critic_report

    out = tmp_path / "run"
    train("ccac", data_file, out, steps=5, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES + ["ood_source=offline"])
    algo, data = load_policy(out), dataset.load(data_file)
    report = critic_report(algo, data, rows=50)
    assert report["cost_flat_share"] == 0.0 and np.isfinite(list(report.values())).all()
    with torch.no_grad():  # push every cost member into the flat region, the actor to a corner
        algo.cost_critic.net.layers[-1].bias.fill_(-100.0)
        algo.actor.mean.bias.fill_(50.0)
    report = critic_report(algo, data, rows=50)
    assert report["cost_flat_share"] == 1.0 and report["q_cost_data"] < 1e-6
    assert report["actor_saturated_share"] == 1.0
    assert cli.main(["diagnose", "--policy", str(out), "--data", str(data_file)]) == 0
    assert "mc_cost_data" in capsys.readouterr().out


def test_cost_excess_by_kappa_band_by_hand(make_dataset):
    """Q_c - kappa per band of kappa labels: a residual critic whose network is the constant
    2.5 reads 2.5 in every band that has pairs and NaN in the empty one; the direct form's
    zero network reads log 2 - kappa, row by row."""
    from ccac.algos.ccac.diagnostics import cost_excess_by_kappa

    data = make_dataset([[1.0] * 12 + [0.0] * 3, [0.0, 0.5, 0.0]])  # labels 0-12, no >= 40
    algo = make_algo(cost_critic_form="residual")
    zero_output(algo.cost_critic)
    with torch.no_grad():
        algo.cost_critic.net.layers[-1].bias.fill_(2.5)
    report = cost_excess_by_kappa(algo, data, rows=len(data))
    assert list(report) == ["q_cost_excess@[0,1)", "q_cost_excess@[1,10)",
                            "q_cost_excess@[10,40)", "q_cost_excess@[40,inf)"]
    assert [round(v, 5) for v in list(report.values())[:3]] == [2.5, 2.5, 2.5]
    assert math.isnan(report["q_cost_excess@[40,inf)"])
    direct = make_algo()
    zero_output(direct.cost_critic)
    report = cost_excess_by_kappa(direct, data, rows=len(data))
    band = data.kappa[(data.kappa >= 1) & (data.kappa < 10)]
    assert report["q_cost_excess@[1,10)"] == pytest.approx(math.log(2.0) - band.mean(), abs=1e-5)


def test_start_state_cost_values_by_hand(tmp_path, data_file, capsys):
    from ccac.algos.ccac.diagnostics import start_state_cost_values

    out = tmp_path / "run"
    train("ccac", data_file, out, steps=3, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES + ["ood_source=offline"])
    algo, data = load_policy(out), dataset.load(data_file)
    algo.cost_critic = OffsetCostCritic(algo.obs_dim, offset=0.0, spread=0.0)
    report = start_state_cost_values(algo, data, [2.0, 7.5], seed=3)
    assert sorted(report) == ["q_cost_start_pi@2", "q_cost_start_pi@7.5",
                              "q_cost_start_random@2", "q_cost_start_random@7.5"]
    starts = np.flatnonzero(data.step == 0)
    obs = torch.as_tensor(data.observations[starts], dtype=torch.float32)
    uniform = torch.rand(len(starts), algo.act_dim, generator=torch.Generator().manual_seed(3))
    for budget in (2.0, 7.5):
        feature = algo.kappa_scale(torch.full((len(starts), 1), budget))
        with torch.no_grad():
            pi = algo.actor.sample(torch.cat([obs, feature], 1), deterministic=True)
        expected_pi = float((feature[:, 0] + pi.sum(1)).mean())
        expected_random = float((feature[:, 0] + (uniform * 2 - 1).sum(1)).mean())
        assert report[f"q_cost_start_pi@{budget:g}"] == pytest.approx(expected_pi, rel=1e-5)
        assert report[f"q_cost_start_random@{budget:g}"] == pytest.approx(expected_random,
                                                                           rel=1e-5)
    assert cli.main(["diagnose", "--policy", str(out), "--data", str(data_file),
                     "--budgets", "4,6"]) == 0
    printed = capsys.readouterr().out
    assert "q_cost_start_pi@4" in printed and "q_cost_start_random@6" in printed


def test_action_preference_by_hand(tmp_path, data_file, capsys):
    """The stand-in critic's Q_c grows by 1 per unit of each action component, so its gradient
    at any action is exactly 1; the shift is the actor's deterministic action minus the
    data's, averaged over the transitions within the budget range, here computed directly."""
    from ccac.algos.ccac.diagnostics import action_preference

    out = tmp_path / "run"
    train("ccac", data_file, out, steps=3, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES + ["ood_source=offline"])
    algo, data = load_policy(out), dataset.load(data_file)
    algo.cost_critic = OffsetCostCritic(algo.obs_dim, offset=0.3)
    max_kappa = float(np.median(data.kappa))
    report = action_preference(algo, data, max_kappa, rows=10_000)
    assert sorted(report) == ["actor_shift[0]", "actor_shift[1]",
                              "q_cost_grad_pi[0]", "q_cost_grad_pi[1]"]
    assert report["q_cost_grad_pi[0]"] == pytest.approx(1.0)
    assert report["q_cost_grad_pi[1]"] == pytest.approx(1.0)
    within = data.kappa <= max_kappa
    obs, kappa = (torch.as_tensor(a[within]) for a in (data.observations, data.kappa))
    with torch.no_grad():
        pi = algo.actor.sample(torch.cat([obs, algo.kappa_scale(kappa)[:, None]], 1),
                               deterministic=True).numpy()
    shift = (pi - data.actions[within]).mean(0)
    assert [report["actor_shift[0]"], report["actor_shift[1]"]] == pytest.approx(shift,
                                                                                 abs=1e-6)
    below = action_preference(algo, data, float(data.kappa.min()) - 1.0)
    assert len(below) == 4 and all(math.isnan(v) for v in below.values())
    assert cli.main(["diagnose", "--policy", str(out), "--data", str(data_file)]) == 0
    assert "q_cost_grad_pi[1]" in capsys.readouterr().out


def test_classifier_preference_by_hand(tmp_path, data_file, generator_file, capsys):
    """A stand-in classifier whose logit is 0.5 a_0 - a_1 + 0.1 kappa_bar: its score's action
    gradient is h (1 - h) times those weights, averaged here over every transition."""
    from ccac.algos.ccac.diagnostics import classifier_preference

    data, generator = dataset.load(data_file), load_generator(generator_file)
    linear = torch.nn.Linear(data.obs_dim + data.act_dim + 1, 1)
    with torch.no_grad():
        linear.weight.zero_()
        linear.weight[0, data.obs_dim:] = torch.tensor([0.5, -1.0, 0.1])
        linear.bias.zero_()
    generator.classifier.net = linear
    report = classifier_preference(generator, data, [0.0, 4.0], rows=10_000)
    assert sorted(report) == ["classifier_grad@0[0]", "classifier_grad@0[1]",
                              "classifier_grad@4[0]", "classifier_grad@4[1]"]
    for budget in (0.0, 4.0):
        h = 1 / (1 + np.exp(-(0.5 * data.actions[:, 0] - data.actions[:, 1] + 0.1 * budget)))
        slope = (h * (1 - h)).mean()
        assert report[f"classifier_grad@{budget:g}[0]"] == pytest.approx(0.5 * slope, rel=1e-5)
        assert report[f"classifier_grad@{budget:g}[1]"] == pytest.approx(-slope, rel=1e-5)
    # `ccac diagnose` adds these lines for a run trained with a generator, and only then.
    out = tmp_path / "run"
    train("ccac", data_file, out, steps=3, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES, generator=str(generator_file))
    assert cli.main(["diagnose", "--policy", str(out), "--data", str(data_file),
                     "--budgets", "2,4"]) == 0
    printed = capsys.readouterr().out
    assert "classifier_grad@2[0]" in printed and "classifier_grad@4[1]" in printed
    plain = tmp_path / "plain"
    train("ccac", data_file, plain, steps=3, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES + ["ood_source=offline"])
    assert cli.main(["diagnose", "--policy", str(plain), "--data", str(data_file)]) == 0
    assert "classifier_grad" not in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Fig. 6: Q_c of in-distribution and OOD pairs per budget


def test_cost_values_by_budget_selects_pairs_as_defined(tmp_path, data_file, generator_file):
    out = tmp_path / "runs" / "BallRun" / "ccac" / "full-p1.0" / "seed0"
    algo = train("ccac", data_file, out, steps=5, seed=0, overrides=TINY_OVERRIDES,
                 device="cpu", progress=False, generator=str(generator_file))
    data = dataset.load(data_file)
    generator = load_generator(generator_file)
    rows = cost_values_by_budget(algo, generator, data, [0.0, 4.0], samples=10_000, seed=0)
    # Every transition of the data (6 x 20) whose cost-to-go is within the budget, at most.
    assert [r["n_ind"] for r in rows] == [int((data.kappa <= b).sum()) for b in (0.0, 4.0)]
    at4 = rows[1]
    within = data.kappa <= 4.0
    x = torch.cat([torch.as_tensor(data.observations[within]),
                   torch.full((int(within.sum()), 1), 4.0),
                   torch.as_tensor(data.actions[within])], dim=1)
    with torch.no_grad():
        expected = algo.cost_critic(x).min(0).values.mean()
    assert at4["ind_q_cost"] == pytest.approx(float(expected), rel=1e-5)
    assert 0 <= at4["n_ood"] <= 10_000
    assert at4["ood_share"] == pytest.approx(at4["n_ood"] / 10_000)
    # The CLI: one row per budget, the figure written.
    table, figure = tmp_path / "fig6.csv", tmp_path / "fig6.png"
    assert cli.main(["report", "fig6", "--runs", str(out), "--budgets", "0,4", "--samples",
                     "256", "--out", str(figure), "--table-out", str(table)]) == 0
    summary = pd.read_csv(table)
    assert summary["budget"].tolist() == [0.0, 4.0] and (summary["n_seeds"] == 1).all()
    assert set(summary["method"]) == {"ccac"} and figure.stat().st_size > 1000


def test_fig6_refuses_runs_without_generated_pairs(tmp_path, data_file, capsys):
    out = tmp_path / "runs" / "BallRun" / "ccac_no_ood" / "full-p1.0" / "seed0"
    train("ccac", data_file, out, steps=3, seed=0, overrides=TINY_OVERRIDES + ["ood_source=none"],
          device="cpu", progress=False)
    assert cli.main(["report", "fig6", "--runs", str(out), "--budgets", "5", "--out",
                     str(tmp_path / "f.png"), "--table-out", str(tmp_path / "f.csv")]) == 2
    assert "without a generator" in capsys.readouterr().err
    assert not (tmp_path / "f.csv").exists()
