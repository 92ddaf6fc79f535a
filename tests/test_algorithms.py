"""Every registered algorithm trains, saves, loads and acts; the baselines' shared pieces by hand."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from ccac.algos.base import ALGORITHMS, get_algorithm, load_policy
from ccac.algos.bear_lag import gaussian_mmd
from ccac.algos.cdt import (
    ReturnFrontier,
    cost_sample_weights,
    gaussian_action_loss,
    grid_filter,
    nearest_cheaper,
    osrl_augmentation,
    pareto_frontier,
)
from ccac.algos.coptidice import nu_loss, soft_chi2, soft_chi2_ratio, tilted_weights
from ccac.algos.cpq import ood_cost_value, ood_mask, safe_mask
from ccac.algos.cql_saute import cql_penalty
from ccac.algos.lagrangian import (
    PIDLagrangian,
    SoftClippedLagrangianConfig,
    actor_values,
    group_minima,
    q_threshold,
    soft_clipped,
    soft_clipped_targets,
)
from ccac.data.sampling import RelabelledEpisodes, SequenceSampler, random_batch
from ccac.nets import dual_step
from ccac.rollout import run_episodes
from ccac.train import train
from conftest import TINY_SETTINGS as TINY

OBS_DIM, ACT_DIM = 7, 2  # BallRun

# TINY: small networks so each algorithm trains in a moment (conftest.py); CCAC takes its OOD
# pairs from the batch there, so it needs no generator file (tests/test_ccac_method.py covers that path).


class Recorder:
    """A policy wrapper that keeps every batch of actions it hands to the environments."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []
        self.stateful = getattr(policy, "stateful", False)  # pass CDT's history hooks through

    def reset(self, n, budget):
        self.policy.reset(n, budget)

    def observe(self, env_ids, rewards, costs):
        self.policy.observe(env_ids, rewards, costs)

    def act(self, obs, kappa, **kwargs):
        actions = self.policy.act(obs, kappa, **kwargs)
        self.actions.append(np.asarray(actions))
        return actions


def test_every_algorithm_has_tiny_settings_here():
    assert set(TINY) == set(ALGORITHMS)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_algorithm_trains_saves_loads_and_rolls_out(name, tmp_path, data_file):
    out = tmp_path / name
    algo = train(name, data_file, out, steps=6, seed=0, overrides=["batch_size=32", *TINY[name]],
                 device="cpu", progress=False, log_every=3)
    rows = (out / "train_log.csv").read_text().splitlines()
    assert len(rows) == 3 and all("nan" not in row.lower() for row in rows[1:])
    loaded = load_policy(out)
    assert type(loaded) is get_algorithm(name) and loaded.budget == algo.budget
    obs = np.random.default_rng(0).normal(size=(8, OBS_DIM)).astype(np.float32)
    kappa = np.linspace(0, 10, 8).astype(np.float32)
    torch.manual_seed(0)  # BCQ-Lag draws its proposals from the VAE's prior
    before = algo.act(obs, kappa)
    torch.manual_seed(0)
    assert np.array_equal(before, loaded.act(obs, kappa))

    recorder = Recorder(loaded)
    episodes = run_episodes(recorder, "BallRun", budgets=[5.0], episodes=2, seed=0)
    again = run_episodes(loaded, "BallRun", budgets=[5.0], episodes=2, seed=0)
    pd.testing.assert_frame_equal(episodes, again)  # seeded: sampling policies included
    assert len(episodes) == 2 and np.isfinite(episodes["reward_return"]).all()
    actions = np.concatenate(recorder.actions)
    assert actions.shape == (200, ACT_DIM)  # 2 episodes of BallRun's 100 steps
    assert np.isfinite(actions).all() and np.abs(actions).max() <= 1.0


# Conversions an update may make without waiting for a device: torch's optimisers read their
# step counters, CPU tensors even in a GPU run; VOCE solves its E-step's dual with SciPy on the
# host, as its authors do (its docstring says so).
HOST_SIDE_READS = {("torch/optim/optimizer.py", "_get_value"), ("ccac/algos/voce.py", "update")}
READ_BACKS = ("__float__", "__int__", "__bool__", "__index__", "item", "tolist", "numpy")


def record_read_backs(monkeypatch) -> list[tuple[str, str, str]]:
    """Patch every way a tensor's value reaches Python; return the list each call is noted in,
    as (method, caller's file, caller's function)."""
    import traceback

    calls = []
    for method in READ_BACKS:
        original = getattr(torch.Tensor, method)

        def noted(self, *args, __original=original, __method=method, **kwargs):
            caller = traceback.extract_stack(limit=2)[0]
            where = caller.filename.replace("\\", "/")
            where = where[where.rfind("ccac/"):] if "/ccac/" in where else where
            where = where[where.rfind("torch/"):] if "site-packages/torch/" in where else where
            calls.append((__method, where, caller.name))
            return __original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, method, noted)
    return calls


