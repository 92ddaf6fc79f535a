"""CCAC's update step: its targets and OOD pairs, every option, and the training stage
with a (tiny, real) generator file."""

from __future__ import annotations

import csv
import json
from dataclasses import fields, replace

import numpy as np
import pandas as pd
import pytest
import torch

from ccac import cli
from ccac.algos.ccac import config as settings
from ccac.algos.ccac import method as C
from ccac.algos.base import get_algorithm, load_policy
from ccac.algos.ccac.config import CCACConfig, CCACVariantConfig
from ccac.algos.ccac.method import CCAC
from ccac.algos.ccac.variants import CCACVariant
from ccac.algos.registry import DEFAULT_STEPS
from ccac.config import apply_overrides
from ccac.algos.ccac.generator_file import load_generator
from ccac.train import train

OBS_DIM, ACT_DIM = 7, 2  # BallRun
from ccac_support import (OBS_DIM, ACT_DIM, TINY_GENERATOR, TINY_OVERRIDES, OffsetCostCritic,
                          make_algo, make_batch, tiny_generator)


# ---------------------------------------------------------------------------------------------
# targets and OOD pairs inside the algorithm


@pytest.mark.parametrize("reward_critic", ["bellman", "iql"])
def test_targets_depend_on_next_kappa_not_kappa(reward_critic):
    algo = make_algo(generator=False, ood_source="none", reward_critic=reward_critic)
    batch = make_batch(done=torch.zeros(32))

    def targets(b):
        torch.manual_seed(1)  # the same a' noise for every call
        return algo.targets(b)

    base = targets(batch)
    other_kappa = targets(replace(batch, kappa=batch.kappa + 7.0))
    other_next = targets(replace(batch, next_kappa=batch.next_kappa + 7.0))
    for i in range(2):
        assert torch.equal(base[i], other_kappa[i])
        assert not torch.allclose(base[i], other_next[i])


def test_targets_are_scaled_signals_at_done():
    algo = make_algo(generator=False, ood_source="none")
    batch = make_batch(done=torch.ones(32))
    reward_target, cost_target = algo.targets(batch)
    torch.testing.assert_close(reward_target, 0.1 * batch.reward)
    torch.testing.assert_close(cost_target, batch.cost)
    batch = make_batch(done=torch.zeros(32))
    reward_target, _ = algo.targets(batch)
    assert (reward_target > 0.1 * batch.reward).all()  # softplus critics: Q > 0 bootstrapped


def test_offline_ood_pairs_use_partners_with_larger_kappa():
    batch = make_batch(64)
    rng = torch.Generator().manual_seed(0)
    pairs = C.offline_ood_pairs(batch, rng)
    rng.manual_seed(0)
    partner = torch.randint(64, (64,), generator=rng)
    torch.testing.assert_close(pairs.flagged, batch.kappa[partner] > batch.kappa)
    torch.testing.assert_close(pairs.inputs[:, :OBS_DIM], batch.obs[partner])
    torch.testing.assert_close(pairs.inputs[:, OBS_DIM], batch.kappa)
    torch.testing.assert_close(pairs.inputs[:, OBS_DIM + 1:], batch.act[partner])
    assert 0 < pairs.flagged.sum() < 64


def test_generated_pairs_are_decoded_per_budget_and_flagged_by_the_classifier():
    generator = tiny_generator().freeze()
    batch = make_batch()
    pairs = C.generated_ood_pairs(generator, batch, torch.Generator().manual_seed(0))
    s, a = pairs.inputs[:, :OBS_DIM], pairs.inputs[:, OBS_DIM + 1:]
    torch.testing.assert_close(pairs.inputs[:, OBS_DIM], batch.kappa)
    torch.testing.assert_close(pairs.flagged, generator.ood_probability(s, a, batch.kappa) > 0.5)
    z = torch.randn(32, TINY_GENERATOR.latent_dim,
                    generator=torch.Generator().manual_seed(0)).clamp(-1, 1)
    torch.testing.assert_close(torch.cat([s, a], 1), generator.cvae.decode(z, batch.kappa))


