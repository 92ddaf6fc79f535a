"""CCAC's networks and each of its losses, by hand (ccac/algos/ccac/method.py, its
losses as pure functions)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from ccac.algos.ccac import config as settings
from ccac.algos.ccac import method as C
from ccac.algos.ccac import variants as V
from ccac.algos.base import AlgoConfig, Algorithm
from ccac.algos.ccac.config import CCACConfig
from ccac.algos.ccac.variants import CCACVariant
from ccac.nets import (
    EnsembleCritic,
    LoopEnsembleCritic,
    MultiplierNet,
    ScalarMultiplier,
)

OBS_DIM, ACT_DIM = 7, 2  # BallRun
from ccac_support import OBS_DIM, OffsetCostCritic, make_algo, make_batch, tiny_config


# ---------------------------------------------------------------------------------------------
# networks


def test_ensemble_forward_equals_each_member_alone():
    torch.manual_seed(0)
    critic = EnsembleCritic(10, members=4, hidden=(32, 32))
    x = torch.randn(50, 10)
    q = critic(x)
    assert q.shape == (4, 50) and (q >= 0).all()
    for i in range(4):
        alone = torch.nn.functional.softplus(critic.net.member(i)(x).squeeze(-1))
        torch.testing.assert_close(q[i], alone)
    # Per-member inputs (E, B, in) give each member its own rows.
    xs = torch.randn(4, 50, 10)
    per_member = critic(xs)
    for i in range(4):
        torch.testing.assert_close(per_member[i], critic(xs[i])[i])
    torch.testing.assert_close(LoopEnsembleCritic.from_ensemble(critic)(x), q)


def test_loop_critic_matches_the_ensemble_with_a_linear_output_too():
    torch.manual_seed(0)
    critic = EnsembleCritic(10, members=3, hidden=(16,), positive=False)
    x = torch.randn(20, 10)
    loop = LoopEnsembleCritic.from_ensemble(critic)
    assert not loop.positive
    torch.testing.assert_close(loop(x), critic(x))
    assert (critic(x) < 0).any()  # no softplus on either


def test_benchmark_variants_train_with_every_cost_critic_form():
    """benchmarks/update_speed.py's member-by-member CCAC builds and updates with each cost
    critic form (its critic factory must keep up with CCAC's; the loop critic's values are
    checked against the ensemble's above)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "update_speed.py"
    spec = importlib.util.spec_from_file_location("update_speed", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for form in settings.COST_CRITIC_FORMS:
        config = tiny_config(cost_critic_form=form, ood_source="offline")
        # The benchmark's classes over the variant, which has the residual form.
        for base in (bench.NaiveCCAC, bench.PlainCCAC):
            cls = type(f"{base.__name__}Variant", (base, CCACVariant), {})
            algo = bench.build(cls, config, torch.device("cpu"), None)
            assert isinstance(algo.cost_critic, LoopEnsembleCritic)
            assert algo.cost_critic.positive == (form == "direct")
            metrics = algo.update(make_batch(seed=2))
            assert all(np.isfinite(float(v)) for v in metrics.values()), metrics


def test_detached_parameters_pass_gradients_to_the_input_only():
    torch.manual_seed(0)
    for critic in (EnsembleCritic(10, 3, (16,)), LoopEnsembleCritic(10, 3, (16,))):
        x = torch.randn(8, 10, requires_grad=True)
        q = critic(x, detach_params=True)
        torch.testing.assert_close(q, critic(x))
        q.sum().backward()
        assert x.grad is not None and x.grad.abs().sum() > 0
        assert all(p.grad is None for p in critic.parameters())


def test_multiplier_networks_are_positive_and_clamped():
    net = MultiplierNet((16, 16))
    kappa = torch.tensor([0.0, 5.0, 50.0])
    assert net(kappa).shape == (3,) and (net(kappa) > 0).all()
    with torch.no_grad():
        net.net[-1].bias.fill_(100.0)
    lam = net(kappa)
    torch.testing.assert_close(lam, torch.full((3,), float(np.exp(5.0))))
    # Saturated, it still gets its loss's gradient (as the reference's in-place .data clamp).
    lam.sum().backward()
    assert net.net[-1].bias.grad.abs().sum() > 0
    scalar = ScalarMultiplier()
    torch.testing.assert_close(scalar(kappa), torch.ones(3))


class _TwoParameters(Algorithm):
    """Two scalar parameters p and q, each with a loss of its own, stepped in turns through
    ``Algorithm.step``: with ``shared`` in one Adam whose gradients are zeroed, not dropped
    (the reference's multiplier optimiser), else with one Adam each."""

    name, Config, default_steps = "two_parameters", AlgoConfig, 1

    def __init__(self, shared: bool, lr: float = 0.1):
        super().__init__(AlgoConfig(), 1, 1, 0.0)
        self.p, self.q = torch.nn.Parameter(torch.zeros(())), torch.nn.Parameter(torch.zeros(()))
        if shared:
            both = torch.optim.Adam([self.p, self.q], lr=lr)
            self.optimizers = {"p": both, "q": both}
            self.grads_zeroed_not_dropped = frozenset({"p", "q"})
        else:
            self.optimizers = {"p": torch.optim.Adam([self.p], lr=lr),
                               "q": torch.optim.Adam([self.q], lr=lr)}

    def turns(self, n: int, grad_p: float = 2.0, grad_q: float = 3.0) -> None:
        for _ in range(n):
            self.step("p", grad_p * self.p)  # d/dp = grad_p; q is not in this loss
            self.step("q", grad_q * self.q)

    def update(self, batch):
        raise NotImplementedError

    def act(self, obs, kappa):
        raise NotImplementedError


def test_shared_optimiser_moves_the_other_parameter_by_momentum_by_hand():
    lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-8
    shared, separate = _TwoParameters(shared=True, lr=lr), _TwoParameters(shared=False, lr=lr)
    shared.turns(1)
    separate.turns(1)
    # Turn 1, p's loss (gradient 2): Adam's first step is lr * sign(g); q has no gradient yet,
    # so the shared Adam skips it, as torch 1.13's did on the reference's first step.
    # Turn 2, q's loss (gradient 3): q takes its first step; in the shared Adam p's gradient
    # is now a zero tensor, so p takes a second, momentum-only step:
    m, v = b1 * (1 - b1) * 2.0, b2 * (1 - b2) * 4.0  # p's moments after a 2 and then a 0
    p_second = lr * (m / (1 - b1 ** 2)) / (math.sqrt(v / (1 - b2 ** 2)) + eps)
    assert p_second == pytest.approx(0.0670, abs=1e-4)  # 0.9474 / 1.4139 * 0.1
    assert shared.p.item() == pytest.approx(-lr - p_second, rel=1e-6)
    assert shared.q.item() == pytest.approx(-lr, rel=1e-6)
    assert separate.p.item() == pytest.approx(-lr, rel=1e-6)  # one step, none on q's turn
    assert separate.q.item() == pytest.approx(-lr, rel=1e-6)


def test_shared_optimiser_moves_a_steadily_pushed_parameter_about_1_4_times_as_far():
    # Under a constant gradient a parameter with its own Adam moves lr per step. Sharing, it
    # is stepped twice per turn pair (gradient g, then 0): its first moment settles at
    # 0.1 / 0.19 g and 0.09 / 0.19 g, its second at about g^2 / 2, so a pair of steps moves
    # (0.526 + 0.474) / sqrt(0.5) = sqrt(2) lr.
    shared, separate = _TwoParameters(shared=True, lr=1e-3), _TwoParameters(shared=False, lr=1e-3)
    shared.turns(3000)
    separate.turns(3000)
    assert separate.p.item() == pytest.approx(-3.0, rel=1e-3)
    assert shared.p.item() / separate.p.item() == pytest.approx(math.sqrt(2), rel=0.03)


def test_ccac_shared_multiplier_optimiser_steps_lambda_a_on_lambda_cs_turn():
    shared, separate = make_algo(), make_algo(multiplier_optimizer="separate")
    assert CCACConfig().multiplier_optimizer == "shared"  # the reference's, the default
    assert "multipliers" in shared.optimizers and "lambda_a" not in shared.optimizers
    assert {"lambda_c", "lambda_a"} <= separate.optimizers.keys()
    batch = make_batch()
    for algo in (shared, separate):
        algo.update(batch)
        x = torch.cat([batch.obs, algo.kappa_scale(batch.kappa)[:, None]], dim=1)
        before = [p.detach().clone() for p in algo.lambda_a.parameters()]
        algo._critic_step(batch, x)  # lambda_c's turn: lambda_a has no loss in this pass
        after = list(algo.lambda_a.parameters())
        if algo is separate:
            assert all(torch.equal(b, a) for b, a in zip(before, after))
            continue
        optimizer = algo.optimizers["multipliers"]
        lr, (b1, b2), eps = (optimizer.defaults[k] for k in ("lr", "betas", "eps"))
        for b, param in zip(before, after):
            state = optimizer.state[param]
            t = float(state["step"])
            assert t == 2  # its own step on the actor's turn, and this one
            # This step's moments are the first step's times beta: undo them for the check.
            m, v = state["exp_avg"] / b1, state["exp_avg_sq"] / b2
            step = lr * (b1 * m / (1 - b1 ** t)) / ((b2 * v / (1 - b2 ** t)).sqrt() + eps)
            torch.testing.assert_close(param.detach(), b - step, rtol=1e-5, atol=1e-8)
            assert not torch.equal(param.detach(), b)


# ---------------------------------------------------------------------------------------------
# losses by hand


def test_td_target_masks_bootstrapping_at_done():
    target = C.td_target(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]),
                         torch.tensor([10.0, 10.0]), gamma=0.9)
    torch.testing.assert_close(target, torch.tensor([1.0 + 9.0, 2.0]))


