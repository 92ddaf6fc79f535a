"""VOCE's pieces on hand-computed cases: the conservative estimate of each critic, the E-step's
dual and its weights, the M-step's decoupled likelihood, the actor's head, and a resumed
update."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from ccac.algos.voce import (
    DUAL_BOUNDS,
    VOCE,
    CholeskyGaussianActor,
    VOCEConfig,
    action_weights,
    conservative_gap,
    decoupled_likelihood,
    e_step_dual,
    solve_e_step,
)
from ccac.data.sampling import random_batch


def test_conservative_gap_by_hand():
    # act_dim 1: the uniform density on [-1, 1] is 0.5, so a uniform action scores Q + log 2.
    zeros = torch.zeros(1, 1)
    policy = torch.zeros(1, 2)
    # logsumexp([log 2, 0, 0]) = log(2 + 1 + 1); less Q(s, a_data) = 1
    gap = conservative_gap(zeros, policy, policy, torch.ones(1), act_dim=1)
    assert gap.item() == pytest.approx(math.log(4.0) - 1.0)
    # The cost critic's flipped uniform term: -0 + log 0.5, so logsumexp = log(0.5 + 1 + 1)
    gap_cost = conservative_gap(zeros, policy, policy, torch.ones(1), act_dim=1, cost="authors")
    assert gap_cost.item() == pytest.approx(math.log(2.5) - 1.0)
    # CQL of -Q_c: -0 - log 0.5 = log 2 at the uniform action, as for the reward; + Q_c(data)
    gap_negated = conservative_gap(zeros, policy, policy, torch.ones(1), act_dim=1,
                                   cost="negated")
    assert gap_negated.item() == pytest.approx(math.log(4.0) + 1.0)
    # temperature T: T logsumexp(x / T); two states average, log-densities are subtracted
    q_policy = torch.tensor([[2.0, 0.0], [0.0, 0.0]])
    log_prob = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    gap = conservative_gap(torch.zeros(2, 1), q_policy, log_prob, torch.zeros(2), act_dim=2,
                           temperature=2.0)
    # state 0: scores [log 4, 1, 0] / 2; state 1: [log 4, 0, 0] / 2
    first = 2 * math.log(math.exp(math.log(4) / 2) + math.exp(0.5) + 1)
    second = 2 * math.log(math.exp(math.log(4) / 2) + 2)
    assert gap.item() == pytest.approx((first + second) / 2, rel=1e-6)


@pytest.mark.parametrize("cost, uniform_sign, policy_sign", [
    (None, 1, 1), ("authors", -1, 1), ("negated", -1, -1)])
def test_which_values_descending_the_gap_raises(cost, uniform_sign, policy_sign):
    q_uniform = torch.zeros(3, 4, requires_grad=True)
    q_policy = torch.zeros(3, 5, requires_grad=True)
    q_data = torch.zeros(3, requires_grad=True)
    conservative_gap(q_uniform, q_policy, torch.zeros(3, 5), q_data, act_dim=2,
                     cost=cost).backward()
    # A gradient step moves each value against its gradient: a negative gradient raises it.
    assert (torch.sign(q_uniform.grad) == uniform_sign).all()
    assert (torch.sign(q_policy.grad) == policy_sign).all()
    assert (torch.sign(q_data.grad) == (1 if cost == "negated" else -1)).all()


def test_e_step_dual_by_hand():
    q_r, q_c = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    # eta 1, lambda 1: A = [1, -1], max 1, log mean exp([0, -2]) = log((1 + e^-2) / 2)
    value = e_step_dual(np.array([1.0, 1.0]), q_r, q_c, eps=0.1, threshold=0.5)
    assert value == pytest.approx(0.1 + 0.5 + 1.0 + math.log((1 + math.exp(-2)) / 2))
    # eta 0.5, lambda 0: A = [1, 0]: 0.05 + 1 + 0.5 log((1 + e^-2) / 2)
    value = e_step_dual(np.array([0.5, 0.0]), q_r, q_c, eps=0.1, threshold=0.5)
    assert value == pytest.approx(0.05 + 1.0 + 0.5 * math.log((1 + math.exp(-2)) / 2))


def test_e_step_lambda_falls_when_the_constraint_is_slack_and_rises_when_violated():
    rng = np.random.default_rng(0)
    q_r = rng.normal(size=(20, 8))
    # Every action's Q_c below the threshold: lambda goes to its lower bound.
    _, lam = solve_e_step(q_r, np.zeros((20, 8)), (0.1, 0.1), 0.1, threshold=1.0, iterations=10)
    assert lam == pytest.approx(DUAL_BOUNDS[0], abs=1e-5)
    # Every action over it: each unit of lambda lowers the dual by (Q_c - threshold) = 1.
    _, lam = solve_e_step(q_r, np.full((20, 8), 2.0), (0.1, 0.1), 0.1, threshold=1.0,
                          iterations=10)
    assert lam > 1.0


def test_action_weights_by_hand():
    q_r, q_c = torch.tensor([[1.0], [0.0]]), torch.tensor([[0.0], [1.0]])
    weights = action_weights(q_r, q_c, eta=1.0, lam=1.0)  # A = [1, -1]
    assert weights[0, 0].item() == pytest.approx(1 / (1 + math.exp(-2)))
    assert weights.sum(0).tolist() == pytest.approx([1.0])
    # a high temperature flattens them
    assert action_weights(q_r, q_c, eta=1e4, lam=1.0)[:, 0].tolist() == pytest.approx(
        [0.5, 0.5], abs=1e-3)


def test_decoupled_likelihood_by_hand():
    one = torch.ones(1, 1, 1)
    actions, weights = torch.zeros(1, 1, 1), torch.ones(1, 1)
    # new mean 1 with the target scale 2, plus the target mean 0 with the new scale 1, at a = 0
    value = decoupled_likelihood(actions, weights, mean=torch.ones(1, 1), factor=one,
                                 target_mean=torch.zeros(1, 1), target_factor=2 * one)
    expected = (-0.5 * math.log(2 * math.pi * 4) - 1 / 8) + (-0.5 * math.log(2 * math.pi))
    assert value.item() == pytest.approx(expected, rel=1e-6)
    # weights scale each action's term; the mean runs over all (N, K) entries
    actions = torch.zeros(2, 1, 1)
    value = decoupled_likelihood(actions, torch.tensor([[1.0], [0.0]]), torch.zeros(1, 1), one,
                                 torch.zeros(1, 1), one)
    assert value.item() == pytest.approx(-math.log(2 * math.pi) / 2, rel=1e-6)


def test_actor_head_is_a_valid_full_covariance_gaussian_inside_the_box():
    torch.manual_seed(0)
    actor = CholeskyGaussianActor(5, 3, (16, 16))
    mean, factor = actor(100 * torch.randn(64, 5))  # large inputs reach the clamps
    assert mean.abs().max() < 1.0
    assert torch.equal(factor, factor.tril())
    assert (factor.diagonal(dim1=1, dim2=2) >= CholeskyGaussianActor.DIAGONAL_FLOOR).all()
    assert (factor[:, 1, 0] != 0).any()  # off-diagonal entries: a full covariance
    actions, log_prob = actor.sample(torch.randn(4, 5), samples=6)
    assert actions.shape == (24, 3) and log_prob.shape == (4, 6)


def test_update_from_a_restored_state_repeats_the_unbroken_one(make_dataset):
    data = make_dataset([[0, 1, 0, 0], [1, 1, 0]], task="BallRun")  # sets the Q_c threshold
    config = VOCEConfig(batch_size=16, hidden_dim=16, action_samples=4, cql_samples=2,
                        mstep_iterations=2)
    obs_dim, act_dim = data.obs_dim, data.act_dim
    torch.manual_seed(0)
    first = VOCE(config, obs_dim, act_dim, budget=5.0)
    first.prepare_data(data)
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        first.update(random_batch(16, obs_dim, act_dim, generator))
    assert first.eta != config.dual_init  # the dual moved and is part of the state
    second = VOCE(config, obs_dim, act_dim, budget=5.0)
    second.prepare_data(data)
    saved = io.BytesIO()  # through bytes, as a checkpoint: no tensor shared with ``first``
    torch.save(first.state_dict(), saved)
    saved.seek(0)
    second.load_state_dict(torch.load(saved, weights_only=True))
    assert (second.eta, second.lam) == (first.eta, first.lam)
    batch = random_batch(16, obs_dim, act_dim, generator)
    torch.manual_seed(1)
    expected = first.update(batch)
    torch.manual_seed(1)
    got = second.update(batch)
    assert got["eta"] == expected["eta"] and got["lambda"] == expected["lambda"]
    assert torch.equal(got["loss_actor"], expected["loss_actor"])
