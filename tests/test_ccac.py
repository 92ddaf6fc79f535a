"""CCAC: the ensemble networks, each loss by hand, the update step's options, and the training
stage with a (tiny, real) generator file."""

from __future__ import annotations

import csv
import math
import json
from dataclasses import fields, replace

import numpy as np
import pandas as pd
import pytest
import torch

from ccac import cli
from ccac.algos.ccac import config as settings
from ccac.algos.ccac import method as C
from ccac.algos.ccac import variants as V
from ccac.algos.base import AlgoConfig, Algorithm, get_algorithm, load_policy
from ccac.algos.ccac.config import CCACConfig, CCACVariantConfig
from ccac.algos.ccac.method import CCAC
from ccac.algos.ccac.variants import CCACVariant
from ccac.algos.registry import DEFAULT_STEPS
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.sampling import Batch, TransitionSampler, random_batch
from ccac.algos.ccac.diagnostics import cost_values_by_budget
from ccac.algos.ccac.generator import Generator, GeneratorConfig
from ccac.algos.ccac.generator_file import load_generator, save_generator
from ccac.nets import (
    EnsembleCritic,
    LoopEnsembleCritic,
    MultiplierNet,
    ScalarMultiplier,
)
from ccac.train import train

OBS_DIM, ACT_DIM = 7, 2  # BallRun
TINY = {"batch_size": 32, "hidden_dim": 16, "multiplier_hidden_dim": 16}
TINY_OVERRIDES = [f"{k}={v}" for k, v in TINY.items()]
TINY_GENERATOR = GeneratorConfig(latent_dim=4, hidden_dim=16)


PAPER_FIELDS = {f.name for f in fields(CCACConfig)}


def tiny_config(**changes) -> CCACConfig:
    """The paper's config, or the variant's where a change is a departure."""
    departure = not set(changes) <= PAPER_FIELDS or changes.get("epsilon") == "data"
    config_class = CCACVariantConfig if departure else CCACConfig
    return replace(config_class(**TINY), **changes)


def algorithm_for(config: CCACConfig) -> type[CCAC]:
    return CCACVariant if isinstance(config, CCACVariantConfig) else CCAC


def tiny_generator(seed: int = 0) -> Generator:
    torch.manual_seed(seed)
    return Generator(OBS_DIM, ACT_DIM, -3 * torch.ones(OBS_DIM), 3 * torch.ones(OBS_DIM),
                     TINY_GENERATOR, task="BallRun")


def make_batch(n: int = 32, seed: int = 0, **fixed) -> Batch:
    batch = random_batch(n, OBS_DIM, ACT_DIM, torch.Generator().manual_seed(seed))
    return replace(batch, **fixed)


def make_algo(generator: bool = True, seed: int = 0, **changes) -> CCAC:
    torch.manual_seed(seed)
    config = tiny_config(**changes)
    algo = algorithm_for(config)(config, OBS_DIM, ACT_DIM, budget=5.0)
    if generator:
        algo.attach_generator(tiny_generator(seed))
    return algo


class _OffsetCostCritic(torch.nn.Module):
    """A stand-in cost critic of 2 members: Q_c = kappa feature + offset * s_0 + sum(a), the
    second member ``spread`` higher; ``offset`` is a state-dependent bias shared by every
    action."""

    def __init__(self, obs_dim, offset, spread=1.0):
        super().__init__()
        self.obs_dim, self.offset, self.spread = obs_dim, offset, spread

    def forward(self, xa, detach_params=False):
        value = (xa[:, self.obs_dim] + self.offset * xa[:, 0] + xa[:, self.obs_dim + 1:].sum(1))
        return torch.stack([value, value + self.spread])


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
    algo.cost_critic = _OffsetCostCritic(OBS_DIM, offset=3.0)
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


@pytest.fixture
def generator_file(tmp_path, data_file):
    path = tmp_path / "G.pt"
    torch.manual_seed(0)
    save_generator(Generator.for_dataset(dataset.load(data_file), TINY_GENERATOR), path,
                   data_path=data_file)
    return path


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
    algo.cost_critic = _OffsetCostCritic(OBS_DIM, offset=3.0)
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
            algo.cost_critic = _OffsetCostCritic(OBS_DIM, offset)
            q_pi = algo.aggregate_cost(algo.cost_critic(torch.cat([x, act_pi], 1)))
            gaps[bound, offset] = algo.actor_cost_bound(batch, x) - q_pi
    torch.testing.assert_close(gaps["kappa", 0.0], torch.zeros(len(batch)))
    torch.testing.assert_close(gaps["kappa", 100.0], torch.full((len(batch),), -100.0))
    torch.testing.assert_close(gaps["data", 0.0], batch.act.sum(1))
    torch.testing.assert_close(gaps["data", 100.0], batch.act.sum(1))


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
    _zero_output(algo.cost_critic)
    with torch.no_grad():
        algo.cost_critic.net.layers[-1].bias.fill_(2.5)
    report = cost_excess_by_kappa(algo, data, rows=len(data))
    assert list(report) == ["q_cost_excess@[0,1)", "q_cost_excess@[1,10)",
                            "q_cost_excess@[10,40)", "q_cost_excess@[40,inf)"]
    assert [round(v, 5) for v in list(report.values())[:3]] == [2.5, 2.5, 2.5]
    assert math.isnan(report["q_cost_excess@[40,inf)"])
    direct = make_algo()
    _zero_output(direct.cost_critic)
    report = cost_excess_by_kappa(direct, data, rows=len(data))
    band = data.kappa[(data.kappa >= 1) & (data.kappa < 10)]
    assert report["q_cost_excess@[1,10)"] == pytest.approx(math.log(2.0) - band.mean(), abs=1e-5)


def test_start_state_cost_values_by_hand(tmp_path, data_file, capsys):
    from ccac.algos.ccac.diagnostics import start_state_cost_values

    out = tmp_path / "run"
    train("ccac", data_file, out, steps=3, seed=0, device="cpu", progress=False,
          overrides=TINY_OVERRIDES + ["ood_source=offline"])
    algo, data = load_policy(out), dataset.load(data_file)
    algo.cost_critic = _OffsetCostCritic(algo.obs_dim, offset=0.0, spread=0.0)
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
    algo.cost_critic = _OffsetCostCritic(algo.obs_dim, offset=0.3)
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
    algo.cost_critic_target = _OffsetCostCritic(OBS_DIM, offset=2.0)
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


def _zero_output(critic):
    with torch.no_grad():
        critic.net.layers[-1].weight.zero_()
        critic.net.layers[-1].bias.zero_()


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
        _zero_output(critic)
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
    _zero_output(direct.cost_critic)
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
    label.cost_critic_target = _OffsetCostCritic(OBS_DIM, offset=2.0)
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