def test_ensemble_mse_sums_member_mses():
    q = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    target = torch.tensor([1.0, 0.0])
    # member 0: (0 + 4) / 2 = 2; member 1: (1 + 0) / 2 = 0.5
    assert float(C.ensemble_mse(q, target)) == pytest.approx(2.5)


def test_cost_critic_loss_without_flagged_pairs_is_the_bellman_part_exactly():
    q_cost = torch.rand(4, 6)
    target = torch.rand(6)
    bellman = C.ensemble_mse(q_cost, target)
    q_ood, lam = torch.rand(6), torch.rand(6) + 1.0
    none_flagged = torch.zeros(6, dtype=torch.bool)
    assert torch.equal(C.cost_critic_loss(q_cost, target, q_ood, lam, 3.0, none_flagged), bellman)
    # The gathered form of the same (no rows at all) and the no-OOD form agree.
    empty = torch.zeros(0)
    assert torch.equal(C.cost_critic_loss(q_cost, target, empty, empty, 3.0), bellman)
    assert torch.equal(C.cost_critic_loss(q_cost, target, None, None, 3.0), bellman)


def test_cost_critic_and_multiplier_losses_by_hand():
    q_cost, target = torch.zeros(2, 2), torch.zeros(2)  # Bellman part 0
    q_ood = torch.tensor([1.0, 4.0, 7.0], requires_grad=True)
    lam = torch.tensor([2.0, 3.0, 5.0], requires_grad=True)
    kappa = torch.tensor([2.0, 2.0, 2.0])
    mask = torch.tensor([True, True, False])
    # flagged: lam (q - kappa) = 2 * (1 - 2), 3 * (4 - 2) -> mean (-2 + 6) / 2 = 2
    loss = C.cost_critic_loss(q_cost, target, q_ood, lam, kappa, mask)
    assert float(loss.detach()) == pytest.approx(-2.0)
    loss.backward()
    torch.testing.assert_close(q_ood.grad, torch.tensor([-1.0, -1.5, 0.0]))
    assert lam.grad is None  # the critic does not train the multiplier
    param = torch.tensor([1.0, 2.0])
    multiplier = C.cost_multiplier_loss(lam, q_ood, kappa, mask, [param], l2=0.01)
    assert float(multiplier.detach()) == pytest.approx(2.0 + 0.01 * 5.0)
    multiplier.backward()
    torch.testing.assert_close(lam.grad, torch.tensor([-0.5, 1.0, 0.0]))
    torch.testing.assert_close(q_ood.grad, torch.tensor([-1.0, -1.5, 0.0]))  # unchanged