@pytest.mark.parametrize("ood_source", ["cvae", "offline", "both"])
def test_gathered_and_masked_ood_rows_give_the_same_update(ood_source):
    results = []
    for gather in (True, False):
        algo = make_algo(ood_source=ood_source)
        algo.gather_ood = algo.dedupe_kappa = gather
        torch.manual_seed(5)
        metrics = algo.update(make_batch(seed=3))
        results.append((metrics, algo.nets["cost_critic"].state_dict()))
    (m1, w1), (m2, w2) = results
    assert m1.keys() == m2.keys()
    for key in m1:
        torch.testing.assert_close(m1[key], m2[key], rtol=1e-5, atol=1e-6, msg=key)
    for key in w1:
        torch.testing.assert_close(w1[key], w2[key], rtol=1e-5, atol=1e-6)


def test_no_flagged_pair_leaves_lambda_c_to_its_l2_and_the_critic_to_bellman():
    algo = make_algo(ood_source="offline")
    batch = make_batch(kappa=torch.full((32,), 3.0), next_kappa=torch.full((32,), 3.0))
    params = [p.detach().clone() for p in algo.lambda_c.parameters()]
    metrics = algo.update(batch)  # all budgets equal: no partner has a larger kappa
    assert float(metrics["ood_share"]) == 0.0 and float(metrics["ood_q_cost"]) == 0.0
    assert float(metrics["loss_lambda_c"]) == pytest.approx(
        float(C.l2_penalty(params, 0.01)), rel=1e-6)


# ---------------------------------------------------------------------------------------------
# the update step and its options

OPTION_VALUES = [("ood_source", v) for v in settings.OOD_SOURCES] + \
    [("reward_critic", v) for v in settings.REWARD_CRITICS] + \
    [("generator_mode", v) for v in settings.GENERATOR_MODES] + \
    [("multiplier_optimizer", v) for v in settings.MULTIPLIER_OPTIMIZERS] + \
    [("multiplier_loss=log multiplier_optimizer", "shared")] + \
    [("lambda_c", v) for v in settings.LAMBDA_C_KINDS] + [("kappa_input", v) for v in settings.KAPPA_INPUTS] + \
    [("cost_aggregate", v) for v in settings.COST_AGGREGATES] + \
    [("critic_output", v) for v in settings.CRITIC_OUTPUTS] + \
    [("multiplier_loss", v) for v in settings.MULTIPLIER_LOSSES] + \
    [("multiplier_loss=log lambda_c", "scalar")] + \
    [("epsilon", "kappa"), ("epsilon", "30"), ("epsilon_margin", 10.0), ("cost_gamma", 1.0)] + \
    [("policy_ood", True), ("bc_weight", 2.5), ("ood_source=none policy_ood", True)] + \
    [("actor_bound", v) for v in settings.ACTOR_BOUNDS] + [("multiplier_loss=log actor_bound", "data")] + \
    [("epsilon", "data"), ("epsilon=data policy_ood", True)] + \
    [("cost_bootstrap", v) for v in ("policy", "data")] + \
    [("cost_critic_form", v) for v in settings.COST_CRITIC_FORMS] + \
    [("cost_critic_form=residual actor_bound", "data")] + \
    [("kappa_relabel", 1.0), ("cost_bootstrap=data kappa_relabel", 0.5)]
# cost_bootstrap=label needs cost_gamma=1: test_label_target_is_the_pairs_own_cost_to_go_by_hand


@pytest.mark.parametrize("field, value", OPTION_VALUES)
def test_every_option_value_runs_an_update(field, value):
    if " " in field:  # "extra=setting field": a combination of two options
        extra, field = field.split(" ")
        algo = make_algo(**dict([extra.split("=")]), **{field: value})
    else:
        algo = make_algo(**{field: value})
    before = {k: v.clone() for k, v in algo.actor.state_dict().items()}
    metrics = algo.update(make_batch())
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad
               for v in metrics.values())
    assert {"loss_reward_critic", "loss_cost_critic", "loss_actor", "lambda_a",
            "q_reward_pi"} <= metrics.keys()
    if algo.config.ood_source != "none":
        assert {"ood_share", "ood_q_cost", "ood_kappa", "lambda_c", "loss_lambda_c"} \
            <= metrics.keys()
    if field == "reward_critic" and value == "iql":
        assert "loss_value" in metrics
    if field == "generator_mode" and value == "finetune":
        assert "generator_cvae_loss" in metrics and "generator" in algo.nets
    assert any(not torch.equal(before[k], v) for k, v in algo.actor.state_dict().items())