def trained_agent(name, data_file, steps=2, device=torch.device("cpu")):
    """A tiny agent of ``name`` after ``steps`` updates on ``data_file``, with its sampler."""
    from ccac.config import apply_overrides
    from ccac.data import dataset

    cls = get_algorithm(name)
    config = apply_overrides(cls.Config(), ["batch_size=16", *TINY[name]])
    torch.manual_seed(0)
    agent = cls(config, OBS_DIM, ACT_DIM, 5.0, device)
    sampler = agent.make_sampler(agent.prepare_data(dataset.load(data_file)), device, 0)
    for _ in range(steps):
        agent.update(sampler.sample(16))
    return agent, sampler


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_an_update_returns_tensors_and_reads_nothing_back(name, data_file, monkeypatch):
    """No host synchronisation per update on a GPU: the metrics stay tensors (the loop converts
    them at its log steps only), and nothing in the step reads a tensor's value into Python.
    On this CPU a read-back costs nothing, so it is caught by patching every way one happens."""
    agent, sampler = trained_agent(name, data_file)
    batch = sampler.sample(16)
    calls = record_read_backs(monkeypatch)
    metrics = agent.update(batch)
    monkeypatch.undo()
    assert metrics
    for key, value in metrics.items():
        assert isinstance(value, torch.Tensor) and value.numel() == 1, (key, value)
        assert not value.requires_grad, key
    assert [call for call in calls if call[1:] not in HOST_SIDE_READS] == []


def test_the_training_loop_reads_metrics_back_only_at_its_log_steps(data_file, tmp_path,
                                                                    monkeypatch):
    calls = record_read_backs(monkeypatch)
    train("bcq_lag", data_file, tmp_path / "run", steps=12, seed=0,
          overrides=["batch_size=16", *TINY["bcq_lag"]], device="cpu", progress=False,
          log_every=6)
    monkeypatch.undo()
    rows = pd.read_csv(tmp_path / "run" / "train_log.csv")
    metrics = [column for column in rows.columns if column not in ("step", "time_s")]
    in_loop = [call for call in calls if call[1] == "ccac/runtime.py"]
    # One conversion per metric and log row (2 rows of 6 steps), not one per step.
    assert len(rows) == 2 and len(in_loop) == 2 * len(metrics), in_loop


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", sorted(set(ALGORITHMS) - {"voce"}))
def test_a_cuda_update_never_synchronises(name, data_file):
    """Where a GPU exists: torch's own sync check, set to fail on any synchronising call."""
    agent, sampler = trained_agent(name, data_file, steps=1,  # the first step sets up lazily
                                   device=torch.device("cuda"))
    batch = sampler.sample(16)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        agent.update(batch)
    finally:
        torch.cuda.set_sync_debug_mode("default")


# ---------------------------------------------------------------------------------------------
# shared pieces of the Lagrangian baselines


def test_q_threshold_by_hand():
    # kappa (1 - gamma^T) / ((1 - gamma) T) with kappa 10, gamma 0.5, T 2: 10 * 0.75 / 1 = 7.5
    assert q_threshold(10.0, 0.5, 2) == pytest.approx(7.5)
    # gamma -> 1 spends kappa / T per step, undiscounted: the threshold is kappa itself
    assert q_threshold(10.0, 1.0, 100) == 10.0
    assert q_threshold(5.0, 0.99, 100) == pytest.approx(5.0 * (1 - 0.99**100) / (0.01 * 100))
    with pytest.raises(ValueError, match="horizon"):
        q_threshold(5.0, 0.99, 0)


@pytest.mark.parametrize("rectified_p", [True, False])
def test_pid_lagrangian_by_hand(rectified_p):
    pid = PIDLagrangian(kp=1.0, ki=0.1, kd=10.0, rectified_p=rectified_p)
    # violation 2: I = 2, derivative max(0, 2 - 0) = 2 -> 1*2 + 0.1*2 + 10*2 = 22.2
    assert pid.update(2.0) == pytest.approx(22.2)
    # violation 1: I = 3, derivative max(0, 1 - 2) = 0 -> 1 + 0.3 = 1.3
    assert pid.update(1.0) == pytest.approx(1.3)
    # satisfied by 5: I = max(0, 3 - 5) = 0, P = -5 (or 0 rectified) -> 0 either way
    assert pid.update(-5.0) == 0.0 and pid.integral == 0.0
    restored = PIDLagrangian(kp=1.0, ki=0.1, kd=10.0, rectified_p=rectified_p)
    restored.load(pid.state())
    assert restored.update(0.5) == pid.update(0.5)


def test_rectified_proportional_term_keeps_the_integral_while_the_constraint_holds():
    # After violations that built I = 30, a satisfied batch (e = -2): I = 28.
    # OSRL's form: max(0, 1 * max(0, -2) + 0.1 * 28 + 0) = 2.8; Stooke's: max(0, -2 + 2.8) = 0.8.
    rectified, raw = PIDLagrangian(1.0, 0.1, 0.0), PIDLagrangian(1.0, 0.1, 0.0, rectified_p=False)
    for pid in (rectified, raw):
        for _ in range(3):
            pid.update(10.0)
    assert rectified.update(-2.0) == pytest.approx(2.8)
    assert raw.update(-2.0) == pytest.approx(0.8)