def test_actor_and_actor_multiplier_losses_by_hand():
    q_r = torch.tensor([3.0, 1.0], requires_grad=True)
    q_c = torch.tensor([4.0, 0.0], requires_grad=True)
    lam = torch.tensor([2.0, 1.0], requires_grad=True)
    kappa = torch.tensor([1.0, 2.0])
    loss = C.actor_loss(q_r, q_c, lam, kappa)
    # mean[-q_r + lam (q_c - kappa)] = mean[-3 + 6, -1 - 2] = 0
    assert float(loss.detach()) == pytest.approx(0.0)
    loss.backward()
    torch.testing.assert_close(q_c.grad, torch.tensor([1.0, 0.5]))
    assert lam.grad is None
    multiplier = C.actor_multiplier_loss(lam, q_c, kappa, [], l2=0.01)
    assert float(multiplier.detach()) == pytest.approx(-(2.0 * 3.0 + 1.0 * -2.0) / 2)
    multiplier.backward()
    torch.testing.assert_close(lam.grad, torch.tensor([-1.5, 1.0]))


def test_behaviour_regularised_actor_loss_by_hand():
    q_r = torch.tensor([3.0, 1.0])
    q_c = torch.tensor([4.0, 0.0])
    lam = torch.tensor([2.0, 1.0])
    kappa = torch.tensor([1.0, 2.0])
    act_pi = torch.tensor([[0.5, 0.0], [0.0, 0.0]], requires_grad=True)
    act_data = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    loss = V.bc_actor_loss(C.actor_rows(q_r, q_c, lam, kappa), 2.0, act_pi, act_data)
    # Eq. 8 rows: [-3 + 6, -1 - 2] = [3, -3]: mean 0, mean magnitude 3; BC: (0.25 + 1) / 2
    assert float(loss.detach()) == pytest.approx(2.0 * 0.0 / 3.0 + 0.625)
    loss.backward()
    torch.testing.assert_close(act_pi.grad, torch.tensor([[0.5, 0.0], [0.0, -1.0]]))
    # The Eq. 8 term keeps its direction but not its size: scaling every critic value by 10
    # leaves the loss unchanged.
    big = V.bc_actor_loss(C.actor_rows(10 * q_r, 10 * q_c, lam, 10 * kappa), 2.0, act_pi,
                          act_data)
    assert float(big.detach()) == pytest.approx(float(loss.detach()))
    assert float(C.actor_loss(q_r, q_c, lam, kappa)) == pytest.approx(0.0)


