"""The departures from the paper's CCAC, each one setting of ``--algo ccac_variant``.

``CCACVariant`` is ``ccac.algos.ccac.method.CCAC`` with every departure as a setting of
:class:`~ccac.algos.ccac.config.CCACVariantConfig`, all off by default (then it computes
exactly what ``ccac`` does). Each departure overrides one step of the paper's update:

| setting | step overridden | what changes |
|---|---|---|
| ``kappa_input`` | ``_make_kappa_scale``, ``prepare_data`` | kappa rescaled as the networks see it |
| ``critic_output``, ``cost_critic_form`` | ``critic_is_positive``, ``cost_values`` | critics' output head; Q_c read as kappa + the network |
| ``cost_aggregate`` | ``aggregate_cost`` | mean or max over the cost members instead of min |
| ``cost_gamma``, ``cost_bootstrap`` | ``cost_target`` | the cost critic's discount; bootstrapping at the data's next action, or at none |
| ``policy_ood`` | ``ood_candidates`` | the actor's own flagged actions as OOD pairs too |
| ``epsilon=data``, ``epsilon_margin`` | ``ood_threshold`` | where the OOD push puts a flagged pair |
| ``multiplier_loss`` | ``cost_multiplier``, ``actor_multiplier`` | dual descent on log lambda |
| ``actor_bound`` | ``actor_cost_bound`` | the actor's bound measured at the data's action |
| ``bc_weight`` | ``actor_objective`` | a TD3+BC pull towards the batch's actions |
| ``kappa_relabel`` | ``relabel`` | rows trained at other rows' budgets |

docs/findings/ has what each was measured to do. ``CCACTuned`` (``--algo ccac_tuned``) is the
variant with the nine departures that config/experiments/compare.yaml measured together as its defaults.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from ccac.algos.ccac.config import CCACTunedConfig, CCACVariantConfig
from ccac.algos.ccac.method import (
    CCAC,
    Draws,
    OODPairs,
    actor_rows,
    l2_penalty,
    masked_mean,
)
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.nets import LOG_MULTIPLIER_MAX, LOG_MULTIPLIER_MIN, KappaScale

# ---------------------------------------------------------------------------------------------
# Losses


def log_multiplier_loss(log_lambda: torch.Tensor, gap: torch.Tensor, mask: torch.Tensor | None,
                        params: list[torch.Tensor], l2: float) -> torch.Tensor:
    """Projected dual descent on log lambda: mean[log_lambda * gap] + L2, where ``gap`` > 0
    means the constraint holds (lambda_c: Q_c(s~, a~) - epsilon; lambda_a: kappa - Q_c(s, a~)).

    The reference losses above are mean[lambda * gap]: their gradient in log lambda is
    lambda * gap, which vanishes with lambda, so a multiplier that once fell to ~0 (say while
    the critic was still small at initialisation) never rises again, however violated its
    constraint becomes. Here log lambda moves by the gap itself. Rows whose raw log lambda is
    past a bound and pushed further out get no gradient, so the output cannot wind up beyond
    [-20, 5] (the bound the multiplier applies) and come back late."""
    gap = gap.detach()
    beyond = (((log_lambda >= LOG_MULTIPLIER_MAX) & (gap < 0))
              | ((log_lambda <= LOG_MULTIPLIER_MIN) & (gap > 0)))
    step = torch.where(beyond, 0.0, gap)
    return masked_mean(log_lambda * step, mask) + l2_penalty(params, l2)


def bc_actor_loss(rows: torch.Tensor, bc_weight: float, act_pi: torch.Tensor,
                  act_data: torch.Tensor) -> torch.Tensor:
    """TD3+BC's form of Eq. 8 (``rows``, per row): the term is divided by its own detached
    mean magnitude, weighted, and ||a~ - a||^2 to the dataset's action is added. The batch's
    actions were taken by trajectories with this cost-to-go, so the pull is towards behaviour
    of the same budget; the normalisation keeps the pull's share fixed however large lambda_a
    or the critics grow."""
    scale = rows.abs().mean().detach().clamp(min=1e-6)
    return bc_weight * rows.mean() / scale + (act_pi - act_data).pow(2).sum(1).mean()


# ---------------------------------------------------------------------------------------------
# OOD pairs and budgets


def policy_ood_pairs(generator, actor, batch: Batch, kappa_feature: torch.Tensor,
                     baseline: torch.Tensor | None = None) -> OODPairs:
    """The actor's own action a~ ~ pi(s, kappa) at each batch state, flagged by the classifier
    h(s, a~ | kappa). The generated and offline pairs sit at other states than the ones the
    actor acts in, so they need not cover the actions it would take; these do. ``baseline``:
    Q_c at the batch's own action (default: kappa)."""
    x = torch.cat([batch.obs, kappa_feature[:, None]], dim=1)
    act = actor.sample(x)
    flagged = generator.is_ood(batch.obs, act, batch.kappa)
    return OODPairs(torch.cat([x, act], dim=1), batch.kappa, flagged,
                    batch.kappa if baseline is None else baseline)


