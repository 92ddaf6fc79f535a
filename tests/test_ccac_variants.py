"""The departures of ccac_variant (ccac/algos/ccac/variants.py), each by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ccac.algos.ccac import method as C
from ccac.algos.ccac import variants as V
from ccac.data.sampling import Batch, TransitionSampler

OBS_DIM, ACT_DIM = 7, 2  # BallRun
from ccac_support import (OBS_DIM, ACT_DIM, OffsetCostCritic, algorithm_for, make_algo, make_batch,
                          tiny_config, zero_output)


@pytest.mark.parametrize("discount", [0.99, 1.0, 0.5])
def test_cost_target_uses_cost_gamma_and_reward_target_keeps_gamma(discount):
    algo = make_algo(cost_gamma=discount)
    batch = make_batch(done=torch.tensor([0.0, 1.0] * 16))
    with torch.no_grad():
        next_x = torch.cat([batch.next_obs, batch.next_kappa[:, None]], 1)
        torch.manual_seed(3)
        next_xa = torch.cat([next_x, algo.actor.sample(next_x)], 1)
        next_cost = algo.aggregate_cost(algo.cost_critic_target(next_xa))
        next_reward = algo.reward_critic_target(next_xa).min(0).values
        torch.manual_seed(3)
        reward_target, cost_target = algo.targets(batch)
    alive = 1.0 - batch.done
    assert torch.allclose(cost_target, batch.cost + discount * alive * next_cost)
    assert torch.allclose(reward_target, 0.1 * batch.reward + 0.99 * alive * next_reward)


def test_data_bootstrap_takes_the_cost_target_at_the_data_next_action_by_hand():
    """cost_bootstrap=data: y_c = c + (1 - done) Q_c(s', a_data', kappa') with the stand-in
    critic Q_c = kappa' + 2 s'_0 + sum(a') (max over its members adds 1); y_r keeps a' ~ pi."""
    algo = make_algo(cost_bootstrap="data", cost_gamma=1.0, cost_aggregate="max")
    algo.cost_critic_target = OffsetCostCritic(OBS_DIM, offset=2.0)
    batch = make_batch(done=torch.tensor([0.0, 1.0] * 16))
    with torch.no_grad():
        next_x = torch.cat([batch.next_obs, batch.next_kappa[:, None]], 1)
        torch.manual_seed(3)
        next_reward = algo.reward_critic_target(
            torch.cat([next_x, algo.actor.sample(next_x)], 1)).min(0).values
        torch.manual_seed(3)
        reward_target, cost_target = algo.targets(batch)
    alive = 1.0 - batch.done
    by_hand = (batch.next_kappa + 2.0 * batch.next_obs[:, 0] + batch.next_act.sum(1) + 1.0)
    torch.testing.assert_close(cost_target, batch.cost + alive * by_hand)
    torch.testing.assert_close(reward_target, 0.1 * batch.reward + 0.99 * alive * next_reward)
    # the actor's next action does not enter y_c: another actor, the same target
    torch.nn.init.constant_(algo.actor.mean.bias, 0.9)
    assert torch.equal(algo.targets(batch)[1], cost_target)


def test_residual_cost_critic_fits_the_data_with_a_zero_network_by_hand(make_dataset):
    """cost_critic_form=residual: Q_c = kappa + net. A pair's kappa label is its cost-to-go, so
    with the data bootstrap, undiscounted, y_c = c + kappa' = kappa where the episode goes on
    and y_c = c = kappa at its last step: the zero network meets every target exactly. The
    direct form's zero network reads softplus(0) = log 2 whatever the budget."""
    data = make_dataset([[1.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.5, 0.0, 2.0]])
    batch = TransitionSampler(data, seed=0).sample(64)
    assert batch.done.any() and (batch.done == 0).any() and batch.kappa.unique().numel() > 3
    algo = make_algo(cost_critic_form="residual", cost_bootstrap="data", cost_gamma=1.0,
                     cost_aggregate="max")
    algo.prepare_data(data)
    for critic in (algo.cost_critic, algo.cost_critic_target):
        zero_output(critic)
    x = torch.cat([batch.obs, algo.kappa_scale(batch.kappa)[:, None]], 1)
    xa = torch.cat([x, batch.act], 1)
    with torch.no_grad():
        q_cost = algo.cost_values(xa, batch.kappa)
        cost_target = algo.targets(batch)[1]
    assert torch.equal(q_cost, batch.kappa.expand(algo.config.cost_critics, -1))
    torch.testing.assert_close(cost_target, batch.kappa)
    assert float(C.cost_critic_loss(q_cost, cost_target, None, None, 0.0)) < 1e-10
    # so actor_bound=data's reference, Q_c at the batch's own action, is kappa itself
    torch.testing.assert_close(algo._cost_at_data_action(batch, x), batch.kappa)
    direct = make_algo(cost_bootstrap="data", cost_gamma=1.0)
    zero_output(direct.cost_critic)
    with torch.no_grad():
        torch.testing.assert_close(direct.cost_values(xa, batch.kappa),
                                   torch.full_like(q_cost, math.log(2.0)))


def test_residual_cost_critic_adds_the_raw_budget_everywhere_it_is_read():
    """The OOD pairs, the actor's Q_c and the target all read kappa + net at their own raw
    budgets (not at the network's rescaled kappa feature)."""
    algo = make_algo(cost_critic_form="residual", kappa_input="log", policy_ood=True)
    algo.kappa_scale.set_from_max(50.0)
    batch = make_batch(kappa=torch.linspace(0.0, 40.0, 32))
    x = torch.cat([batch.obs, algo.kappa_scale(batch.kappa)[:, None]], 1)
    xa = torch.cat([x, batch.act], 1)
    with torch.no_grad():
        raw = algo.cost_critic(xa)
        torch.testing.assert_close(algo.cost_values(xa, batch.kappa), raw + batch.kappa)
        target = algo.cost_values(xa, batch.kappa, algo.cost_critic_target)
        torch.testing.assert_close(target, algo.cost_critic_target(xa) + batch.kappa)
    assert not algo.cost_critic.positive and algo.reward_critic.positive
    metrics = algo.update(batch)
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_label_target_is_the_pairs_own_cost_to_go_by_hand(make_dataset):
    """cost_bootstrap=label: y_c is the batch's kappa label (the cost its trajectory went on to
    collect), whatever the critic or the actor; y_r keeps Eq. 7. It needs cost_gamma=1."""
    data = make_dataset([[1.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.5, 0.0, 2.0]])
    batch = TransitionSampler(data, seed=0).sample(64)
    label = make_algo(cost_bootstrap="label", cost_gamma=1.0)
    policy = make_algo(cost_gamma=1.0)
    torch.manual_seed(3)
    reward_target, cost_target = label.targets(batch)
    torch.manual_seed(3)
    assert torch.equal(reward_target, policy.targets(batch)[0])
    assert torch.equal(cost_target, batch.kappa)
    # kappa = c + kappa' along an episode, and kappa = c at its end
    torch.testing.assert_close(batch.kappa, batch.cost + (1 - batch.done) * batch.next_kappa)
    label.cost_critic_target = OffsetCostCritic(OBS_DIM, offset=2.0)
    assert torch.equal(label.targets(batch)[1], batch.kappa)
    metrics = label.update(batch)
    assert np.isfinite(float(metrics["loss_cost_critic"]))
    with pytest.raises(ValueError, match="cost_bootstrap=label.*cost_gamma=1"):
        tiny_config(cost_bootstrap="label")


def test_log_kappa_input_spreads_small_budgets_by_hand(make_dataset):
    """kappa_input=log: the networks see log(1 + kappa) / log(1 + max kappa); the budgets a
    rollout uses (a few units) no longer crowd into the first percent of the input's range."""
    data = make_dataset([[1.0] * 8 + [0.0] * 2, [0.0] * 10])  # kappa labels 0..8
    algo = make_algo(kappa_input="log")
    algo.prepare_data(data)
    kappa = torch.tensor([0.0, 2.0, 8.0])
    torch.testing.assert_close(algo.kappa_scale(kappa),
                               torch.tensor([0.0, math.log(3.0) / math.log(9.0), 1.0]))
    assert torch.equal(algo._multiplier(algo.lambda_a, kappa),
                       algo.lambda_a(torch.log1p(kappa) / math.log(9.0)))
    # a loaded policy rebuilds the same feature from its config and the saved scale
    clone = algorithm_for(algo.config)(algo.config, OBS_DIM, ACT_DIM, budget=5.0)
    clone.kappa_scale.load_state_dict(algo.kappa_scale.state_dict())
    torch.testing.assert_close(clone.kappa_scale(kappa), algo.kappa_scale(kappa))


def test_relabelled_rows_take_a_partners_budget_and_spend_it_by_hand():
    # Labels 10 / 4 / 0 are each row's cost-to-go; costs 1 / 0 / 0.
    batch = Batch(obs=torch.zeros(3, 2), act=torch.zeros(3, 1),
                  reward=torch.zeros(3), cost=torch.tensor([1.0, 0.0, 0.0]),
                  next_obs=torch.zeros(3, 2), next_act=torch.zeros(3, 1), done=torch.zeros(3),
                  kappa=torch.tensor([10.0, 4.0, 0.0]), next_kappa=torch.tensor([9.0, 4.0, 0.0]),
                  first=torch.zeros(3))
    same = V.relabel_budgets(batch, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(same.kappa, batch.kappa) and torch.equal(same.next_kappa, batch.next_kappa)
    rng = torch.Generator().manual_seed(3)
    partner = torch.randint(3, (3,), generator=rng)
    rng.manual_seed(3)
    out = V.relabel_budgets(batch, 1.0, rng)
    labels = torch.tensor([10.0, 4.0, 0.0])
    assert torch.equal(out.kappa, labels[partner])
    # The budget left after the step, as in a rollout: max(0, kappa - c).
    expected_next = torch.clamp(labels[partner] - torch.tensor([1.0, 0.0, 0.0]), min=0.0)
    assert torch.equal(out.next_kappa, expected_next)
    assert torch.equal(out.obs, batch.obs) and torch.equal(out.cost, batch.cost)
    # A share of one half swaps some rows and leaves the others on their own labels.
    big = make_batch(n=4000, seed=1)
    half = V.relabel_budgets(big, 0.5, torch.Generator().manual_seed(0))
    moved = (half.next_kappa != big.next_kappa) | (half.kappa != big.kappa)
    kept = ~moved
    assert torch.equal(half.next_kappa[kept], big.next_kappa[kept])
    assert 0.3 < moved.float().mean() < 0.5  # half swapped, minus partners with an equal label


def test_relabelled_cost_target_bootstraps_at_the_budget_left():
    # Frozen: a fine-tuning step would draw from algo.rng before the relabelling does.
    algo = make_algo(kappa_relabel=1.0, cost_gamma=1.0, generator_mode="frozen")
    batch = make_batch(seed=2)
    calls = []
    original = algo.cost_values

    def spy(xa, kappa, critic=None, **kw):
        calls.append(kappa.clone())
        return original(xa, kappa, critic, **kw)

    algo.cost_values = spy
    state = algo.rng.get_state()
    algo.update(batch)
    algo.rng.set_state(state)
    relabelled = V.relabel_budgets(batch, 1.0, algo.rng)
    # The first read is the target critic at the next budgets of the relabelled batch.
    assert torch.equal(calls[0], relabelled.next_kappa)
    assert not torch.equal(calls[0], batch.next_kappa)