def test_soft_clipping_weights_min_and_max():
    q = torch.tensor([[1.0, 4.0], [3.0, 2.0]])  # 2 members, 2 rows
    assert torch.allclose(soft_clipped(q, 0.75), torch.tensor([0.75 * 1 + 0.25 * 3,
                                                               0.75 * 2 + 0.25 * 4]))
    assert torch.allclose(soft_clipped(q, 0.75, pessimistic_high=True),
                          torch.tensor([0.75 * 3 + 0.25 * 1, 0.75 * 4 + 0.25 * 2]))


def test_group_minima_pair_the_two_halves_of_the_ensemble():
    q = torch.tensor([[1.0, 9.0], [4.0, 2.0], [3.0, 5.0], [8.0, 7.0]])  # 4 networks, 2 rows
    assert torch.equal(group_minima(q), torch.tensor([[1.0, 2.0], [3.0, 5.0]]))
    assert torch.equal(group_minima(q[:2]), q[:2])  # two networks: the pair itself


class _Batch:
    """Just what the target functions read: two transitions, the second one an episode's last."""

    def __init__(self):
        self.next_obs = torch.tensor([[0.0], [1.0]])
        self.reward = torch.tensor([10.0, 20.0])
        self.cost = torch.tensor([1.0, 0.0])
        self.done = torch.tensor([0.0, 1.0])

    def __len__(self):
        return 2