def test_policy_ood_pairs_are_the_actors_actions_at_the_batch_states(make_dataset):
    algo = make_algo(ood_source="none", policy_ood=True)
    batch = make_batch()
    x = torch.cat([batch.obs, batch.kappa[:, None]], 1)
    # An untrained classifier scores everything near one value: put the threshold at the
    # median of its scores on these pairs so that some are flagged and some not.
    scores = algo.generator.ood_probability(batch.obs, algo.actor.sample(x), batch.kappa)
    algo.generator.config = replace(algo.generator.config,
                                    ood_threshold=float(scores.median()))
    torch.manual_seed(4)
    pairs = V.policy_ood_pairs(algo.generator, algo.actor, batch, batch.kappa / 10)
    torch.manual_seed(4)
    act = algo.actor.sample(torch.cat([batch.obs, batch.kappa[:, None] / 10], 1))
    torch.testing.assert_close(pairs.inputs, torch.cat([batch.obs, batch.kappa[:, None] / 10,
                                                        act], 1))
    torch.testing.assert_close(pairs.kappa, batch.kappa)
    torch.testing.assert_close(pairs.flagged, algo.generator.is_ood(batch.obs, act, batch.kappa))
    assert 0 < int(pairs.flagged.sum()) < len(batch)  # the tiny classifier flags some, not all
    assert algo.config.uses_generator  # the classifier is needed even with ood_source=none
    with pytest.raises(C.MissingGeneratorError):
        make_algo(generator=False, ood_source="none", policy_ood=True).prepare_data(
            make_dataset([[0.0, 1.0]]))


def test_expectile_loss_by_hand():
    diff = torch.tensor([-2.0, 1.0, 3.0])
    # weights 0.3 below zero, 0.7 above: (0.3 * 4 + 0.7 * 1 + 0.7 * 9) / 3
    assert float(C.expectile_loss(diff, 0.7)) == pytest.approx(8.2 / 3)
    assert float(C.expectile_loss(diff, 0.5)) == pytest.approx(0.5 * (4 + 1 + 9) / 3)


def _optimise(multiplier, loss_of_lambda, steps=20):
    optim = torch.optim.Adam(multiplier.parameters(), lr=1e-2)
    kappa = torch.tensor([1.0, 3.0, 5.0])
    before = multiplier(kappa).detach()
    for _ in range(steps):
        loss = loss_of_lambda(multiplier(kappa), kappa, list(multiplier.parameters()))
        optim.zero_grad()
        loss.backward()
        optim.step()
    return before, multiplier(kappa).detach()