def test_update_changes_targets_by_polyak_only():
    algo = make_algo()
    online = {k: v.clone() for k, v in algo.cost_critic.state_dict().items()}
    target = {k: v.clone() for k, v in algo.cost_critic_target.state_dict().items()}
    algo.update(make_batch())
    for key, value in algo.cost_critic_target.state_dict().items():
        new_online = algo.cost_critic.state_dict()[key]
        assert not torch.equal(new_online, online[key])
        torch.testing.assert_close(value, target[key] + 0.005 * (new_online - target[key]))


def test_frozen_generator_stays_fixed_and_finetuned_one_learns():
    for mode, changes in (("frozen", False), ("finetune", True)):
        algo = make_algo(generator_mode=mode)
        before = {k: v.clone() for k, v in algo.generator.state_dict().items()}
        algo.update(make_batch())
        changed = any(not torch.equal(before[k], v) for k, v in algo.generator.state_dict().items())
        assert changed == changes


def test_config_rejects_bad_values():
    for changes, message in (({"ood_source": "vae"}, "ood_source must be one of"),
                             ({"epsilon": "big"}, "epsilon must be 'kappa', 'data' or a number"),
                             ({"epsilon_margin": float("nan")}, "epsilon_margin must be finite"),
                             ({"cost_gamma": 1.5}, "cost_gamma must be in"),
                             ({"lambda_c": "table"}, "lambda_c must be one of"),
                             ({"actor_bound": "budget"}, "actor_bound must be one of"),
                             ({"cost_bootstrap": "actor"}, "cost_bootstrap must be one of"),
                             ({"reward_critics": 0}, "reward_critics must be positive"),
                             ({"kappa_relabel": 1.5}, "kappa_relabel must be in"),
                             ({"multiplier_optimizer": "one"},
                              "multiplier_optimizer must be one of"),
                             ({"kappa_relabel": 0.5, "ood_source": "offline"},
                              "kappa labels to stay labels"),
                             ({"kappa_relabel": 0.5, "cost_bootstrap": "label",
                               "cost_gamma": 1.0}, "kappa labels to stay labels")):
        with pytest.raises(ValueError, match=message):
            CCACVariantConfig(**changes)
    with pytest.raises(ValueError, match="epsilon must be 'kappa' or a number"):
        CCACConfig(epsilon="data")  # a departure: only the variant measures against the data


def test_a_departure_given_to_the_papers_method_names_the_variant():
    with pytest.raises(ValueError, match="unknown setting 'cost_aggregate'.*ccac_variant"):
        apply_overrides(CCACConfig(), ["cost_aggregate=mean"])
    assert apply_overrides(CCACVariantConfig(), ["cost_aggregate=mean"]).cost_aggregate == "mean"


def test_the_variant_adds_only_departures_and_the_tuned_entry_only_changes_defaults():
    paper = {f.name for f in fields(CCACConfig)}
    variant = {f.name for f in fields(CCACVariantConfig)}
    assert paper < variant and {f.name for f in fields(settings.CCACTunedConfig)} == variant
    # Every departure is off by default: the variant's defaults are the paper's.
    assert {name: getattr(CCACVariantConfig(), name) for name in paper} == \
        {name: getattr(CCACConfig(), name) for name in paper}
    tuned = settings.CCACTunedConfig()
    changed = {name for name in variant
               if getattr(tuned, name) != getattr(CCACVariantConfig(), name)}
    assert changed == {"critic_lr", "generator_mode", "epsilon_margin", "cost_gamma",
                       "kappa_input", "cost_aggregate", "multiplier_loss", "policy_ood",
                       "bc_weight", "cost_bootstrap"}


def test_config_fields_are_plain_override_types():
    for config_class in (CCACConfig, CCACVariantConfig):
        for f in fields(config_class):
            assert isinstance(getattr(config_class(), f.name), (int, float, bool, str))