@pytest.mark.parametrize("osrl_compat", [False, True])
def test_soft_clipped_targets_by_hand(osrl_compat):
    # Two proposals per next state with actions 0 and 1; two networks, one per group, so the
    # pair is the networks themselves. Reward networks read (s' + a, s' + 2a); cost networks
    # (2 + a, 4a): at s' = 0 the pairs are (0, 0) and (1, 2) for reward, (2, 0) and (3, 4) for cost.
    config = SoftClippedLagrangianConfig(samples=2, critics=2, clip_lambda=0.75, gamma=0.5,
                                         reward_scale=0.1, osrl_compat=osrl_compat)
    calls = []

    def propose(s):
        calls.append(len(s))
        return torch.tensor([[0.0], [1.0]]).repeat(len(s) // 2, 1)

    def reward_critic(sa):
        s, a = sa[:, 0], sa[:, 1]
        return torch.stack([s + a, s + 2 * a])

    def cost_critic(sa):
        a = sa[:, 1]
        return torch.stack([2 + a, 4 * a])

    y_r, y_c = soft_clipped_targets(_Batch(), propose, reward_critic, cost_critic, config)
    assert calls == [4, 4]  # each critic draws its own proposals
    # reward, s' = 0: proposals 0.75*0 + 0.25*0 = 0 and 0.75*1 + 0.25*2 = 1.25 -> max 1.25
    # y_r = 0.1 * 10 + 0.5 * 1.25; the second transition ends its episode: 0.1 * 20
    assert y_r.tolist() == pytest.approx([1.0 + 0.625, 2.0])
    if osrl_compat:
        # OSRL: 0.75 min + 0.25 max: (0.5, 3.25) at s' = 0 and 1 alike -> max 3.25, no stop
        assert y_c.tolist() == pytest.approx([1.0 + 0.5 * 3.25, 0.0 + 0.5 * 3.25])
    else:
        # ours: 0.75 max + 0.25 min: (1.5, 3.75) -> max 3.75, and the episode's end stops it
        assert y_c.tolist() == pytest.approx([1.0 + 0.5 * 3.75, 0.0])


@pytest.mark.parametrize("osrl_compat", [False, True])
def test_actor_values_read_the_least_reward_and_the_chosen_cost_network(osrl_compat):
    config = SoftClippedLagrangianConfig(critics=4, osrl_compat=osrl_compat)
    sa = torch.tensor([[1.0], [2.0]], requires_grad=True)

    def critic(sa, detach_params=False):
        x = sa[:, 0]
        return torch.stack([x, 3 * x, 2 * x, -x])

    q_r, q_c = actor_values(critic, critic, sa, config)
    assert q_r.tolist() == [-1.0, -2.0]
    assert q_c.tolist() == ([-1.0, -2.0] if osrl_compat else [3.0, 6.0])
    q_c.sum().backward()
    assert sa.grad[:, 0].tolist() == ([-1.0, -1.0] if osrl_compat else [3.0, 3.0])


def test_dual_step_by_hand():
    log_w = torch.tensor(0.0)
    # log w += lr * w * violation = 0 + 0.5 * 1 * (0.3 - 0.1) = 0.1
    dual_step(log_w, 0.3 - 0.1, 0.5, (-5.0, 5.0))
    assert log_w.item() == pytest.approx(0.1)
    # a step past the range is clamped to it
    dual_step(log_w, 100.0, 0.5, (-5.0, 5.0))
    assert log_w.item() == 5.0
    dual_step(log_w, -1e9, 0.5, (-5.0, 5.0))
    assert log_w.item() == -5.0


def test_bcq_lag_deploys_one_perturbed_proposal():
    algo = get_algorithm("bcq_lag")(get_algorithm("bcq_lag").Config(hidden_dim=8,
                                                                     vae_hidden_dim=8),
                                    OBS_DIM, ACT_DIM, budget=5.0)
    obs = np.random.default_rng(0).normal(size=(3, OBS_DIM)).astype(np.float32)
    torch.manual_seed(1)
    action = algo.act(obs, np.full(3, 5.0))
    torch.manual_seed(1)
    s = torch.as_tensor(obs)
    with torch.no_grad():
        proposal = algo.vae.decode(s)
        expected = algo.actor(s, proposal)
    assert np.allclose(action, expected.numpy())
    assert np.all(np.abs(action - proposal.numpy()) <= algo.config.phi + 1e-6)


def test_cql_penalty_by_hand():
    # One member, one state, one random and one policy action, act_dim 1 (uniform density 1/2).
    q_data = torch.tensor([[1.0]])
    q_random = torch.tensor([[[2.0]]])
    q_policy = torch.tensor([[[3.0]]])
    log_prob = torch.tensor([[math.log(0.5)]])
    # logsumexp(2 + log 2, 3 - log 0.5) - log 2 - 1 = log(2 e^2 + 2 e^3) - log 2 - 1
    expected = math.log(math.exp(2) + math.exp(3)) - 1.0
    assert cql_penalty(q_data, q_random, q_policy, log_prob, 1).item() == pytest.approx(expected)


def test_cpq_masks_by_hand():
    # OSRL's OOD set: the policy's own draws at or above their 0.75 quantile (here 3.0)
    kl_policy = torch.tensor([[0.0, 4.0], [3.0, 1.0], [2.0, 2.5]])  # (samples 3, states 2)
    ood = ood_mask(kl_policy, 0.75)
    assert ood.tolist() == [[False, True], [True, False], [False, False]]
    # OOD Q_c, zero elsewhere, averaged over samples and states: (0 + 8 + 6 + 0 + 0 + 0) / 6
    q_cost = torch.tensor([[1.0, 8.0], [6.0, 2.0], [5.0, 7.0]])
    assert ood_cost_value(q_cost, ood).item() == pytest.approx(14.0 / 6.0)
    assert safe_mask(torch.tensor([1.0, 2.0, 3.0]), 2.0).tolist() == [1.0, 1.0, 0.0]


def test_gaussian_mmd_by_hand():
    same = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
    assert gaussian_mmd(same, same, 1.0).item() == pytest.approx(1e-3, abs=1e-6)  # sqrt(1e-6)
    # One point each, distance 2, sigma 1: 1 + 1 - 2 exp(-4 / 2)
    x, y = torch.zeros(1, 1, 2), torch.tensor([[[2.0, 0.0]]])
    expected = math.sqrt(2 - 2 * math.exp(-2.0) + 1e-6)
    assert gaussian_mmd(x, y, 1.0).item() == pytest.approx(expected, rel=1e-5)


def test_soft_chi2_and_its_ratio_by_hand():
    x = torch.tensor([0.5, 1.0, 3.0])
    expected = [0.5 * math.log(0.5) - 0.5 + 1, 0.0, 0.5 * 4.0]
    assert torch.allclose(soft_chi2(x), torch.tensor(expected))
    # (f')^-1: f'(0.5) = log 0.5 maps back to 0.5, f'(3) = 2 back to 3
    y = torch.tensor([math.log(0.5), 0.0, 2.0])
    assert torch.allclose(soft_chi2_ratio(y), torch.tensor([0.5, 1.0, 3.0]))


def test_nu_loss_by_hand():
    # gamma 0.5, alpha 1: 0.5 * mean(nu0) + mean(w e - f(w)); e = 2 -> w = 3, 3*2 - 2 = 4
    nu0, e = torch.tensor([2.0]), torch.tensor([2.0])
    w = soft_chi2_ratio(e / 1.0)
    assert nu_loss(nu0, e, w, alpha=1.0, gamma=0.5).item() == pytest.approx(0.5 * 2 + 4.0)


def test_tilted_weights_by_hand():
    # l = (0, ln 3), tau 1: softmax (1/4, 3/4), times B = 2 -> q = (0.5, 1.5);
    # KL = mean(q ln q - q + 1) = (0.5 ln 0.5 + 0.5 + 1.5 ln 1.5 - 0.5) / 2
    weights, kl = tilted_weights(torch.tensor([0.0, math.log(3.0)]), torch.tensor(1.0))
    assert torch.allclose(weights, torch.tensor([0.5, 1.5]))
    assert kl.item() == pytest.approx((0.5 * math.log(0.5) + 1.5 * math.log(1.5)) / 2, rel=1e-5)
    # a high temperature flattens the weights to the data's distribution
    weights, kl = tilted_weights(torch.tensor([0.0, math.log(3.0)]), torch.tensor(1e6))
    assert torch.allclose(weights, torch.ones(2)) and abs(kl.item()) < 1e-6


def test_coptidice_behaviour_cloning_likelihood_by_hand():
    # A policy with mean 0 and std 1 everywhere: OSRL scores the action a itself,
    # log N(a; 0, 1); the corrected form scores u = atanh(a) with the change of variables.
    a = torch.tensor([[0.5, -0.25]])
    for osrl_compat in (True, False):
        cls = get_algorithm("coptidice")
        algo = cls(cls.Config(hidden_dim=8, osrl_compat=osrl_compat), OBS_DIM, 2, budget=5.0)
        for layer in (algo.actor.mean, algo.actor.log_std):
            torch.nn.init.zeros_(layer.weight)
            torch.nn.init.zeros_(layer.bias)
        u = a if osrl_compat else torch.atanh(a)
        expected = (-0.5 * u.pow(2) - 0.5 * math.log(2 * math.pi)).sum()
        if not osrl_compat:
            expected = expected - torch.log(1 - a.pow(2)).sum()
        got = algo.bc_log_prob(torch.zeros(1, OBS_DIM), a)
        assert got.item() == pytest.approx(expected.item(), rel=1e-5)


# ---------------------------------------------------------------------------------------------
# CDT: windows with returns-to-go and costs-to-go, the Pareto frontier, the deployment target


def test_sequence_windows_carry_returns_to_go_and_costs_to_go(make_dataset):
    # Episode 0: rewards 1, 2, 3, costs 1, 0, 1; episode 1: rewards 10, 20, costs 0, 1.
    data = make_dataset([[1.0, 0.0, 1.0], [0.0, 1.0]], rewards=[[1.0, 2.0, 3.0], [10.0, 20.0]])
    sampler = SequenceSampler(data, context=3, seed=0, reward_scale=0.5)
    expected = {  # (episode, first step) -> (reward-to-go, cost-to-go, mask), scaled by 0.5
        (0, 0): ([3.0, 2.5, 1.5], [2.0, 1.0, 1.0], [1, 1, 1]),
        (0, 1): ([2.5, 1.5, 0.0], [1.0, 1.0, 0.0], [1, 1, 0]),
        (0, 2): ([1.5, 0.0, 0.0], [1.0, 0.0, 0.0], [1, 0, 0]),
        (1, 0): ([15.0, 10.0, 0.0], [1.0, 1.0, 0.0], [1, 1, 0]),
        (1, 1): ([10.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1, 0, 0]),
    }
    batch = sampler.sample(200)
    seen = set()
    for i in range(len(batch)):
        key = (int(batch.episode[i]), int(batch.timestep[i, 0]))
        seen.add(key)
        reward_to_go, kappa, mask = expected[key]
        assert batch.reward_to_go[i].tolist() == reward_to_go
        assert batch.kappa[i].tolist() == kappa
        assert batch.mask[i].tolist() == mask
        valid = batch.mask[i].bool()
        assert torch.equal(batch.timestep[i][valid], torch.arange(key[1], key[1] + int(valid.sum())))
    assert seen == set(expected)


def test_cost_weighted_windows_start_inside_episodes_drawn_by_weight(make_dataset):
    # OSRL's CDT weights: max(0, 70 - C); episode costs 2, 1 and 80 -> 68, 69, 0
    data = make_dataset([[1.0, 0.0, 1.0], [0.0, 1.0], [40.0, 40.0]])
    weights = cost_sample_weights(data.episode_returns()[1], 70.0)
    assert weights.tolist() == [68.0, 69.0, 0.0]
    assert cost_sample_weights(np.array([80.0, 90.0]), 70.0) is None  # none below: uniform
    assert cost_sample_weights(np.array([1.0]), 0.0) is None
    sampler = SequenceSampler(data, context=2, seed=0, episode_weights=weights)
    batch = sampler.sample(4000)
    episodes = batch.episode.numpy()
    assert 2 not in episodes  # weight 0: never drawn
    # episode drawn by weight (68 : 69), start uniform within it (3 and 2 steps)
    share = (episodes == 0).mean()
    assert share == pytest.approx(68 / 137, abs=0.03)
    starts = batch.timestep[:, 0].numpy()
    assert set(starts[episodes == 0]) == {0, 1, 2} and set(starts[episodes == 1]) == {0, 1}
    for e, n in ((0, 3), (1, 2)):
        counts = np.bincount(starts[episodes == e], minlength=n) / (episodes == e).sum()
        assert counts == pytest.approx(np.full(n, 1 / n), abs=0.04)
    with pytest.raises(ValueError, match="episode_weights"):
        SequenceSampler(data, context=2, episode_weights=np.zeros(3))


def test_relabelled_copies_shift_both_to_go_sequences(make_dataset):
    # Episode 0: rewards 1, 2, 3, costs 1, 0, 1 (reward-to-go 6, 5, 3; cost-to-go 2, 1, 1);
    # its copy shifted by +10 reward and +3 cost, the only episode drawn
    data = make_dataset([[1.0, 0.0, 1.0], [0.0, 1.0]], rewards=[[1.0, 2.0, 3.0], [10.0, 20.0]])
    copy = RelabelledEpisodes(np.array([0]), np.array([10.0]), np.array([3.0]))
    sampler = SequenceSampler(data, context=2, seed=0, reward_scale=0.5,
                              episode_weights=np.array([0.0, 0.0, 1.0]), relabelled=copy)
    batch = sampler.sample(50)
    assert set(batch.episode.tolist()) == {2}
    expected = {0: ([8.0, 7.5], [5.0, 4.0], [1, 1]), 1: ([7.5, 6.5], [4.0, 4.0], [1, 1]),
                2: ([6.5, 0.0], [4.0, 0.0], [1, 0])}
    for i in range(len(batch)):
        reward_to_go, kappa, mask = expected[int(batch.timestep[i, 0])]
        assert batch.reward_to_go[i].tolist() == reward_to_go
        assert batch.kappa[i].tolist() == kappa
        assert batch.mask[i].tolist() == mask
    # without weights the copies are drawn like episodes, by length: 3 + 2 + 3 steps
    uniform = SequenceSampler(data, context=2, seed=0, relabelled=copy)
    share = (uniform.sample(4000).episode == 2).float().mean().item()
    assert share == pytest.approx(3 / 8, abs=0.03)


def test_osrl_grid_filter_by_hand():
    rng = np.random.default_rng(0)
    # three episodes in one cell (kept), two in the corner cell (<= 2: dropped), one alone
    costs = np.array([0.0, 0.0, 0.0, 10.0, 10.0, 5.0])
    rewards = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 0.5])
    assert grid_filter(costs, rewards, rng).tolist() == [0, 1, 2]
    cut = grid_filter(costs, rewards, rng, most=2)
    assert len(cut) == 2 and set(cut) <= {0, 1, 2}