@pytest.mark.parametrize("make", [lambda: MultiplierNet((16, 16)), ScalarMultiplier])
def test_cost_multiplier_grows_while_violated_and_shrinks_otherwise(make):
    torch.manual_seed(0)
    mask = torch.ones(3, dtype=torch.bool)
    # Q_c on OOD pairs below epsilon = kappa: the constraint Q_c >= kappa is violated.
    below = lambda lam, k, p: C.cost_multiplier_loss(lam, k - 1.0, k, mask, p, l2=0.0)
    above = lambda lam, k, p: C.cost_multiplier_loss(lam, k + 1.0, k, mask, p, l2=0.0)
    before, after = _optimise(make(), below)
    assert (after > before).all()
    before, after = _optimise(make(), above)
    assert (after < before).all()


@pytest.mark.parametrize("epsilon, margin, expected", [
    ("kappa", 0.0, [1.0, 3.0, 5.0]), ("kappa", 10.0, [11.0, 13.0, 15.0]),
    ("30", 0.0, [30.0] * 3), ("30", 2.5, [32.5] * 3)])
def test_ood_threshold_is_kappa_or_the_constant_plus_the_margin(epsilon, margin, expected):
    algo = make_algo(epsilon=epsilon, epsilon_margin=margin)
    threshold = algo.ood_threshold(torch.tensor([1.0, 3.0, 5.0]))
    assert torch.allclose(torch.as_tensor(threshold).expand(3), torch.tensor(expected))
    # only epsilon "data" reads the pairs' baseline
    threshold = algo.ood_threshold(torch.tensor([1.0, 3.0, 5.0]), torch.tensor([7.0, 0.0, 2.0]))
    assert torch.allclose(torch.as_tensor(threshold).expand(3), torch.tensor(expected))


def test_data_epsilon_is_the_baseline_plus_the_margin_and_kappa_without_one():
    algo = make_algo(epsilon="data", epsilon_margin=2.0)
    kappa, baseline = torch.tensor([1.0, 3.0, 5.0]), torch.tensor([7.0, 0.0, 2.0])
    assert torch.equal(algo.ood_threshold(kappa, baseline), torch.tensor([9.0, 2.0, 4.0]))
    assert torch.equal(algo.ood_threshold(kappa), torch.tensor([3.0, 5.0, 7.0]))


def test_data_epsilon_gives_the_actors_pairs_the_critic_at_the_data_action():
    """With epsilon "data" the actor's pairs carry Q_c(s, a, kappa) at the batch's action
    (aggregated like the actor's bound); the generated pairs, at decoded states, keep kappa."""
    batch = make_batch()
    algo = make_algo(epsilon="data", policy_ood=True, cost_aggregate="max")
    algo.cost_critic = OffsetCostCritic(OBS_DIM, offset=3.0)
    pairs = algo._ood_pairs(batch)
    n = len(batch)
    assert len(pairs.kappa) == 2 * n  # generated, then the actor's
    assert torch.equal(pairs.baseline[:n], batch.kappa)
    expected = batch.kappa + 3.0 * batch.obs[:, 0] + batch.act.sum(1) + 1.0
    torch.testing.assert_close(pairs.baseline[n:], expected)
    assert torch.equal(make_algo(policy_ood=True)._ood_pairs(batch).baseline[n:], batch.kappa)


def test_scalar_multiplier_does_not_wind_up_past_its_bound():
    scalar = ScalarMultiplier()
    optim = torch.optim.Adam(scalar.parameters(), lr=0.5)
    kappa = torch.zeros(4)
    for _ in range(100):  # violated for long: lambda is pushed up far past exp(5)
        loss = -scalar(kappa).sum()
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert float(scalar(kappa)[0].detach()) == pytest.approx(float(np.exp(5.0)))
    assert float(scalar.log_lambda_param.detach()) <= 5.0
    for _ in range(15):  # once it holds, lambda comes down as soon as Adam's momentum turns
        # (a wound-up parameter would need about 100 steps to get back under the bound)
        loss = scalar(kappa).sum()
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert float(scalar(kappa)[0].detach()) < float(np.exp(5.0)) * 0.9


