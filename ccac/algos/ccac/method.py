"""CCAC: Constraint-Conditioned Actor-Critic (ICLR 2025), as the paper and its authors' code run it.

One policy pi(a | s, kappa) for every cost budget kappa. Both critics and the actor take kappa as
an input; the cost critic is pushed *up* on state-action pairs that are out of distribution for
the budget (pairs of trajectories that spent more than kappa), so the actor, which keeps
Q_c(s, a, kappa) <= kappa, steers away from them. The pairs are decoded by the CVAE and
flagged by its classifier (``ccac.algos.ccac.generator``; ``ccac train-generator``
pre-trains them); the paper's ablation of Fig. 5 takes them from the batch itself, both, or
neither (``ood_source``).

This file reads in the order of docs/reference/ccac.md: the losses as pure functions of tensors, the OOD
pairs, then the algorithm, whose ``update`` is one step in the reference code's order: the
generator's fine-tuning step, reward critic, cost critic (+ lambda_c), actor (+ lambda_a),
Polyak averaging. Where the paper and the authors' code differ, the default is the code's and
the paper's reading is a setting: ``generator_mode`` (fine-tuned beside the policy, or frozen),
``epsilon`` (kappa per row, or a number), ``lambda_c`` (a network of kappa, or a scalar) and
``multiplier_optimizer`` (one Adam for both multipliers, or one each). The departures from
both are in ``ccac.algos.ccac.variants``: each overrides one of the steps below that are
methods (``cost_values``, ``aggregate_cost``, ``cost_target``, ``ood_candidates``,
``ood_threshold``, ``cost_multiplier``, ``actor_cost_bound``, ``actor_multiplier``,
``actor_objective``, ``relabel``).

Implementation choices that do not change the maths (why each is safe):

* Q_r, Q_c and lambda_c share one backward pass: their losses involve disjoint parameters and
  every cross term is detached, so the gradients equal those of three separate passes.
  The same holds for the actor and lambda_a.
* One actor sample a' ~ pi(s', kappa') feeds both Bellman targets (the reference code draws
  one per critic; both draws have the same distribution, so the expected losses are equal).
* The dataset pairs and the OOD pairs go through the cost critic in one forward pass.
* The actor loss differentiates through critics whose weights it must not train; their
  parameters enter detached, which skips the weight gradients instead of computing and
  discarding them.
* On a CPU the flagged OOD pairs are gathered (fewer rows through critic and multiplier), and
  the multiplier networks run once per distinct budget of the batch; on a GPU all candidates go
  through with a 0/1 mask and every row through the multipliers, because a data-dependent
  number of rows would synchronise the device every step. Both give the same losses.

Where this code knowingly differs from the reference: with no flagged pair in a batch the
reference steps no multiplier in the critic phase, this code steps lambda_c on its L2 term
(knowing that there is none would need the flag count on the host, a device sync per step).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from ccac.algos.base import Algorithm
from ccac.algos.ccac.config import GENERATED_SOURCES, CCACConfig
from ccac.algos.ccac.diagnostics import evaluation_metrics
from ccac.algos.ccac.generator import GeneratorTrainer
from ccac.algos.ccac.generator_file import check_matches, load_generator
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import (
    EnsembleCritic,
    KappaScale,
    MultiplierNet,
    ScalarMultiplier,
    SquashedGaussianActor,
    fused_adam,
    mlp,
)


# ---------------------------------------------------------------------------------------------
# Losses: pure functions of tensors. Ensemble outputs are (E, B); aggregated values are (B,).


def td_target(signal: torch.Tensor, done: torch.Tensor, next_value: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """signal + gamma (1 - done) next_value: no bootstrapping past the end of an episode."""
    return signal + gamma * (1.0 - done) * next_value


def ensemble_mse(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over members of each member's MSE to the shared target (Eq. 7's critic loss)."""
    return (q - target).pow(2).mean(dim=1).sum()


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the rows where ``mask`` is true (all rows if None); exactly 0 over no rows.

    The exact zero is what makes the OOD term vanish when nothing is flagged, without a branch
    on a device value."""
    if mask is None:
        return values.sum() / max(values.numel(), 1)
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp(min=1)


def l2_penalty(params: list[torch.Tensor], coef: float) -> torch.Tensor:
    return coef * sum(p.pow(2).sum() for p in params)


def reward_critic_loss(q_reward: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 7 (no conservatism term); ``target`` is y_r from ``td_target``."""
    return ensemble_mse(q_reward, target)