def test_osrl_nearest_cheaper_by_hand():
    costs, rewards = np.array([0.0, 5.0, 10.0]), np.array([1.0, 6.0, 8.0])
    rng = np.random.default_rng(0)
    # (5, 20), (5, 21): nearest among costs <= 5 is episode 1 (distance 14 and 15 against
    # 19.6 and 20.6); (10, 30): episode 2 (22.0 against 24.5). Episode 1 twice: its second
    # target goes to an episode costing <= 5 with reward >= 6 - 0, i.e. episode 1 again.
    chosen = nearest_cheaper(costs, rewards, np.array([5.0, 5.0, 10.0]),
                             np.array([20.0, 21.0, 30.0]), 0.0, 1.0, rng)
    assert chosen.tolist() == [1, 1, 2]
    # a looser reward bound lets the second target go to episode 0 or 1
    draws = {int(nearest_cheaper(costs, rewards, np.array([5.0, 5.0]), np.array([20.0, 21.0]),
                                 10.0, 1.0, np.random.default_rng(seed))[1]) for seed in range(40)}
    assert draws == {0, 1}


def test_osrl_augmentation_targets_and_offsets():
    rng = np.random.default_rng(1)
    costs = np.repeat(np.arange(0.0, 50.0, 5.0), 4)  # 40 episodes, four per cost level
    rewards = 10.0 * costs + np.tile([0.0, 0.1, 0.2, 0.3], 10)  # a cell of four per level
    out = osrl_augmentation(rewards, costs, deg=1, max_reward=2000.0, max_reward_decrease=50.0,
                            rng=rng, percent=0.25)
    # The grid filter drops the largest reward alone in the grid's closing cell (OSRL's bins
    # put the maximum in a cell of its own): 39 kept, a quarter of them is 9 targets
    assert len(out.source) == 9
    target_costs = costs[out.source] + out.cost_offset
    target_rewards = rewards[out.source] + out.reward_offset
    assert np.sort(target_costs) == pytest.approx(np.linspace(0.0, 45.0, 9))
    # the frontier is R = 10 C + 0.3: targets lie between it + 1 and the largest reward
    assert np.all(target_rewards >= 10.0 * target_costs + 0.3 + 1.0 - 1e-6)
    assert np.all(target_rewards <= 2000.0)
    assert np.all(out.cost_offset >= -45.0)