@pytest.mark.parametrize("violated", [True, False])
def test_actor_multiplier_grows_while_violated_and_shrinks_otherwise(violated):
    torch.manual_seed(0)
    shift = 1.0 if violated else -1.0  # Q_c above kappa: over budget
    before, after = _optimise(
        MultiplierNet((16, 16)),
        lambda lam, k, p: C.actor_multiplier_loss(lam, k + shift, k, p, l2=0.0))
    assert ((after > before) if violated else (after < before)).all()


def test_log_multiplier_loss_by_hand():
    log_lambda = torch.tensor([0.0, -3.0, 5.5, -21.0, 6.0], requires_grad=True)
    # gap > 0: the constraint holds. Rows 2 (above the ceiling, pushed up) and 3 (below the
    # floor, pushed down) are projected out; row 4 is above the ceiling but pushed back down.
    gap = torch.tensor([2.0, -4.0, -1.0, 3.0, 0.5])
    param = torch.tensor([1.0, 2.0], requires_grad=True)
    loss = V.log_multiplier_loss(log_lambda, gap, None, [param], l2=0.01)
    assert float(loss.detach()) == pytest.approx((0.0 + 12.0 + 0.0 + 0.0 + 3.0) / 5 + 0.05)
    loss.backward()
    # d/d log_lambda is gap / B whatever lambda is: no vanishing gradient as lambda -> 0.
    torch.testing.assert_close(log_lambda.grad, torch.tensor([0.4, -0.8, 0.0, 0.0, 0.1]))
    mask = torch.tensor([True, True, False, False, False])
    masked = V.log_multiplier_loss(log_lambda, gap, mask, [], l2=0.0)
    assert float(masked.detach()) == pytest.approx(12.0 / 2)


def test_log_multiplier_recovers_from_zero_where_the_reference_loss_cannot():
    """A multiplier driven to ~0 (log lambda -15) whose constraint is then violated: the
    reference loss's gradient is lambda * gap ~ 3e-7 * gap, the log loss's is the gap."""
    torch.manual_seed(0)
    kappa = torch.tensor([1.0, 3.0, 5.0])
    lifted = {}
    for kind in ("lambda", "log"):
        net = MultiplierNet((16, 16))
        with torch.no_grad():
            net.net[-1].weight.zero_()
            net.net[-1].bias.fill_(-15.0)
        optim = torch.optim.SGD(net.parameters(), lr=0.1)
        for _ in range(20):
            q_ood = kappa - 2.0  # below epsilon = kappa: violated
            if kind == "log":
                loss = V.log_multiplier_loss(net.log_lambda(kappa), q_ood - kappa, None, [], 0.0)
            else:
                loss = C.cost_multiplier_loss(net(kappa), q_ood, kappa, None, [], 0.0)
            optim.zero_grad()
            loss.backward()
            optim.step()
        lifted[kind] = float(net.log_lambda(kappa).mean().detach()) + 15.0
    assert lifted["lambda"] < 1e-4 and lifted["log"] > 1.0


@pytest.mark.parametrize("violated", [True, False])
def test_log_multiplier_losses_move_both_multipliers_the_right_way(violated):
    torch.manual_seed(0)
    shift = 1.0 if violated else -1.0
    # lambda_a: Q_c at the actor's action above kappa is a violation (gap = kappa - Q_c < 0).
    before, after = _optimise(MultiplierNet((16, 16)), lambda lam, k, p: V.log_multiplier_loss(
        torch.log(lam), k - (k + shift), None, p, l2=0.0))
    assert ((after > before) if violated else (after < before)).all()
    # lambda_c: Q_c on OOD pairs below epsilon is a violation (gap = Q_c - epsilon < 0).
    before, after = _optimise(MultiplierNet((16, 16)), lambda lam, k, p: V.log_multiplier_loss(
        torch.log(lam), (k - shift) - k, None, p, l2=0.0))
    assert ((after > before) if violated else (after < before)).all()


def test_l2_term_shrinks_an_unconstrained_multiplier():
    torch.manual_seed(0)
    net = MultiplierNet((16, 16))
    norm = lambda: float(C.l2_penalty([p.detach() for p in net.parameters()], 1.0))
    before = norm()
    # Q_c exactly at the budget: the constraint term is 0 and only the L2 term pulls.
    _optimise(net, lambda lam, k, p: C.actor_multiplier_loss(lam, k, k, p, l2=0.01))
    assert norm() < before