def cost_critic_loss(q_cost: torch.Tensor, target: torch.Tensor, q_ood: torch.Tensor | None,
                     lambda_ood: torch.Tensor | None, epsilon: torch.Tensor | float,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 5-6: Bellman error - mean_OOD[lambda_c(kappa) (min_j Q_c(s~, a~, kappa) - epsilon)].

    ``q_ood`` is the min over members on the OOD pairs (None: no OOD term), ``lambda_ood`` the
    multiplier at their budgets (detached here: the critic does not train it), ``mask`` which of
    the rows are flagged (None: all). Minimising raises Q_c on OOD pairs while lambda_c > 0."""
    bellman = ensemble_mse(q_cost, target)
    if q_ood is None:
        return bellman
    return bellman - masked_mean(lambda_ood.detach() * (q_ood - epsilon), mask)


def cost_multiplier_loss(lambda_ood: torch.Tensor, q_ood: torch.Tensor,
                         epsilon: torch.Tensor | float, mask: torch.Tensor | None,
                         params: list[torch.Tensor], l2: float) -> torch.Tensor:
    """mean_OOD[lambda_c(kappa) (Q_c.detached - epsilon)] + L2: lambda_c grows while OOD pairs
    have Q_c below epsilon (the constraint Q_c >= epsilon is violated) and shrinks otherwise.

    ``q_ood`` is the same min over members as in the critic loss (the reference code's
    ``predict`` returns that min for both uses). With no pair flagged only the L2 term is left;
    it is still stepped (the reference skips the multiplier's step then: deciding that would
    need the flag count on the host, a device sync per step)."""
    return masked_mean(lambda_ood * (q_ood.detach() - epsilon), mask) + l2_penalty(params, l2)


def actor_loss(q_reward_pi: torch.Tensor, q_cost_pi: torch.Tensor, lambda_a: torch.Tensor,
               bound: torch.Tensor) -> torch.Tensor:
    """Eq. 8: mean[-min_j Q_r + lambda_a(kappa).detached (min_j Q_c - kappa)] at a~ ~ pi(s, kappa).
    No entropy and no behaviour-cloning term (the reference); ``bound`` is kappa."""
    return actor_rows(q_reward_pi, q_cost_pi, lambda_a, bound).mean()


def actor_rows(q_reward_pi: torch.Tensor, q_cost_pi: torch.Tensor, lambda_a: torch.Tensor,
               bound: torch.Tensor) -> torch.Tensor:
    """Eq. 8 per row, before the mean."""
    return -q_reward_pi + lambda_a.detach() * (q_cost_pi - bound)


def actor_multiplier_loss(lambda_a: torch.Tensor, q_cost_pi: torch.Tensor, bound: torch.Tensor,
                          params: list[torch.Tensor], l2: float) -> torch.Tensor:
    """Eq. 9: mean[-lambda_a(kappa) (Q_c.detached - kappa)] + L2: lambda_a grows while the
    actor's Q_c exceeds its bound (kappa in Eq. 9, as in ``actor_loss``) and shrinks
    otherwise. ``q_cost_pi`` is the actor loss's min over members at a~ ~ pi(s, kappa), before
    the actor's step."""
    return (-lambda_a * (q_cost_pi.detach() - bound)).mean() + l2_penalty(params, l2)


def expectile_loss(diff: torch.Tensor, tau: float) -> torch.Tensor:
    """IQL's value loss on diff = Q - V: mean |tau - 1(diff < 0)| diff^2. With tau > 0.5, V
    tracks an upper expectile of Q over the dataset's actions."""
    weight = torch.where(diff < 0, 1.0 - tau, tau)
    return (weight * diff.pow(2)).mean()


# ---------------------------------------------------------------------------------------------
# OOD pairs for the cost critic


@dataclass
class OODPairs:
    """Candidate pairs, each with the budget it may be OOD for: cost-critic input rows
    ``[s~, kappa, a~]`` (N, in), those budgets ``kappa`` (N,), ``flagged`` (N,) bool: the
    pairs the constraint Q_c(s~, a~, kappa) >= epsilon applies to, and ``baseline`` (N,): what
    epsilon = "data" starts from, the cost critic at the data's own action at the pair's state
    where the pair has one (the actor's pairs), else kappa."""

    inputs: torch.Tensor
    kappa: torch.Tensor
    flagged: torch.Tensor
    baseline: torch.Tensor


def draw_partners(rows: int, rng: torch.Generator | None, device) -> torch.Tensor:
    return torch.randint(rows, (rows,), generator=rng, device=device)


def offline_ood_pairs(batch: Batch, rng: torch.Generator | None,
                      kappa_feature: torch.Tensor | None = None,
                      partner: torch.Tensor | None = None) -> OODPairs:
    """Pair each element i with a random batch element j; j's own (s, a) is OOD for budget
    kappa_i when kappa_j > kappa_i (it comes from a trajectory that went on to spend more).

    One partner per element keeps this O(B) instead of comparing all B^2 pairs; over steps
    every element still meets every kind of partner. ``kappa_feature`` is kappa as the
    critic sees it (default: raw); ``partner`` gives the partners (``draw_partners``')."""
    if partner is None:
        partner = draw_partners(len(batch), rng, batch.kappa.device)
    feature = batch.kappa if kappa_feature is None else kappa_feature
    inputs = torch.cat([batch.obs[partner], feature[:, None], batch.act[partner]], dim=1)
    return OODPairs(inputs, batch.kappa, batch.kappa[partner] > batch.kappa, batch.kappa)


def generated_ood_pairs(generator, batch: Batch, rng: torch.Generator | None,
                        kappa_feature: torch.Tensor | None = None,
                        z: torch.Tensor | None = None) -> OODPairs:
    """One decoded pair per element, for that element's budget; flagged by the classifier
    (h(s~, a~ | kappa) > threshold). The generator takes raw budgets; ``kappa_feature`` is
    kappa as the critic sees it (default: raw); ``z`` gives the latents."""
    s, a = generator.sample(batch.kappa, rng, z)
    flagged = generator.is_ood(s, a, batch.kappa)
    feature = batch.kappa if kappa_feature is None else kappa_feature
    return OODPairs(torch.cat([s, feature[:, None], a], dim=1), batch.kappa, flagged, batch.kappa)


def concat_pairs(parts: list[OODPairs]) -> OODPairs:
    if len(parts) == 1:
        return parts[0]
    return OODPairs(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(OODPairs)))