def test_gaussian_action_loss_by_hand():
    # One valid step of two (mask 1, 0), act_dim 1: a = 1, mu = 0, log sigma = 0:
    # log N = -0.5 - 0.5 log 2 pi; entropy 0.5 log(2 pi e); loss = -(log N + 0.1 entropy)
    mean = torch.zeros(1, 2, 1)
    log_std = torch.zeros(1, 2, 1)
    act = torch.tensor([[[1.0], [5.0]]])
    mask = torch.tensor([[1.0, 0.0]])
    loss, entropy = gaussian_action_loss(mean, log_std, act, mask, 0.1)
    log_n = -0.5 - 0.5 * math.log(2 * math.pi)
    h = 0.5 * math.log(2 * math.pi * math.e)
    assert entropy.item() == pytest.approx(h)
    assert loss.item() == pytest.approx(-(log_n + 0.1 * h))
    # against torch's Normal
    ref = torch.distributions.Normal(0.0, 1.0)
    assert log_n == pytest.approx(ref.log_prob(torch.tensor(1.0)).item())
    assert h == pytest.approx(ref.entropy().item())


def test_pareto_frontier_and_deployment_target_by_hand():
    rewards, costs = np.array([1.0, 3.0, 2.0, 5.0]), np.array([0.0, 1.0, 1.0, 4.0])
    assert pareto_frontier(rewards, costs).tolist() == [True, True, False, True]
    frontier = ReturnFrontier()
    frontier.fit(rewards, costs)
    assert [frontier.target(b) for b in (0.0, 0.5, 1.0, 3.9, 10.0)] == [1.0, 1.0, 3.0, 3.0, 5.0]
    assert frontier.target(-1.0) == 1.0  # below every cost: the cheapest episode's reward
    loaded = ReturnFrontier()
    loaded.load_state_dict(frontier.state_dict())
    assert loaded.target(3.9) == 3.0