def test_act_is_deterministic_batched_and_uses_kappa():
    algo = make_algo()
    for _ in range(3):
        algo.update(make_batch())
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    low, high = np.zeros(5, np.float32), np.full(5, 50.0, np.float32)
    actions = algo.act(obs, low)
    assert actions.shape == (5, ACT_DIM) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1) and np.array_equal(actions, algo.act(obs, low))
    assert not np.allclose(actions, algo.act(obs, high))
    assert get_algorithm("ccac") is CCAC and CCAC.budget_adaptive and DEFAULT_STEPS["ccac"] == 200_000
    assert get_algorithm("ccac_variant") is CCACVariant


def test_networks_see_kappa_over_the_data_maximum_and_constraints_raw_kappa(make_dataset):
    data = make_dataset([[1.0] * 8 + [0.0] * 2, [0.0] * 10])  # kappa labels 0..8
    algo = make_algo(kappa_input="normalised")
    algo.prepare_data(data)
    assert algo.kappa_scale.scale.item() == pytest.approx(1 / 8)
    raw = make_algo()
    raw.prepare_data(data)
    assert raw.kappa_scale.scale.item() == 1.0
    # The multiplier networks of the normalised algorithm see kappa / 8 ...
    kappa = torch.tensor([0.0, 4.0, 8.0])
    assert torch.equal(algo._multiplier(algo.lambda_a, kappa), algo.lambda_a(kappa / 8))
    # ... and so do the critics on OOD pairs, while their constraint still uses raw kappa.
    batch = make_batch(kappa=torch.full((32,), 8.0), next_kappa=torch.full((32,), 8.0))
    pairs = algo._ood_pairs(batch)
    assert torch.allclose(pairs.inputs[:, OBS_DIM], torch.ones(32))
    assert torch.equal(pairs.kappa, batch.kappa)
    # No budget ever gives a zero scale (an all-zero-cost dataset keeps kappa as it is).
    flat = make_algo(kappa_input="normalised")
    flat.prepare_data(make_dataset([[0.0] * 10]))
    assert flat.kappa_scale.scale.item() == 1.0


def test_without_generator_the_cvae_source_is_refused_before_training(make_dataset):
    algo = make_algo(generator=False)
    with pytest.raises(C.MissingGeneratorError, match="--generator G.pt"):
        algo.prepare_data(make_dataset([[0.0, 1.0]]))
    make_algo(generator=False, ood_source="offline").prepare_data(make_dataset([[0.0, 1.0]]))
    # Sources without generated pairs ignore a generator (and never fine-tune it).
    assert make_algo(ood_source="none", generator_mode="finetune").generator is None


# ---------------------------------------------------------------------------------------------
# the training stage


@pytest.mark.parametrize("mode", settings.GENERATOR_MODES)
def test_diagnostics_read_the_generator_the_run_finished_with(tmp_path, data_file,
                                                              generator_file, mode):
    from ccac.algos.ccac.diagnostics import run_generator
    out = tmp_path / mode
    algo = train("ccac", data_file, out, steps=5, overrides=TINY_OVERRIDES +
                 [f"generator_mode={mode}"], device="cpu", progress=False,
                 generator=str(generator_file))
    generator = run_generator(out)
    pretrained = load_generator(generator_file).state_dict()
    trained = algo.generator.state_dict()
    for key, value in generator.state_dict().items():
        assert torch.equal(value, trained[key].cpu()), key
    changed = any(not torch.equal(v, pretrained[k]) for k, v in generator.state_dict().items())
    assert changed == (mode == "finetune")
    assert not any(p.requires_grad for p in generator.parameters())