# ---------------------------------------------------------------------------------------------
# The algorithm


class Draws(NamedTuple):
    """One update's random draws, made up front (``CCAC.draw``) where a stacked run steps K
    runs through one call; None where the run's settings make no such draw."""

    cvae: torch.Tensor | None       # (B, latent): the fine-tuned CVAE step's noise   (self.rng)
    pick: torch.Tensor | None       # (1,): the classifier step's reference row        (self.rng)
    ood_latent: torch.Tensor | None  # (B, latent): the generated OOD pairs' latents   (self.rng)
    partner: torch.Tensor | None    # (B,): the offline OOD pairs' partners            (self.rng)
    next_action: torch.Tensor       # (B, act): a' ~ pi(s', kappa') in the targets     (global)
    action: torch.Tensor            # (B, act): a~ ~ pi(s, kappa) in the actor's loss  (global)


class MissingGeneratorError(ValueError):
    """The configured OOD source needs a generator file and none was given."""


class CCAC(Algorithm):
    name = "ccac"
    Config = CCACConfig
    critic_class = EnsembleCritic  # (in, members, hidden, positive) -> (B, in) -> (E, B)

    def __init__(self, config: CCACConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim,) * c.hidden_layers
        critic_in = obs_dim + 1 + act_dim  # [s, kappa, a]
        self.actor = SquashedGaussianActor(obs_dim + 1, act_dim, hidden).to(self.device)
        self.reward_critic = self.critic_class(critic_in, c.reward_critics, hidden,
                                               positive=self.critic_is_positive(cost=False)
                                               ).to(self.device)
        self.cost_critic = self.critic_class(critic_in, c.cost_critics, hidden,
                                             positive=self.critic_is_positive(cost=True)
                                             ).to(self.device)
        self.reward_critic_target = copy.deepcopy(self.reward_critic).requires_grad_(False)
        self.cost_critic_target = copy.deepcopy(self.cost_critic).requires_grad_(False)
        multiplier_hidden = (c.multiplier_hidden_dim,) * c.multiplier_hidden_layers
        self.lambda_c = (MultiplierNet(multiplier_hidden) if c.lambda_c == "network"
                         else ScalarMultiplier()).to(self.device)
        self.lambda_a = MultiplierNet(multiplier_hidden).to(self.device)
        # kappa as the networks see it: raw in the paper (a variant may rescale it).
        self.kappa_scale = self._make_kappa_scale().to(self.device)

        self.nets = {"actor": self.actor, "reward_critic": self.reward_critic,
                     "cost_critic": self.cost_critic,
                     "reward_critic_target": self.reward_critic_target,
                     "cost_critic_target": self.cost_critic_target,
                     "lambda_c": self.lambda_c, "lambda_a": self.lambda_a,
                     "kappa_scale": self.kappa_scale}
        self.optimizers = {"actor": fused_adam(self.actor.parameters(), c.actor_lr),
                           "reward_critic": fused_adam(self.reward_critic.parameters(),
                                                       c.critic_lr),
                           "cost_critic": fused_adam(self.cost_critic.parameters(), c.critic_lr)}
        if c.multiplier_optimizer == "shared":
            # The reference's one Adam over both multipliers. Its gradients are zeroed, not
            # dropped, before each pass: the multiplier whose loss is not in the pass still
            # takes Adam's momentum step, as torch < 2.0's zero_grad() did in the reference.
            self.optimizers["multipliers"] = fused_adam(
                [*self.lambda_c.parameters(), *self.lambda_a.parameters()], c.multiplier_lr)
            self.grads_zeroed_not_dropped = frozenset({"multipliers"})
            self._multiplier_optimizers = ("multipliers", "multipliers")
        else:
            self.optimizers["lambda_c"] = fused_adam(self.lambda_c.parameters(), c.multiplier_lr)
            self.optimizers["lambda_a"] = fused_adam(self.lambda_a.parameters(), c.multiplier_lr)
            self._multiplier_optimizers = ("lambda_c", "lambda_a")
        self.value = None
        if c.reward_critic == "iql":
            # V(s, kappa) >= 0 like the critics it summarises; (B, obs + 1) -> (B,).
            self.value = nn.Sequential(mlp(obs_dim + 1, 1, hidden), nn.Softplus(),
                                       nn.Flatten(0)).to(self.device)
            self.nets["value"] = self.value
            self.optimizers["value"] = fused_adam(self.value.parameters(), c.critic_lr)

        targets = [self.reward_critic_target, self.cost_critic_target]
        onlines = [self.reward_critic, self.cost_critic]
        self._polyak_pairs = ([p for net in targets for p in net.parameters()],
                              [p for net in onlines for p in net.parameters()])
        # The generator's noise and the offline partners come from a stream of our own, seeded
        # from torch's global one (which the training loop seeds) and checkpointed with us.
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(torch.randint(2**62, ())))
        self.generator = None
        self.generator_trainer = None
        # See the module docstring: data-dependent shapes are free on a CPU, a sync on a GPU.
        self.gather_ood = self.device.type == "cpu"
        self.dedupe_kappa = self.device.type == "cpu"

    # Read at each call, not kept: a stacked run swaps the networks' weights in for its call.
    @property
    def _lambda_c_params(self) -> list[torch.Tensor]:
        return list(self.lambda_c.parameters())

    @property
    def _lambda_a_params(self) -> list[torch.Tensor]:
        return list(self.lambda_a.parameters())

    def critic_is_positive(self, cost: bool) -> bool:
        """Both critics end in a softplus: Q >= 0."""
        return True

    def _make_kappa_scale(self) -> KappaScale:
        return KappaScale()

    # -- the generator ---------------------------------------------------------------------------
    def attach_generator(self, generator, data: Dataset | None = None) -> None:
        """Use a generator (a ``Generator`` or the path of a G.pt) for the OOD pairs. Only
        training needs one: a loaded policy acts without it. With ``data``, the generator is
        checked to fit its task and dimensions. Sources without generated pairs (offline, none)
        ignore it, so one command line can serve every ablation."""
        if not self.config.uses_generator:
            return
        finetune = self.config.generator_mode == "finetune"
        if isinstance(generator, (str, bytes)) or hasattr(generator, "__fspath__"):
            generator = load_generator(generator, self.device, trainable=finetune, data=data)
        else:
            if data is not None:
                check_matches(generator, data)
            generator = generator.to(self.device)
            generator = generator.requires_grad_(True).train() if finetune else generator.freeze()
        if (generator.obs_dim, generator.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError(f"generator is for obs/act dims ({generator.obs_dim}, "
                             f"{generator.act_dim}), the policy for ({self.obs_dim}, "
                             f"{self.act_dim})")
        self.generator = generator
        if finetune:
            # Registered so checkpoints carry the fine-tuned weights and their optimiser state.
            self.generator_trainer = GeneratorTrainer(generator)
            self.nets["generator"] = generator
            for name, optimizer in self.generator_trainer.optimizers.items():
                self.optimizers[f"generator_{name}"] = optimizer

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        # Checked here, before the first step, rather than in __init__: load_policy builds the
        # algorithm without a generator, and acting needs none.
        if self.config.uses_generator and self.generator is None:
            raise MissingGeneratorError(
                f"{self.name} with {self.generator_need()} needs a generator: give --generator "
                f"G.pt (from `ccac train-generator`), or set {self.generator_free()}")
        return data

    def generator_need(self) -> str:
        """The setting that makes this run decode OOD pairs (for the error without a G.pt)."""
        return f"ood_source={self.config.ood_source}"

    def generator_free(self) -> str:
        return "ood_source=offline or none"

    # -- one gradient step -------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        metrics: dict[str, torch.Tensor] = {}
        if self.generator_trainer is not None:
            # The reference code's order: generator first, then the policy's networks.
            metrics.update({f"generator_{k}": v
                            for k, v in self.generator_trainer.update(batch, self.rng).items()})
        batch = self.relabel(batch)
        x = self.policy_input(batch)
        metrics.update(self._critic_step(batch, x))
        metrics.update(self._actor_step(batch, x))
        with torch.no_grad():
            torch._foreach_lerp_(*self._polyak_pairs, self.config.tau)
        return metrics

    def relabel(self, batch: Batch) -> Batch:
        """The budgets a batch is trained at: each row's own kappa label in the paper."""
        return batch

    def draw(self, rows: int, generator: torch.Generator | None = None) -> Draws:
        """The draws of one ``update`` of ``rows`` transitions, made up front as a stacked run
        makes them: from ``self.rng`` and from ``generator`` (a stand-in for torch's global
        one), each in the order ``update`` draws from it in place. Only ``ccac`` itself: a
        variant's own draws (relabelled budgets, the actor's OOD pairs) are not here."""
        c, d, rng = self.config, self.device, self.rng
        finetune = self.generator_trainer is not None
        cvae = self.generator.cvae.draw_noise(rows, rng, d) if finetune else None
        pick = self.generator_trainer.draw_pick(rows, rng, d) if finetune else None
        latents = (self.generator.draw_latents(rows, rng, d)
                   if c.ood_source in GENERATED_SOURCES else None)
        partners = draw_partners(rows, rng, d) if c.ood_source in ("offline", "both") else None
        shape = (rows, self.act_dim)
        return Draws(cvae, pick, latents, partners,
                     next_action=torch.randn(shape, generator=generator, device=d),
                     action=torch.randn(shape, generator=generator, device=d))

    def policy_input(self, batch: Batch) -> torch.Tensor:
        """[s, kappa] as the actor and the critics see it."""
        return torch.cat([batch.obs, self.kappa_scale(batch.kappa)[:, None]], dim=1)

    @torch.no_grad()
    def targets(self, batch: Batch, draws: Draws | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(y_r, y_c): the Bellman targets, bootstrapped at (s', a' ~ pi(s', kappa'), kappa'),
        the next budget being the cost-to-go after the step; y_r from V(s', kappa') with IQL.
        ``draws``: a stacked run's (None: drawn here)."""
        c = self.config
        next_x = torch.cat([batch.next_obs, self.kappa_scale(batch.next_kappa)[:, None]], dim=1)
        noise = None if draws is None else draws.next_action
        next_xa = torch.cat([next_x, self.actor.sample(next_x, noise=noise)], dim=1)
        if self.value is None:
            next_reward = self.reward_critic_target(next_xa).min(0).values
        else:
            next_reward = self.value(next_x)
        reward_target = td_target(c.reward_scale * batch.reward, batch.done, next_reward, c.gamma)
        return reward_target, self.cost_target(batch, next_x, next_xa)

    def cost_target(self, batch: Batch, next_x: torch.Tensor, next_xa: torch.Tensor
                    ) -> torch.Tensor:
        """y_c = c + gamma (1 - done) min_j target Q_c^j(s', a' ~ pi(s', kappa'), kappa'), with
        ``next_xa`` the critic input at (s', a', kappa')."""
        next_cost = self.aggregate_cost(
            self.cost_values(next_xa, batch.next_kappa, self.cost_critic_target))
        return td_target(batch.cost, batch.done, next_cost, self.config.cost_discount)

    def _critic_step(self, batch: Batch, x: torch.Tensor) -> dict[str, torch.Tensor]:
        losses, metrics = self.critic_losses(batch, x)
        self.step(self.critic_optimizers, sum(losses.values()))
        return metrics

    @property
    def critic_optimizers(self) -> tuple[str, ...]:
        """What the critic pass steps. Without OOD pairs lambda_c has no loss, and the
        reference then steps no multiplier."""
        multiplier = (self._multiplier_optimizers[0],) if self.makes_ood_pairs else ()
        return ("value", "reward_critic", "cost_critic", *multiplier)

    def critic_losses(self, batch: Batch, x: torch.Tensor, draws: Draws | None = None
                      ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """(the critic pass's losses, its metrics) at policy inputs ``x`` = [s, kappa]."""
        c = self.config
        xa = torch.cat([x, batch.act], dim=1)
        reward_target, cost_target = self.targets(batch, draws)
        with torch.no_grad():
            pairs = self._ood_pairs(batch, draws)
            candidates = None if pairs is None else pairs.flagged.numel()
            if pairs is not None and self.gather_ood:
                keep = pairs.flagged.nonzero().squeeze(1)
                pairs = OODPairs(*(getattr(pairs, f.name)[keep] for f in fields(OODPairs)))
            mask = None if pairs is None or self.gather_ood else pairs.flagged

        losses = {}
        if self.value is not None:
            with torch.no_grad():
                q_data_target = self.reward_critic_target(xa).min(0).values
            losses["loss_value"] = expectile_loss(q_data_target - self.value(x), c.iql_tau)
        q_reward = self.reward_critic(xa)
        losses["loss_reward_critic"] = reward_critic_loss(q_reward, reward_target)

        n = len(batch)
        if pairs is None:
            q_cost = self.cost_values(xa, batch.kappa)
            losses["loss_cost_critic"] = cost_critic_loss(q_cost, cost_target, None, None, 0.0)
        else:
            q_all = self.cost_values(torch.cat([xa, pairs.inputs]),
                                     torch.cat([batch.kappa, pairs.kappa]))
            q_cost, q_ood = q_all[:, :n], q_all[:, n:].min(0).values
            epsilon = self.ood_threshold(pairs.kappa, pairs.baseline)
            lambda_ood, losses["loss_lambda_c"] = self.cost_multiplier(pairs.kappa, q_ood,
                                                                       epsilon, mask)
            losses["loss_cost_critic"] = cost_critic_loss(q_cost, cost_target, q_ood, lambda_ood,
                                                          epsilon, mask)

        metrics = {name: loss.detach() for name, loss in losses.items()}
        with torch.no_grad():
            metrics["q_reward_data"] = q_reward.min(0).values.mean()
            metrics["q_cost_data"] = q_cost.min(0).values.mean()
            if pairs is not None:
                flagged = pairs.flagged.sum() if mask is None else mask.sum()
                metrics["ood_share"] = flagged / candidates
                # Means over the flagged pairs (0 in a step that flags none): their Q_c next to
                # their budgets shows whether the constraint Q_c >= epsilon holds.
                metrics["ood_q_cost"] = masked_mean(q_ood, mask)
                metrics["ood_kappa"] = masked_mean(pairs.kappa, mask)
                metrics["lambda_c"] = masked_mean(lambda_ood, mask)
        return losses, metrics

    def _ood_pairs(self, batch: Batch, draws: Draws | None = None) -> OODPairs | None:
        parts = self.ood_candidates(batch, self.kappa_scale(batch.kappa), draws)
        return concat_pairs(parts) if parts else None

    def ood_candidates(self, batch: Batch, feature: torch.Tensor, draws: Draws | None = None
                       ) -> list[OODPairs]:
        """The candidate OOD pairs of ``ood_source`` (``feature``: kappa as the critic sees
        it): decoded by the CVAE, the batch's own partners, both, or none."""
        parts = []
        if self.config.ood_source in GENERATED_SOURCES:
            parts.append(generated_ood_pairs(self.generator, batch, self.rng, feature,
                                             None if draws is None else draws.ood_latent))
        if self.config.ood_source in ("offline", "both"):
            parts.append(offline_ood_pairs(batch, self.rng, feature,
                                           None if draws is None else draws.partner))
        return parts

    @property
    def makes_ood_pairs(self) -> bool:
        return self.config.ood_source != "none"

    def ood_threshold(self, kappa: torch.Tensor, baseline: torch.Tensor | None = None
                      ) -> torch.Tensor | float:
        """epsilon of the OOD constraint Q_c(s~, a~, kappa) >= epsilon for pairs of budget
        kappa: kappa itself (the reference; a flagged pair is pushed exactly onto the actor's
        own bound Q_c <= kappa), or the constant ``epsilon`` (the paper's threshold)."""
        constant = self.config.constant_epsilon
        return kappa if constant is None else constant

    def cost_multiplier(self, kappa: torch.Tensor, q_ood: torch.Tensor,
                        epsilon: torch.Tensor | float, mask: torch.Tensor | None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """(lambda_c at the pairs' budgets, lambda_c's loss)."""
        lambda_ood = self._multiplier(self.lambda_c, kappa)
        return lambda_ood, cost_multiplier_loss(lambda_ood, q_ood, epsilon, mask,
                                                self._lambda_c_params, self.config.multiplier_l2)

    def _actor_step(self, batch: Batch, x: torch.Tensor) -> dict[str, torch.Tensor]:
        loss, metrics = self.actor_losses(batch, x)
        self.step(("actor", self._multiplier_optimizers[1]), loss)
        return metrics

    def actor_losses(self, batch: Batch, x: torch.Tensor, draws: Draws | None = None
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(the actor's and lambda_a's loss together, the pass's metrics)."""
        noise = None if draws is None else draws.action
        xa_pi = torch.cat([x, self.actor.sample(x, noise=noise)], dim=1)
        q_reward_pi = self.reward_critic(xa_pi, detach_params=True).min(0).values
        q_cost_pi = self.aggregate_cost(self.cost_values(xa_pi, batch.kappa,
                                                         detach_params=True))
        bound = self.actor_cost_bound(batch, x)
        lambda_a, loss_lambda_a = self.actor_multiplier(batch.kappa, q_cost_pi, bound)
        loss_actor = self.actor_objective(q_reward_pi, q_cost_pi, lambda_a, bound,
                                          xa_pi[:, -self.act_dim:], batch)
        return loss_actor + loss_lambda_a, {
            "loss_actor": loss_actor.detach(), "loss_lambda_a": loss_lambda_a.detach(),
            "q_reward_pi": q_reward_pi.detach().mean(), "q_cost_pi": q_cost_pi.detach().mean(),
            "actor_bound": bound.mean(), "lambda_a": lambda_a.detach().mean()}

    @torch.no_grad()
    def actor_cost_bound(self, batch: Batch, x: torch.Tensor) -> torch.Tensor:
        """The bound the actor keeps its Q_c under, per row: kappa (Eq. 8)."""
        return batch.kappa

    def actor_multiplier(self, kappa: torch.Tensor, q_cost_pi: torch.Tensor,
                         bound: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(lambda_a at the rows' budgets, lambda_a's loss, Eq. 9)."""
        lambda_a = self._multiplier(self.lambda_a, kappa)
        return lambda_a, actor_multiplier_loss(lambda_a, q_cost_pi, bound,
                                               self._lambda_a_params, self.config.multiplier_l2)

    def actor_objective(self, q_reward_pi: torch.Tensor, q_cost_pi: torch.Tensor,
                        lambda_a: torch.Tensor, bound: torch.Tensor, act_pi: torch.Tensor,
                        batch: Batch) -> torch.Tensor:
        """The actor's loss (Eq. 8) at its actions ``act_pi`` for the batch's states."""
        return actor_loss(q_reward_pi, q_cost_pi, lambda_a, bound)

    def multiplier_constraint(self, net: nn.Module, kappa: torch.Tensor, gap: torch.Tensor
                              ) -> torch.Tensor:
        """A multiplier's loss without its L2 term, for ``gap`` > 0 where its constraint holds:
        mean[lambda * gap] (diagnostics read its gradient)."""
        return (self._multiplier(net, kappa) * gap).mean()

    # -- the critics' values ----------------------------------------------------------------------
    def cost_values(self, xa: torch.Tensor, kappa: torch.Tensor, critic: nn.Module | None = None,
                    detach_params: bool = False) -> torch.Tensor:
        """Q_c per member (E, B) at critic inputs ``xa`` = [s, kappa feature, a] whose raw
        budgets are ``kappa`` (B,); ``critic`` defaults to the online cost critic."""
        return (self.cost_critic if critic is None else critic)(xa, detach_params=detach_params)

    def aggregate_cost(self, q_cost: torch.Tensor) -> torch.Tensor:
        """Q_c over the ensemble (E, B) -> (B,) for the Bellman target and the actor: the
        minimum, as for the reward."""
        return q_cost.min(0).values

    def _multiplier(self, net: nn.Module, kappa: torch.Tensor, log: bool = False
                    ) -> torch.Tensor:
        """net(kappa) (``log``: its raw log lambda), evaluated once per distinct budget. Costs
        are mostly 0/1, so a batch's cost-to-go labels are a few dozen integers: the 512-unit
        multiplier networks then run on those only. Gathering the values back makes the
        gradient the sum over each budget's rows, the same as evaluating every row."""
        fn = net.log_lambda if log else net
        if not self.dedupe_kappa:
            return fn(self.kappa_scale(kappa))
        values, inverse = torch.unique(kappa, return_inverse=True)
        return fn(self.kappa_scale(values))[inverse]

    def evaluation_metrics(self, data: Dataset, budgets) -> dict[float, dict[str, float]]:
        """Training-curve figures per budget, from the dataset (``diagnostics``)."""
        return evaluation_metrics(self, data, budgets)

    # -- acting and state --------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        kappa = self.kappa_scale(self.as_tensor(kappa).reshape(-1, 1))
        x = torch.cat([self.as_tensor(obs), kappa], dim=1)
        return self.actor.sample(x, deterministic=True).cpu().numpy()

    def extra_state(self) -> dict:
        return {"rng": self.rng.get_state()}

    def load_extra_state(self, state: dict) -> None:
        if "rng" in state:
            self.rng.set_state(state["rng"])