def test_cdt_acts_on_the_last_context_steps_of_its_history(make_dataset):
    algo = get_algorithm("cdt")(get_algorithm("cdt").Config(embed_dim=16, heads=2, layers=1,
                                                            context=3), OBS_DIM, ACT_DIM, 5.0)
    algo.prepare_data(make_dataset([[1.0, 0.0, 1.0], [0.0, 0.0]],
                                   rewards=[[1.0, 2.0, 3.0], [4.0, 5.0]]))
    algo.reset(1, budget=5.0)  # best reward within cost 5: 9 (the second episode), scaled 0.9
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4, 1, OBS_DIM)).astype(np.float32)
    kappas, actions = [5.0, 4.0, 4.0, 3.0], []
    for t in range(4):
        actions.append(algo.act(obs[t], np.array([kappas[t]], np.float32), env_ids=[0]))
        algo.observe([0], [1.0], [1.0])
    # Step 3 sees steps 1..3: reward targets 0.9 - 0.1 t, the kappas fed, earlier actions.
    window = slice(1, 4)
    with torch.no_grad():
        pred, _ = algo.model(torch.as_tensor(obs[window, 0])[None],
                             torch.as_tensor(np.concatenate(actions[1:]))[None],
                             torch.tensor([[0.8, 0.7, 0.6]]), torch.tensor([kappas[1:]]),
                             torch.arange(1, 4)[None])
    assert np.allclose(actions[3][0], pred[0, 2].numpy(), atol=1e-6)


def test_cdt_cost_token_is_osrls_50_minus_kappa_unfloored_at_deployment(make_dataset):
    cls = get_algorithm("cdt")
    small = dict(embed_dim=16, heads=2, layers=1, context=3)
    osrl, raw = (cls(cls.Config(**small, osrl_compat=flag), OBS_DIM, ACT_DIM, 1.0)
                 for flag in (True, False))
    raw.model.load_state_dict(osrl.model.state_dict())
    osrl.model.eval(), raw.model.eval()  # no dropout
    args = [torch.randn(2, 3, OBS_DIM), torch.randn(2, 3, ACT_DIM), torch.rand(2, 3)]
    kappa, timestep = torch.tensor([[3.0, 2.0, 2.0], [1.0, 0.0, -1.0]]), torch.arange(3)[None]
    # The same weights: OSRL's model fed kappa is the raw one fed 50 - kappa.
    for a, b in zip(osrl.model.distribution(*args, kappa, timestep),
                    raw.model.distribution(*args, 50.0 - kappa, timestep)):
        torch.testing.assert_close(a, b)
    # Deployment at budget 1, a cost of 1 at every step: the rollout's kappa stops at 0,
    # OSRL's token goes on to -1, -2.
    data = make_dataset([[1.0, 0.0, 1.0], [0.0, 0.0]])
    for algo, expected in ((osrl, [1.0, 0.0, -1.0, -2.0]), (raw, [1.0, 0.0, 0.0, 0.0])):
        algo.prepare_data(data)
        algo.reset(1, budget=1.0)
        fed = [1.0, 0.0, 0.0, 0.0]  # what run_episodes passes: max(0, 1 - spent)
        obs = np.zeros((1, OBS_DIM), np.float32)
        for t in range(4):
            algo.act(obs, np.array([fed[t]], np.float32), env_ids=[0])
            algo.observe([0], [0.0], [1.0])
        assert algo._history["kappa"][0, :4].tolist() == expected


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_setting_is_documented_beside_its_field(name, capsys):
    from ccac import cli
    from ccac.config import describe

    lines = describe(get_algorithm(name).Config).splitlines()
    undocumented = [line.split("=")[0].strip() for line in lines
                    if len(line.split("=", 1)[1].split()) < 2]
    assert not undocumented, f"{name}: no comment beside {undocumented}"
    assert cli.main(["settings", name]) == 0
    assert "batch_size = " in capsys.readouterr().out