def test_periodic_evaluation_records_ccac_figures_without_changing_training(
        tmp_path, data_file, generator_file):
    common = dict(algo="ccac", data_path=str(data_file), steps=12, seed=2, device="cpu",
                  progress=False, overrides=TINY_OVERRIDES, generator=str(generator_file))
    plain = train(out_dir=str(tmp_path / "plain"), **common)
    evaluated = train(out_dir=str(tmp_path / "evaluated"), eval_every=6, eval_episodes=1,
                      eval_budgets=[3.0, 5.0], **common)
    # The evaluation's own draws leave every training stream alone: the same weights, the
    # fine-tuned generator's included, so a curve's checkpoint at step N is an N-step run.
    for name, state in plain.state_dict()["nets"].items():
        for key, value in state.items():
            assert torch.equal(value, evaluated.state_dict()["nets"][name][key]), (name, key)
    log = pd.read_csv(tmp_path / "evaluated" / "eval_log.csv")
    assert log["step"].tolist() == [6, 6, 12, 12]
    figures = ["lambda_c", "lambda_a", "q_cost_start_pi", "ood_share",
               "q_cost_data", "mc_cost_data", "q_reward_data", "mc_reward_data"]
    assert log[figures].notna().all().all()
    # ood_q_cost is NaN at a budget where no pair is flagged. This data's trajectories within
    # a budget share one reward return: no range to normalise by, so NaN.
    assert log["reward_norm"].isna().all() and log["cost_norm"].notna().all()
    # lambda_a at each budget is the multiplier network's value there.
    for budget in (3.0, 5.0):
        kappa = evaluated.kappa_scale(torch.tensor([budget]))
        assert log.loc[(log["step"] == 12) & (log["budget"] == budget), "lambda_a"].item() \
            == pytest.approx(evaluated.lambda_a(kappa)[0].detach().item(), rel=1e-6)


