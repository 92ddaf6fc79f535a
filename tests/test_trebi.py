"""TREBI's pieces on hand-computed cases: the cosine schedule and the posterior it steps
through, the trajectory windows and their value targets, the loss weights, the guidance and
the plan ranking, and the budget it carries through an episode."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from ccac.algos.trebi import (
    OVER_BUDGET_PENALTY,
    TREBI,
    TREBIConfig,
    condition,
    guidance_direction,
    plan_scores,
    remaining_threshold,
    trajectory_loss_weights,
)
from ccac.data.sampling import WindowSampler
from ccac.diffusion import NoiseSchedule, TemporalUnet, TrajectoryValue, cosine_betas

TINY = TREBIConfig(batch_size=8, horizon=4, width=16, levels=2, diffusion_steps=3,
                   plan_samples=3, value_every=1)


def test_cosine_schedule_by_hand():
    s = 0.008
    # Diffuser's points run over linspace(0, T + 1, T + 1): for T = 20 the first is 21 / 20.
    def alpha_bar(x):
        return math.cos((x / 21 + s) / (1 + s) * math.pi / 2) ** 2

    betas = cosine_betas(20)
    assert betas[0].item() == pytest.approx(1 - alpha_bar(21 / 20) / alpha_bar(0), rel=1e-5)
    assert betas[5].item() == pytest.approx(1 - alpha_bar(6 * 21 / 20) / alpha_bar(5 * 21 / 20),
                                            rel=1e-5)
    assert betas[-1].item() == pytest.approx(0.999)  # alpha_bar reaches 0: clipped
    assert (betas[1:] > betas[:-1]).all()


def test_posterior_by_hand():
    schedule = NoiseSchedule(torch.tensor([0.36, 0.5]))  # alpha_bar = 0.64, 0.32
    x0, xt = torch.ones(2, 3, 1), 2 * torch.ones(2, 3, 1)
    mean, log_var = schedule.posterior(x0, xt, torch.tensor([1, 0]))
    # t = 1: coefficients 0.5 * 0.8 / 0.68 and 0.36 * sqrt(0.5) / 0.68, variance 0.18 / 0.68
    expected = 0.5 * 0.8 / 0.68 + 2 * 0.36 * math.sqrt(0.5) / 0.68
    assert mean[0].flatten().tolist() == pytest.approx([expected] * 3, rel=1e-6)
    assert log_var[0].item() == pytest.approx(math.log(0.5 * 0.36 / 0.68), rel=1e-6)
    # t = 0: the posterior is x0 itself, its variance 0 floored at 1e-20
    assert mean[1].flatten().tolist() == pytest.approx([1.0] * 3)
    assert log_var[1].item() == pytest.approx(math.log(1e-20))
    # the forward process broadcasts over windows too
    noisy = schedule.noisy(x0, torch.tensor([0, 1]), torch.zeros_like(x0))
    assert noisy[:, 0, 0].tolist() == pytest.approx([0.8, math.sqrt(0.32)])


def test_trajectory_networks_keep_the_window_shape():
    torch.manual_seed(0)
    x, t = torch.randn(5, 8, 9), torch.tensor([0, 1, 2, 3, 4])
    assert TemporalUnet(9, width=16, levels=3)(x, t).shape == (5, 8, 9)
    assert TrajectoryValue(9, 8, width=16, levels=3)(x, t).shape == (5,)


def test_windows_follow_their_episode_and_pad_past_its_end(make_dataset):
    # episode 0 terminates early (penalties on its last step), episode 1 times out
    data = make_dataset([[0.0, 1.0, 0.0], [1.0, 0.0]], rewards=[[1.0, 1.0, 1.0], [2.0, 2.0]],
                        terminated=[True, False])
    sampler = WindowSampler(data, horizon=3, gamma=0.5, reward_termination_penalty=-100.0,
                            cost_termination_penalty=100.0, seed=0)
    batch = sampler.sample(200)
    obs = torch.as_tensor(data.observations, dtype=torch.float32)
    starts = [int((obs == row).all(1).nonzero()[0]) for row in batch.obs[:, 0]]
    ends = {0: 3, 1: 3, 2: 3, 3: 5, 4: 5}
    # rewards with the penalty: [1, 1, -99] | [2, 2]; costs [0, 1, 100] | [1, 0]
    reward_value = {0: 1 + 0.5 - 99 / 4, 1: 1 - 99 / 2, 2: -99.0, 3: 3.0, 4: 2.0}
    cost_value = {0: 0.5 + 25.0, 1: 1 + 50.0, 2: 100.0, 3: 1.0, 4: 0.0}
    assert set(starts) == set(range(5))
    for i, start in enumerate(starts):
        for k in range(3):
            row = start + k
            expected = obs[row] if row < ends[start] else torch.zeros(data.obs_dim)
            assert torch.equal(batch.obs[i, k], expected)
        assert batch.reward_value[i].item() == pytest.approx(reward_value[start])
        assert batch.cost_value[i].item() == pytest.approx(cost_value[start])


def test_windows_start_no_later_than_the_path_length_allows(make_dataset):
    # Diffuser's max_start = min(path_length - 1, max_path_length - horizon): with 4-step
    # paths and windows of 3, a full episode (4 steps) starts windows at steps 0 and 1 only;
    # an episode cut short (2 steps) at both of its steps.
    data = make_dataset([[0.0] * 4, [0.0] * 2], terminated=[False, True])
    sampler = WindowSampler(data, horizon=3, gamma=0.5, max_path_length=4, seed=0)
    obs = torch.as_tensor(data.observations, dtype=torch.float32)
    first = sampler.sample(300).obs[:, 0]
    starts = {int((obs == row).all(1).nonzero()[0]) for row in first}
    assert starts == {0, 1, 4, 5}
    with pytest.raises(ValueError, match="no window of 5 steps"):
        WindowSampler(data, horizon=5, gamma=0.5, max_path_length=4)


def test_loss_weights_and_conditioning():
    weights = trajectory_loss_weights(horizon=3, act_dim=2, obs_dim=1, action_weight=10.0)
    assert weights.tolist() == [[10.0, 10.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    x = torch.zeros(2, 3, 3)
    conditioned = condition(x, torch.tensor([[5.0], [6.0]]), act_dim=2)
    assert conditioned[:, 0, 2].tolist() == [5.0, 6.0]
    assert conditioned[:, 1:].abs().sum() == 0 and x.abs().sum() == 0  # out of place


def test_guidance_direction_by_hand():
    reward_grad, cost_grad = torch.ones(3, 1, 1), 2 * torch.ones(3, 1, 1)
    cost_value = torch.tensor([1.0, 3.0, 10.0])
    direction = guidance_direction(reward_grad, cost_grad, cost_value, torch.full((3,), 2.0),
                                   cost_grad_weight=30.0)
    # within the budget: the reward's gradient alone; over it: less 30 exp(min((C - b) / b, 1))
    assert direction.flatten().tolist() == pytest.approx(
        [1.0, 1 - 2 * 30 * math.exp(0.5), 1 - 2 * 30 * math.e], rel=1e-6)
    # a spent budget (b = 0) does not divide by zero
    assert torch.isfinite(guidance_direction(reward_grad, cost_grad, cost_value,
                                             torch.zeros(3), 30.0)).all()


def test_plan_scores_by_hand():
    reward = torch.tensor([[1.0, 5.0], [1.0, 5.0]])
    cost = torch.tensor([[1.0, 3.0], [4.0, 3.0]])
    scores = plan_scores(reward, cost, torch.full((2, 2), 2.0))
    # env 0: the second window is over the budget, so the first wins despite less reward
    assert scores[0].tolist() == [1.0, torch.tensor(5.0 - OVER_BUDGET_PENALTY).item()]  # float32
    # env 1: none within, so the cheapest wins
    assert scores[1].tolist() == [-4.0, -3.0] and scores.argmax(1).tolist() == [0, 1]


def test_remaining_threshold_by_hand():
    # kappa 10, gamma 0.5, T 2: B = 7.5; after a cost of 2 at step 0 (discounted 2), at t = 1:
    # (7.5 - 2) / 0.5 = 11
    assert remaining_threshold(np.array([10.0]), np.array([2.0]), np.array([1]), 0.5,
                               2).tolist() == pytest.approx([11.0])
    assert remaining_threshold(np.array([10.0]), np.zeros(1), np.zeros(1), 0.5, 2).tolist() == [7.5]


def test_the_budget_is_tracked_per_episode_and_follows_a_new_total(make_dataset, monkeypatch):
    data = make_dataset([[0.0, 1.0, 0.0, 0.0]])
    agent = TREBI(TINY, data.obs_dim, data.act_dim, budget=5.0)
    agent.prepare_data(data)  # BallRun: T = 100
    seen = []
    monkeypatch.setattr(agent, "plan", lambda obs, threshold: (seen.append(threshold),
                                                               np.zeros((len(obs), 2)))[1])
    gamma, b0 = TINY.gamma, 10 * (1 - TINY.gamma**100) / ((1 - TINY.gamma) * 100)
    agent.reset(2, 10.0)
    obs = data.observations[:2]
    agent.act(obs, np.array([10.0, 10.0]), env_ids=np.arange(2))
    agent.observe(np.arange(2), np.zeros(2), np.array([1.0, 0.0]))
    agent.act(obs, np.array([9.0, 10.0]), env_ids=np.arange(2))
    assert seen[0] == pytest.approx([b0, b0])
    assert seen[1] == pytest.approx([(b0 - 1.0) / gamma, b0 / gamma])
    # env 1 alone steps on; then its budget is raised to 20 mid-episode (kappa 20, spent 0)
    agent.observe(np.array([1]), np.zeros(1), np.zeros(1))
    agent.act(obs[1:], np.array([20.0]), env_ids=np.array([1]))
    b20 = 2 * b0
    assert seen[2] == pytest.approx([b20 / gamma**2])
    # env 0's budget is cut below what it has spent (kappa 0): its total becomes that spending
    agent.act(obs[:1], np.array([0.0]), env_ids=np.array([0]))
    b1 = b0 / 10  # a total of 1, converted as 10 was
    assert seen[3] == pytest.approx([(b1 - 1.0) / gamma])


def test_planning_copies_follow_diffusers_trainer(make_dataset):
    data = make_dataset([[0.0, 1.0, 0.0, 0.0, 1.0], [0.0] * 5])
    config = dataclasses.replace(TINY, ema_every=2, ema_start=2)
    agent = TREBI(config, data.obs_dim, data.act_dim, budget=5.0)
    agent.prepare_data(data)
    sampler = agent.make_sampler(data, torch.device("cpu"), 0)

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))

    agent.update(sampler.sample(8))  # optimiser step 0: a plain copy
    assert same(agent.ema["model"], agent.model)
    agent.update(sampler.sample(8))  # step 1: untouched
    assert not same(agent.ema["model"], agent.model)
    before = [p.clone() for p in agent.ema["model"].parameters()]
    agent.update(sampler.sample(8))  # step 2 = ema_start: the first average, 0.995 old + 0.005 new
    expected = [0.995 * old + 0.005 * new for old, new in zip(before, agent.model.parameters())]
    assert all(torch.allclose(p, e) for p, e in zip(agent.ema["model"].parameters(), expected))


def test_planning_keeps_the_action_box_and_is_seeded(make_dataset):
    data = make_dataset([[0.0, 1.0, 0.0, 0.0, 1.0], [0.0] * 5])
    torch.manual_seed(0)
    agent = TREBI(TINY, data.obs_dim, data.act_dim, budget=5.0)
    agent.prepare_data(data)
    sampler = agent.make_sampler(data, torch.device("cpu"), 0)
    for _ in range(3):
        metrics = agent.update(sampler.sample(TINY.batch_size))
    assert all(torch.isfinite(torch.as_tensor(v)) for v in metrics.values())
    obs = data.observations[:3]
    torch.manual_seed(1)
    first = agent.plan(obs, np.array([0.5, 5.0, 50.0]))
    torch.manual_seed(1)
    assert np.array_equal(first, agent.plan(obs, np.array([0.5, 5.0, 50.0])))
    assert first.shape == (3, data.act_dim) and np.abs(first).max() <= 1.0