def test_each_config_class_is_its_algorithms_registry_entry():
    from ccac.algos.registry import (ACTS_ON_DEVICE, BUDGET_ADAPTIVE, CCAC_FAMILY, CONFIGS,
                                     DEFAULT_STEPS, VARIANT_OF, get_config_class)

    for name in CONFIGS:
        config = get_config_class(name)
        # Each config names its own algorithm (a variant that forgot would train its base).
        assert "algorithm" in vars(config), f"{config.__name__} names no algorithm"
        algorithm = get_algorithm(name)
        assert algorithm.name == name and algorithm.Config is config
        assert algorithm.budget_adaptive is config.budget_adaptive
        assert isinstance(DEFAULT_STEPS[name], int) and DEFAULT_STEPS[name] > 0
    assert set(ALGORITHMS) == set(CONFIGS) == set(DEFAULT_STEPS)
    # The sets as the papers describe the methods: the budget-adaptive ones, the planners.
    assert BUDGET_ADAPTIVE == CCAC_FAMILY | {"cdt", "cql_saute", "trebi"}
    assert CCAC_FAMILY == {"ccac", "ccac_variant", "ccac_tuned"}
    assert ACTS_ON_DEVICE == {"fisor", "trebi"}
    # A variant inherits its base's schedule and its way of taking the budget.
    for variant, base in VARIANT_OF.items():
        assert DEFAULT_STEPS[variant] == DEFAULT_STEPS[base]
        assert (variant in BUDGET_ADAPTIVE) == (base in BUDGET_ADAPTIVE)
    assert DEFAULT_STEPS["fisor"] == 1_000_001 and DEFAULT_STEPS["ccac"] == 200_000


def test_the_settings_and_the_registry_import_no_torch():
    """The workflow checks a grid's settings when it loads: that must not import torch."""
    import subprocess
    import sys

    code = ("import sys; from ccac.algos.registry import ALGORITHMS, get_config_class; "
            "from ccac.algos.ccac.config import GeneratorConfig; "
            "from ccac.data.collect_config import CollectConfig; "
            "[get_config_class(name)() for name in ALGORITHMS]; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


def test_polyak_update_by_hand():
    from ccac.nets import polyak_update

    target, online = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    with torch.no_grad():
        for p in target.parameters():
            p.fill_(0.0)
        for p in online.parameters():
            p.fill_(1.0)
    polyak_update([(target, online)], 0.25)
    assert all(torch.all(p == 0.25) for p in target.parameters())
    assert all(torch.all(p == 1.0) for p in online.parameters())


@pytest.mark.parametrize("osrl_compat", [False, True])
def test_cpq_ood_push_reaches_the_cost_critic_unless_osrl_compat(osrl_compat):
    # Same weights, batch and noise, the OOD weight at either end of its range: the cost
    # critic's update differs only if the OOD term has a gradient (OSRL's has none).
    cls = get_algorithm("cpq")
    config = cls.Config(hidden_dim=8, vae_hidden_dim=8, samples=4, osrl_compat=osrl_compat)
    after = []
    for log_weight in (-5.0, 5.0):
        torch.manual_seed(0)
        algo = cls(config, OBS_DIM, ACT_DIM, budget=5.0)
        algo._cost_threshold = 1.0
        with torch.no_grad():
            algo.ood_weight.log_value.fill_(log_weight)
        torch.manual_seed(1)
        algo.update(random_batch(32, OBS_DIM, ACT_DIM, torch.Generator().manual_seed(0)))
        after.append(torch.cat([p.detach().flatten() for p in algo.cost_critic.parameters()]))
    assert torch.equal(after[0], after[1]) == osrl_compat


@pytest.mark.parametrize("osrl_compat", [False, True])
def test_coptidice_threshold_units(osrl_compat):
    # BallRun (T = 100) at budget 5: Q threshold 5 (1 - 0.99^100) / (0.01 * 100) = 3.170;
    # the normalised distribution's c_hat is 0.01 of it (OSRL's code compares the rate with 3.17)
    cls = get_algorithm("coptidice")
    algo = cls(cls.Config(hidden_dim=8, osrl_compat=osrl_compat), OBS_DIM, ACT_DIM, budget=5.0)
    algo._cost_threshold = q_threshold(5.0, 0.99, 100)
    assert algo.cost_threshold == pytest.approx(3.1698, abs=1e-4)
    assert algo.cost_limit == pytest.approx(3.1698 if osrl_compat else 0.031698, rel=1e-4)