def test_train_ccac_writes_run_dir_and_loads_without_generator(tmp_path, data_file,
                                                               generator_file):
    out = tmp_path / "run"
    algo = train("ccac", data_file, out, steps=30, seed=1, overrides=TINY_OVERRIDES,
                 device="cpu", progress=False, log_every=10, generator=str(generator_file))
    assert {p.name for p in out.iterdir()} == {"policy.pt", "config.json", "train_log.csv",
                                               "train.log"}
    config = json.loads((out / "config.json").read_text())
    assert config["algorithm"] == "ccac" and config["generator"] == str(generator_file)
    assert config["budget_adaptive"] and config["config"]["ood_source"] == "cvae"
    with open(out / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [10, 20, 30]
    assert {"loss_cost_critic", "ood_share", "ood_q_cost", "lambda_c", "lambda_a"} <= rows[0].keys()
    generator_file.unlink()  # acting needs no generator
    loaded = load_policy(out)
    assert isinstance(loaded, CCAC) and loaded.generator is None
    obs = np.random.default_rng(0).normal(size=(10, OBS_DIM)).astype(np.float32)
    kappa = np.linspace(0, 10, 10).astype(np.float32)
    assert np.array_equal(algo.act(obs, kappa), loaded.act(obs, kappa))


def test_cli_train_ccac_with_generator_and_its_errors(tmp_path, data_file, generator_file,
                                                      capsys):
    argv = ["train", "--algo", "ccac", "--data", str(data_file), "--steps", "5", "--quiet"] + \
        [arg for o in TINY_OVERRIDES for arg in ("--set", o)]
    assert cli.main(argv + ["--out", str(tmp_path / "a"), "--generator", str(generator_file)]) == 0
    assert (tmp_path / "a" / "policy.pt").exists()
    assert cli.main(argv + ["--out", str(tmp_path / "b")]) == 2  # cvae source, no generator
    assert cli.main(argv + ["--out", str(tmp_path / "c"), "--set", "ood_source=offline"]) == 0
    assert cli.main(["train", "--algo", "bc_safe", "--data", str(data_file), "--out",
                     str(tmp_path / "d"), "--steps", "5", "--quiet",
                     "--generator", str(generator_file)]) == 2
    assert cli.main(argv + ["--out", str(tmp_path / "e"), "--generator",
                            str(tmp_path / "missing.pt")]) == 2
    err = capsys.readouterr().err
    assert "needs a generator" in err and "does not use a generator" in err
    assert "missing.pt" in err


def test_resumed_finetune_run_equals_uninterrupted_run(tmp_path, data_file, generator_file,
                                                       monkeypatch):
    kwargs = {"algo": "ccac", "data_path": data_file, "steps": 24, "seed": 0, "device": "cpu",
              "overrides": TINY_OVERRIDES + ["generator_mode=finetune", "ood_source=both"],
              "progress": False, "log_every": 8, "checkpoint_every": 10,
              "generator": str(generator_file)}
    train(out_dir=tmp_path / "whole", **kwargs)
    original = CCAC.update
    calls = {"n": 0}

    def dying(self, batch):
        calls["n"] += 1
        if calls["n"] == 15:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(CCAC, "update", dying)
    with pytest.raises(KeyboardInterrupt):
        train(out_dir=tmp_path / "broken", **kwargs)
    monkeypatch.setattr(CCAC, "update", original)
    train(out_dir=tmp_path / "broken", **kwargs)
    whole = torch.load(tmp_path / "whole" / "policy.pt", weights_only=True)["nets"]
    resumed = torch.load(tmp_path / "broken" / "policy.pt", weights_only=True)["nets"]
    for net in ("actor", "cost_critic", "lambda_c", "generator"):
        for key in whole[net]:
            assert torch.equal(whole[net][key], resumed[net][key]), (net, key)


@pytest.mark.parametrize("aggregate", settings.COST_AGGREGATES)
def test_cost_targets_and_actor_take_the_configured_member_aggregate(aggregate):
    algo = make_algo(cost_aggregate=aggregate)
    q = torch.tensor([[1.0, 5.0], [3.0, 2.0], [2.0, 4.0], [0.5, 6.0]])  # 4 members, 2 rows
    expected = {"min": torch.tensor([0.5, 2.0]), "mean": torch.tensor([1.625, 4.25]),
                "max": torch.tensor([3.0, 6.0])}[aggregate]
    assert torch.equal(algo.aggregate_cost(q), expected)
    batch = make_batch(done=torch.zeros(32))
    with torch.no_grad():
        next_x = torch.cat([batch.next_obs, batch.next_kappa[:, None]], 1)
        torch.manual_seed(7)
        members = algo.cost_critic_target(torch.cat([next_x, algo.actor.sample(next_x)], 1))
        torch.manual_seed(7)
        _, cost_target = algo.targets(batch)
    assert torch.allclose(cost_target, batch.cost + 0.99 * algo.aggregate_cost(members))


@pytest.mark.parametrize("aggregate, extra", [("min", 0.0), ("mean", 0.5), ("max", 1.0)])
def test_actor_bound_is_kappa_or_the_critic_at_the_data_action_by_hand(aggregate, extra):
    batch = make_batch()
    x = torch.cat([batch.obs, batch.kappa[:, None]], dim=1)  # raw kappa input (the default)
    algo = make_algo(cost_aggregate=aggregate)
    assert torch.equal(algo.actor_cost_bound(batch, x), batch.kappa)
    algo = make_algo(cost_aggregate=aggregate, actor_bound="data")
    algo.cost_critic = OffsetCostCritic(OBS_DIM, offset=3.0)
    expected = batch.kappa + 3.0 * batch.obs[:, 0] + batch.act.sum(1) + extra
    torch.testing.assert_close(algo.actor_cost_bound(batch, x), expected)
    metrics = algo._actor_step(batch, x)
    torch.testing.assert_close(metrics["actor_bound"], expected.mean())


def test_data_bound_cancels_an_offset_the_kappa_bound_cannot_meet():
    """The gap bound - Q_c(s, a~) at one fixed a~: a +100 state offset makes it about -100 for
    every row under the kappa bound (no action is feasible); under the data bound the gap is
    sum(a) - sum(a~) whatever the offset."""
    batch = make_batch()
    batch = replace(batch, obs=torch.cat([torch.ones(len(batch), 1), batch.obs[:, 1:]], 1))
    x = torch.cat([batch.obs, batch.kappa[:, None]], dim=1)  # s_0 = 1: offset per row = offset
    act_pi = torch.zeros_like(batch.act)
    gaps = {}
    for bound in settings.ACTOR_BOUNDS:
        for offset in (0.0, 100.0):
            algo = make_algo(actor_bound=bound)
            algo.cost_critic = OffsetCostCritic(OBS_DIM, offset)
            q_pi = algo.aggregate_cost(algo.cost_critic(torch.cat([x, act_pi], 1)))
            gaps[bound, offset] = algo.actor_cost_bound(batch, x) - q_pi
    torch.testing.assert_close(gaps["kappa", 0.0], torch.zeros(len(batch)))
    torch.testing.assert_close(gaps["kappa", 100.0], torch.full((len(batch),), -100.0))
    torch.testing.assert_close(gaps["data", 0.0], batch.act.sum(1))
    torch.testing.assert_close(gaps["data", 100.0], batch.act.sum(1))