def relabel_budgets(batch: Batch, share: float, rng: torch.Generator | None) -> Batch:
    """The batch with a random ``share`` of its rows given another row's kappa label as their
    budget, and the budget left after the step, max(0, budget - cost), as next_kappa.

    On its own label a row's budget is exactly what its trajectory went on to spend, so every
    (s, a) is seen with one budget, tied to the behaviour that collected it. At another budget
    the Bellman target c + Q(s', a' ~ pi(s', kappa'), kappa') is the actor's continuation under
    that budget, the way a rollout spends it (docs/reference/metrics.md). Partners' labels keep the budgets'
    distribution the data's."""
    n = len(batch)
    partner = torch.randint(n, (n,), generator=rng, device=batch.kappa.device)
    swap = torch.rand(n, generator=rng, device=batch.kappa.device) < share
    kappa = torch.where(swap, batch.kappa[partner], batch.kappa)
    next_kappa = torch.where(swap, (kappa - batch.cost).clamp(min=0.0), batch.next_kappa)
    return replace(batch, kappa=kappa, next_kappa=next_kappa)




# ---------------------------------------------------------------------------------------------
# The algorithm


class CCACVariant(CCAC):
    name = "ccac_variant"
    Config = CCACVariantConfig

    def critic_is_positive(self, cost: bool) -> bool:
        # The residual form's network is the excess over kappa, of either sign: no softplus.
        return (self.config.critic_output == "softplus"
                and not (cost and self.config.cost_critic_form == "residual"))

    def _make_kappa_scale(self) -> KappaScale:
        return KappaScale(log=self.config.kappa_input == "log")

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        data = super().prepare_data(data, source)
        if self.config.kappa_input in ("normalised", "log"):
            self.kappa_scale.set_from_max(float(np.max(data.kappa, initial=0.0)))
        return data

    def generator_need(self) -> str:
        if self.config.ood_source in ("cvae", "both"):
            return super().generator_need()
        return "policy_ood=true"

    def generator_free(self) -> str:
        return super().generator_free() + " and policy_ood=false"

    def relabel(self, batch: Batch) -> Batch:
        if self.config.kappa_relabel > 0:
            return relabel_budgets(batch, self.config.kappa_relabel, self.rng)
        return batch

    def cost_target(self, batch: Batch, next_x: torch.Tensor, next_xa: torch.Tensor
                    ) -> torch.Tensor:
        """``cost_bootstrap=data`` bootstraps y_c at the data's next action: Q_c then evaluates
        the behaviour of the budget (SARSA, in-sample like IQL's V), and no target reads the
        critic at an action the actor chose. It does not stop the OOD push from lifting Q_c on
        the data through the shared network.

        ``cost_bootstrap=label`` does not bootstrap: y_c is the pair's kappa label, the cost
        its trajectory went on to collect, the Monte-Carlo target whose fixed point the data
        bootstrap shares. Undiscounted, the bootstrapped targets pin Q_c only at the episodes'
        last steps: a constant added to Q_c meets every other target, so the OOD push can lift
        Q_c on the data at almost no Bellman cost, and the actor's bound Q_c <= kappa becomes
        infeasible everywhere. The label fixes Q_c at every data pair."""
        if self.config.cost_bootstrap == "label":
            return batch.kappa
        if self.config.cost_bootstrap == "data":
            next_xa = torch.cat([next_x, batch.next_act], dim=1)
        return super().cost_target(batch, next_x, next_xa)

    def ood_candidates(self, batch: Batch, feature: torch.Tensor, draws: Draws | None = None
                       ) -> list[OODPairs]:
        parts = super().ood_candidates(batch, feature, draws)
        if self.config.policy_ood:
            baseline = None
            if self.config.epsilon == "data":
                x = torch.cat([batch.obs, feature[:, None]], dim=1)
                baseline = self._cost_at_data_action(batch, x)
            parts.append(policy_ood_pairs(self.generator, self.actor, batch, feature, baseline))
        return parts

    @property
    def makes_ood_pairs(self) -> bool:
        return super().makes_ood_pairs or self.config.policy_ood

    def ood_threshold(self, kappa: torch.Tensor, baseline: torch.Tensor | None = None
                      ) -> torch.Tensor | float:
        """``epsilon_margin`` > 0 puts a flagged pair past the actor's bound by a fixed number
        of cost units. ``epsilon=data`` starts from the pairs' ``baseline`` instead (kappa
        where not given): for the actor's flagged actions, the critic's value at the data's
        action at the same state, the bound the actor keeps with ``actor_bound=data``. A
        margin past kappa stops separating anything once the push has raised Q_c everywhere
        above kappa + margin; a margin past the data action's value keeps the flagged actions
        costlier than what the data did there."""
        c = self.config
        if c.epsilon == "data":
            base = kappa if baseline is None else baseline
        else:
            base = super().ood_threshold(kappa, baseline)
        return base + c.epsilon_margin

    def cost_multiplier(self, kappa, q_ood, epsilon, mask):
        if self.config.multiplier_loss != "log":
            return super().cost_multiplier(kappa, q_ood, epsilon, mask)
        return self._log_multiplier(self.lambda_c, kappa, q_ood - epsilon, mask,
                                    self._lambda_c_params)

    def actor_multiplier(self, kappa, q_cost_pi, bound):
        if self.config.multiplier_loss != "log":
            return super().actor_multiplier(kappa, q_cost_pi, bound)
        return self._log_multiplier(self.lambda_a, kappa, bound - q_cost_pi, None,
                                    self._lambda_a_params)

    def _log_multiplier(self, net, kappa, gap, mask, params):
        """(lambda, its loss) under ``multiplier_loss=log``; ``gap`` > 0 where the constraint
        holds."""
        log_lambda = self._multiplier(net, kappa, log=True)
        value = log_lambda.clamp(LOG_MULTIPLIER_MIN, LOG_MULTIPLIER_MAX).exp()
        return value, log_multiplier_loss(log_lambda, gap, mask, params, self.config.multiplier_l2)

    def multiplier_constraint(self, net, kappa, gap):
        if self.config.multiplier_loss != "log":
            return super().multiplier_constraint(net, kappa, gap)
        return log_multiplier_loss(self._multiplier(net, kappa, log=True), gap, None, [], 0)

    def actor_objective(self, q_reward_pi, q_cost_pi, lambda_a, bound, act_pi, batch):
        if self.config.bc_weight <= 0:
            return super().actor_objective(q_reward_pi, q_cost_pi, lambda_a, bound, act_pi,
                                           batch)
        return bc_actor_loss(actor_rows(q_reward_pi, q_cost_pi, lambda_a, bound),
                             self.config.bc_weight, act_pi, batch.act)

    @torch.no_grad()
    def actor_cost_bound(self, batch: Batch, x: torch.Tensor) -> torch.Tensor:
        """With ``actor_bound=data``, the cost critic's own value at the batch's action,
        Q_c(s, a, kappa), aggregated like the actor's.

        On the data a pair's kappa label is its cost-to-go, so an exact critic gives
        Q_c(s, a, kappa) = kappa there and both bounds agree. A fitted critic is off by an
        amount that varies with the state (the OOD push bleeds into its neighbours, the
        ensemble's aggregate has a bias); against kappa that offset can make the bound
        infeasible at every action, and the multiplier then saturates. Measured against the
        data's own action, an offset shared by all actions at a state cancels: the actor may do
        what the trajectories of that budget did, and must not pick actions the critic rates
        costlier.

        It is still a bound on the episode's cost: by the performance difference lemma
        (undiscounted), J_c(pi) - J_c(beta) = sum_t E_beta[Q_c^pi(s_t, pi) - Q_c^pi(s_t, a_t)]
        over the states and actions of the behaviour beta, here the trajectories whose
        cost-to-go was kappa, so keeping every term <= 0 keeps pi's cost at most beta's,
        kappa."""
        if self.config.actor_bound == "kappa":
            return super().actor_cost_bound(batch, x)
        return self._cost_at_data_action(batch, x)

    @torch.no_grad()
    def _cost_at_data_action(self, batch: Batch, x: torch.Tensor) -> torch.Tensor:
        """Q_c(s, a, kappa) at the batch's own action, aggregated like the actor's: the
        reference value of both ``actor_bound=data`` and ``epsilon=data``."""
        return self.aggregate_cost(self.cost_values(torch.cat([x, batch.act], dim=1),
                                                    batch.kappa))

    def cost_values(self, xa: torch.Tensor, kappa: torch.Tensor, critic: nn.Module | None = None,
                    detach_params: bool = False) -> torch.Tensor:
        """``cost_critic_form=residual`` reads the network as the excess of the cost-to-go
        over the budget: Q_c = kappa + net. A dataset pair's kappa label is its own
        cost-to-go, so on the data the Bellman targets are met by net = 0 exactly
        (undiscounted, bootstrapped at the data's next action: c + kappa' = kappa), and the
        network's capacity goes to where the OOD push lifts Q_c above the budget. The direct
        form must learn the identity in kappa from scratch at every state."""
        q = super().cost_values(xa, kappa, critic, detach_params)
        return q + kappa if self.config.cost_critic_form == "residual" else q

    def aggregate_cost(self, q_cost: torch.Tensor) -> torch.Tensor:
        """The reference's min is optimistic for a cost: an action one member underrates looks
        cheap. ``max`` is the pessimistic choice, but its bias compounds through the Bellman
        targets; ``mean`` sits between. The OOD term always takes the min: pushing the lowest
        member up is what raises every member over time."""
        if self.config.cost_aggregate == "max":
            return q_cost.max(0).values
        if self.config.cost_aggregate == "mean":
            return q_cost.mean(0)
        return super().aggregate_cost(q_cost)


class CCACTuned(CCACVariant):
    """The nine departures of config/experiments/compare.yaml, with a frozen generator, as defaults."""

    name = "ccac_tuned"
    Config = CCACTunedConfig
