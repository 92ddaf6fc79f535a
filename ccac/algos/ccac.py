"""CCAC: Constraint-Conditioned Actor-Critic (ICLR 2025; docs/ccac.md).

One policy pi(a | s, kappa) for every cost budget kappa. Both critics and the actor take kappa as
an input; the cost critic is pushed *up* on state-action pairs that are out of distribution for
the budget (pairs of trajectories that spent more than kappa), so the actor, which keeps
Q_c(s, a, kappa) <= kappa, steers away from them. Where those OOD pairs come from is the
``ood_source`` option: decoded by the CVAE and flagged by its classifier (the paper;
``ccac train-generator`` pre-trains them), taken from the batch itself, both, or neither.

The defaults are the recipe behind the paper's numbers, the reference code's where the paper
is silent: the generator keeps training one step per policy step on the same batch
(``generator_mode=finetune``; ``frozen`` uses the pre-trained one as it is), and one Adam
moves both multipliers (``multiplier_optimizer=shared``), its gradients zeroed rather than
dropped, so each multiplier also takes a momentum step on the other's turn (``separate``:
one Adam each). Every other option departs from the paper (all off by default):
``policy_ood`` adds the actor's own actions at the batch's states that the classifier
flags, ``bc_weight`` pulls the actor towards the batch's actions, ``epsilon_margin`` pushes
flagged pairs past the actor's bound instead of onto it, ``cost_bootstrap=data`` bootstraps
the cost target at the data's next action (``label``: no bootstrap, the kappa label is the
target), ``cost_critic_form=residual`` reads Q_c as kappa plus the network, ``actor_bound=data``
/ ``epsilon=data`` measure the actor's bound and the OOD push against the critic's value at the
batch's own action rather than against kappa, and ``kappa_relabel`` trains a share of the rows
at other rows' budgets. docs/findings.md has what each was measured to do; the default grid's
``ccac_tuned`` entry uses nine of them.

Layout: the config, the losses as pure functions of tensors, the construction of OOD pairs,
the budget relabelling, then the algorithm, whose ``update`` is one step in the order of
docs/ccac.md, after the generator's fine-tuning step (the reference code's order): reward critic,
cost critic (+ lambda_c), actor (+ lambda_a), Polyak averaging.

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
import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import nn

from ccac.algos.base import AlgoConfig, Algorithm
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch
from ccac.generator import GeneratorTrainer, check_matches, load_generator
from ccac.nets import (
    LOG_MULTIPLIER_MAX,
    LOG_MULTIPLIER_MIN,
    EnsembleCritic,
    KappaScale,
    MultiplierNet,
    ScalarMultiplier,
    SquashedGaussianActor,
    fused_adam,
    mlp,
)

OOD_SOURCES = ("cvae", "offline", "both", "none")
GENERATED_SOURCES = ("cvae", "both")  # the sources that decode pairs with the CVAE
REWARD_CRITICS = ("bellman", "iql")
GENERATOR_MODES = ("finetune", "frozen")
MULTIPLIER_OPTIMIZERS = ("shared", "separate")
LAMBDA_C_KINDS = ("network", "scalar")
KAPPA_INPUTS = ("normalised", "log", "raw")
COST_AGGREGATES = ("min", "mean", "max")
CRITIC_OUTPUTS = ("softplus", "linear")
MULTIPLIER_LOSSES = ("lambda", "log")
ACTOR_BOUNDS = ("kappa", "data")
COST_BOOTSTRAPS = ("policy", "data", "label")
COST_CRITIC_FORMS = ("direct", "residual")


@dataclass(frozen=True)
class CCACConfig(AlgoConfig):
    """Defaults are the reference values and the paper-vs-code choices of docs/ccac.md."""

    gamma: float = 0.99  # discount of the reward critic (and V)
    cost_gamma: float = 0.99  # discount of the cost critic (reference: gamma); 1: undiscounted
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    cost_scale: float = 1.0  # costs likewise; kappa labels stay in raw cost units
    actor_lr: float = 1e-4  # Adam learning rate of the actor
    critic_lr: float = 1e-3  # Adam learning rate of Q_r, Q_c (and V with reward_critic=iql)
    multiplier_lr: float = 1e-4  # Adam learning rate of lambda_c and lambda_a
    multiplier_optimizer: str = "shared"  # one Adam for both multipliers (reference) | separate
    multiplier_l2: float = 0.01  # coefficient of sum ||theta||^2 added to each multiplier loss
    hidden_dim: int = 256  # width of the hidden layers of actor, critics and V
    hidden_layers: int = 2  # their number of hidden layers
    reward_critics: int = 4  # members of the Q_r ensemble (min over members is used)
    cost_critics: int = 4  # members of the Q_c ensemble
    multiplier_hidden_dim: int = 512  # width of the hidden layers of the multiplier networks
    multiplier_hidden_layers: int = 2  # their number of hidden layers
    ood_source: str = "cvae"  # OOD pairs for Q_c: cvae | offline | both | none (docs/ccac.md)
    epsilon: str = "kappa"  # OOD constraint Q_c(s~, a~, kappa) >= epsilon: kappa | data | a number
    epsilon_margin: float = 0.0  # added to epsilon: > 0 puts flagged pairs past the actor's bound
    lambda_c: str = "network"  # the OOD multiplier: "network" of kappa, or one "scalar"
    reward_critic: str = "bellman"  # bellman (Eq. 7) | iql (expectile V, Table 6)
    iql_tau: float = 0.7  # expectile of the IQL value regression
    generator_mode: str = "finetune"  # finetune: one generator step per policy step (reference
    # code; Algorithm 1 line 14) | frozen: the pre-trained generator as it is
    kappa_input: str = "raw"  # network input: raw (reference) | normalised (/ max) | log (log1p)
    cost_aggregate: str = "min"  # Q_c over members for targets and actor: min (reference)|mean|max
    critic_output: str = "softplus"  # critics' output: softplus, Q >= 0 (reference) | linear
    multiplier_loss: str = "lambda"  # multipliers' loss on lambda (reference) | log (log lambda)
    policy_ood: bool = False  # also OOD: the actor's own a~ ~ pi(s, kappa) the classifier flags
    bc_weight: float = 0.0  # > 0: TD3+BC form, bc_weight * Eq. 8 / mean|Eq. 8| + ||a~ - a||^2
    actor_bound: str = "kappa"  # actor keeps Q_c(s, a~) <= kappa (Eq. 8) | <= Q_c(s, a_data)
    cost_bootstrap: str = "policy"  # y_c at a' ~ pi (Eq. 6) | the data's a' | label: y_c = kappa
    cost_critic_form: str = "direct"  # Q_c = the network (reference) | kappa + the network
    kappa_relabel: float = 0.0  # share of rows trained at another row's budget (0: own label)

    def __post_init__(self):
        super().__post_init__()
        for name, allowed in (("ood_source", OOD_SOURCES), ("reward_critic", REWARD_CRITICS),
                              ("generator_mode", GENERATOR_MODES),
                              ("multiplier_optimizer", MULTIPLIER_OPTIMIZERS),
                              ("lambda_c", LAMBDA_C_KINDS), ("kappa_input", KAPPA_INPUTS),
                              ("cost_aggregate", COST_AGGREGATES),
                              ("critic_output", CRITIC_OUTPUTS),
                              ("multiplier_loss", MULTIPLIER_LOSSES),
                              ("actor_bound", ACTOR_BOUNDS),
                              ("cost_bootstrap", COST_BOOTSTRAPS),
                              ("cost_critic_form", COST_CRITIC_FORMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, "
                                 f"got {getattr(self, name)!r}")
        if self.epsilon not in ("kappa", "data"):
            try:
                value = float(self.epsilon)
            except ValueError:
                raise ValueError(f"epsilon must be 'kappa', 'data' or a number, got "
                                 f"{self.epsilon!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"epsilon must be finite, got {self.epsilon!r}")
        for name in ("hidden_dim", "hidden_layers", "reward_critics", "cost_critics",
                     "multiplier_hidden_dim", "multiplier_hidden_layers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.tau <= 1.0 or not 0.0 <= self.gamma <= 1.0:
            raise ValueError("tau must be in (0, 1] and gamma in [0, 1]")
        if not 0.0 <= self.cost_gamma <= 1.0:
            raise ValueError(f"cost_gamma must be in [0, 1], got {self.cost_gamma}")
        if self.cost_bootstrap == "label" and self.cost_gamma != 1.0:
            raise ValueError("cost_bootstrap=label regresses Q_c on the kappa labels, undiscounted "
                             f"sums of cost: it needs cost_gamma=1, got {self.cost_gamma}")
        if not math.isfinite(self.epsilon_margin):
            raise ValueError(f"epsilon_margin must be finite, got {self.epsilon_margin}")
        if self.bc_weight < 0 or not math.isfinite(self.bc_weight):
            raise ValueError(f"bc_weight must be a finite number >= 0, got {self.bc_weight}")
        if self.cost_scale != 1.0:
            # Q_c would be in scaled units while kappa, epsilon and the multipliers' inputs stay
            # in raw cost units: every constraint would compare different quantities.
            raise ValueError(f"cost_scale must be 1 (kappa is in raw cost units), got "
                             f"{self.cost_scale}")
        if not 0.0 <= self.kappa_relabel <= 1.0:
            raise ValueError(f"kappa_relabel must be in [0, 1], got {self.kappa_relabel}")
        if self.kappa_relabel > 0 and (self.ood_source in ("offline", "both")
                                       or self.cost_bootstrap == "label"):
            # Both read batch.kappa as the pair's own cost-to-go, which a relabelled row lacks.
            raise ValueError("kappa_relabel > 0 needs kappa labels to stay labels: not with "
                             "ood_source=offline or both, nor with cost_bootstrap=label")
        if not 0.0 < self.iql_tau < 1.0:
            raise ValueError(f"iql_tau must be in (0, 1), got {self.iql_tau}")

    @property
    def constant_epsilon(self) -> float | None:
        """The constant threshold, or None for a per-pair one (epsilon "kappa" or "data")."""
        return None if self.epsilon in ("kappa", "data") else float(self.epsilon)

    @property
    def uses_generator(self) -> bool:
        return self.ood_source in GENERATED_SOURCES or self.policy_ood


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
               bound: torch.Tensor, bc_weight: float = 0.0, act_pi: torch.Tensor | None = None,
               act_data: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 8: mean[-min_j Q_r + lambda_a(kappa).detached (min_j Q_c - kappa)] at a~ ~ pi(s, kappa).
    No entropy and no behaviour-cloning term (the reference). ``bound`` is kappa in Eq. 8; the
    ``actor_bound=data`` option passes Q_c at the batch's own action instead.

    ``bc_weight`` > 0 (an option, not the paper) adds TD3+BC's regulariser: the Eq. 8 term is
    divided by its own detached mean magnitude, weighted, and ||a~ - a||^2 to the dataset's
    action is added. The batch's actions were taken by trajectories with this cost-to-go, so
    the pull is towards behaviour of the same budget; the normalisation keeps the pull's
    share fixed however large lambda_a or the critics grow."""
    rows = -q_reward_pi + lambda_a.detach() * (q_cost_pi - bound)
    if bc_weight <= 0:
        return rows.mean()
    scale = rows.abs().mean().detach().clamp(min=1e-6)
    return bc_weight * rows.mean() / scale + (act_pi - act_data).pow(2).sum(1).mean()


def actor_multiplier_loss(lambda_a: torch.Tensor, q_cost_pi: torch.Tensor, bound: torch.Tensor,
                          params: list[torch.Tensor], l2: float) -> torch.Tensor:
    """Eq. 9: mean[-lambda_a(kappa) (Q_c.detached - kappa)] + L2: lambda_a grows while the
    actor's Q_c exceeds its bound (kappa in Eq. 9, as in ``actor_loss``) and shrinks
    otherwise. ``q_cost_pi`` is the actor loss's min over members at a~ ~ pi(s, kappa), before
    the actor's step."""
    return (-lambda_a * (q_cost_pi.detach() - bound)).mean() + l2_penalty(params, l2)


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


def offline_ood_pairs(batch: Batch, rng: torch.Generator | None,
                      kappa_feature: torch.Tensor | None = None) -> OODPairs:
    """Pair each element i with a random batch element j; j's own (s, a) is OOD for budget
    kappa_i when kappa_j > kappa_i (it comes from a trajectory that went on to spend more).

    One partner per element keeps this O(B) instead of comparing all B^2 pairs; over steps
    every element still meets every kind of partner. ``kappa_feature`` is kappa as the
    critic sees it (default: raw)."""
    partner = torch.randint(len(batch), (len(batch),), generator=rng, device=batch.kappa.device)
    feature = batch.kappa if kappa_feature is None else kappa_feature
    inputs = torch.cat([batch.obs[partner], feature[:, None], batch.act[partner]], dim=1)
    return OODPairs(inputs, batch.kappa, batch.kappa[partner] > batch.kappa, batch.kappa)


def generated_ood_pairs(generator, batch: Batch, rng: torch.Generator | None,
                        kappa_feature: torch.Tensor | None = None) -> OODPairs:
    """One decoded pair per element, for that element's budget; flagged by the classifier
    (h(s~, a~ | kappa) > threshold). The generator takes raw budgets; ``kappa_feature`` is
    kappa as the critic sees it (default: raw)."""
    s, a = generator.sample(batch.kappa, rng)
    flagged = generator.is_ood(s, a, batch.kappa)
    feature = batch.kappa if kappa_feature is None else kappa_feature
    return OODPairs(torch.cat([s, feature[:, None], a], dim=1), batch.kappa, flagged, batch.kappa)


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


def concat_pairs(parts: list[OODPairs]) -> OODPairs:
    if len(parts) == 1:
        return parts[0]
    return OODPairs(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(OODPairs)))


# ---------------------------------------------------------------------------------------------
# Budgets


def relabel_budgets(batch: Batch, share: float, rng: torch.Generator | None) -> Batch:
    """The batch with a random ``share`` of its rows given another row's kappa label as their
    budget, and the budget left after the step, max(0, budget - cost), as next_kappa.

    On its own label a row's budget is exactly what its trajectory went on to spend, so every
    (s, a) is seen with one budget, tied to the behaviour that collected it. At another budget
    the Bellman target c + Q(s', a' ~ pi(s', kappa'), kappa') is the actor's continuation under
    that budget, the way a rollout spends it (docs/metrics.md). Partners' labels keep the budgets'
    distribution the data's."""
    n = len(batch)
    partner = torch.randint(n, (n,), generator=rng, device=batch.kappa.device)
    swap = torch.rand(n, generator=rng, device=batch.kappa.device) < share
    kappa = torch.where(swap, batch.kappa[partner], batch.kappa)
    next_kappa = torch.where(swap, (kappa - batch.cost).clamp(min=0.0), batch.next_kappa)
    return replace(batch, kappa=kappa, next_kappa=next_kappa)


# ---------------------------------------------------------------------------------------------
# The algorithm


class MissingGeneratorError(ValueError):
    """The configured OOD source needs a generator file and none was given."""


class CCAC(Algorithm):
    name = "ccac"
    Config = CCACConfig
    critic_class = EnsembleCritic  # (in, members, hidden, positive) -> (B, in) -> (E, B)
    default_steps = 200_000
    budget_adaptive = True

    def __init__(self, config: CCACConfig, obs_dim: int, act_dim: int, budget: float,
                 device="cpu"):
        super().__init__(config, obs_dim, act_dim, budget, device)
        c = config
        hidden = (c.hidden_dim,) * c.hidden_layers
        critic_in = obs_dim + 1 + act_dim  # [s, kappa, a]
        self.actor = SquashedGaussianActor(obs_dim + 1, act_dim, hidden).to(self.device)
        self.reward_critic = self._make_critic(critic_in, c.reward_critics, hidden)
        # The residual form's network is the excess over kappa, of either sign: no softplus.
        self.cost_critic = self._make_critic(critic_in, c.cost_critics, hidden,
                                             positive=c.cost_critic_form == "direct")
        self.reward_critic_target = copy.deepcopy(self.reward_critic).requires_grad_(False)
        self.cost_critic_target = copy.deepcopy(self.cost_critic).requires_grad_(False)
        multiplier_hidden = (c.multiplier_hidden_dim,) * c.multiplier_hidden_layers
        self.lambda_c = (MultiplierNet(multiplier_hidden) if c.lambda_c == "network"
                         else ScalarMultiplier()).to(self.device)
        self.lambda_a = MultiplierNet(multiplier_hidden).to(self.device)
        # Set from the data in prepare_data.
        self.kappa_scale = KappaScale(log=c.kappa_input == "log").to(self.device)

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
            # takes Adam's momentum step (about 1.4x the movement of its own Adam under a
            # steady gradient), as torch < 2.0's zero_grad() did in the reference.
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

        self._lambda_c_params = list(self.lambda_c.parameters())
        self._lambda_a_params = list(self.lambda_a.parameters())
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

    def _make_critic(self, in_dim: int, members: int, hidden: tuple[int, ...],
                     positive: bool = True) -> nn.Module:
        positive = positive and self.config.critic_output == "softplus"
        return self.critic_class(in_dim, members, hidden, positive=positive).to(self.device)

    # -- the generator ---------------------------------------------------------------------------
    def attach_generator(self, generator, data: Dataset | None = None) -> None:
        """Use a generator (a ``ccac.generator.Generator`` or the path of a G.pt) for the OOD
        pairs. Only training needs one: a loaded policy acts without it. With ``data``, the
        generator is checked to fit its task and dimensions. Sources without generated pairs
        (offline, none) ignore it, so one command line can serve every ablation."""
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
            needs = (f"ood_source={self.config.ood_source}"
                     if self.config.ood_source in GENERATED_SOURCES else "policy_ood=true")
            raise MissingGeneratorError(
                f"ccac with {needs} needs a generator: give --generator G.pt (from `ccac "
                "train-generator`), or set ood_source=offline or none and policy_ood=false")
        if self.config.kappa_input in ("normalised", "log"):
            self.kappa_scale.set_from_max(float(np.max(data.kappa, initial=0.0)))
        return data

    # -- one gradient step -------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        metrics: dict[str, torch.Tensor] = {}
        if self.generator_trainer is not None:
            # The reference code's order: generator first, then the policy's networks.
            metrics.update({f"generator_{k}": v
                            for k, v in self.generator_trainer.update(batch, self.rng).items()})
        if self.config.kappa_relabel > 0:
            batch = relabel_budgets(batch, self.config.kappa_relabel, self.rng)
        x = torch.cat([batch.obs, self.kappa_scale(batch.kappa)[:, None]], dim=1)  # [s, kappa]
        metrics.update(self._critic_step(batch, x))
        metrics.update(self._actor_step(batch, x))
        with torch.no_grad():
            torch._foreach_lerp_(*self._polyak_pairs, self.config.tau)
        return metrics

    def _ood_pairs(self, batch: Batch) -> OODPairs | None:
        source = self.config.ood_source
        parts = []
        feature = self.kappa_scale(batch.kappa)
        if source in GENERATED_SOURCES:
            parts.append(generated_ood_pairs(self.generator, batch, self.rng, feature))
        if source in ("offline", "both"):
            parts.append(offline_ood_pairs(batch, self.rng, feature))
        if self.config.policy_ood:
            baseline = None
            if self.config.epsilon == "data":
                x = torch.cat([batch.obs, feature[:, None]], dim=1)
                baseline = self._cost_at_data_action(batch, x)
            parts.append(policy_ood_pairs(self.generator, self.actor, batch, feature, baseline))
        return concat_pairs(parts) if parts else None

    @torch.no_grad()
    def targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(y_r, y_c): the Bellman targets, bootstrapped at (s', a' ~ pi(s', kappa'), kappa'),
        the next budget being the cost-to-go after the step; y_r from V(s', kappa') with IQL.

        ``cost_bootstrap=data`` bootstraps y_c at the data's next action instead: Q_c then
        evaluates the behaviour of the budget (SARSA, in-sample like IQL's V), and no target
        reads the critic at an action the actor chose. (It does not stop the OOD push from
        lifting Q_c on the data through the shared network: config/README.md has the
        figures.)

        ``cost_bootstrap=label`` does not bootstrap: y_c is the pair's kappa label, the cost its
        trajectory went on to collect, the Monte-Carlo target whose fixed point the data
        bootstrap shares. Undiscounted, the bootstrapped targets pin Q_c only at the episodes'
        last steps: a constant added to Q_c meets every other target, so the OOD push can lift
        Q_c on the data by up to its margin at almost no Bellman cost (measured: +10 to +12
        with a margin of 10), and the actor's bound Q_c <= kappa becomes infeasible everywhere.
        The label fixes Q_c at every data pair."""
        c = self.config
        next_x = torch.cat([batch.next_obs, self.kappa_scale(batch.next_kappa)[:, None]], dim=1)
        next_xa = torch.cat([next_x, self.actor.sample(next_x)], dim=1)
        if self.value is None:
            next_reward = self.reward_critic_target(next_xa).min(0).values
        else:
            next_reward = self.value(next_x)
        reward_target = td_target(c.reward_scale * batch.reward, batch.done, next_reward, c.gamma)
        if c.cost_bootstrap == "label":
            return reward_target, batch.kappa
        cost_xa = (torch.cat([next_x, batch.next_act], dim=1) if c.cost_bootstrap == "data"
                   else next_xa)
        next_cost = self._aggregate_cost(
            self.cost_values(cost_xa, batch.next_kappa, self.cost_critic_target))
        return reward_target, td_target(c.cost_scale * batch.cost, batch.done, next_cost,
                                        c.cost_gamma)

    def _critic_step(self, batch: Batch, x: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        xa = torch.cat([x, batch.act], dim=1)
        reward_target, cost_target = self.targets(batch)
        with torch.no_grad():
            pairs = self._ood_pairs(batch)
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
            if c.multiplier_loss == "log":
                log_lambda = self._multiplier(self.lambda_c, pairs.kappa, log=True)
                lambda_ood = log_lambda.clamp(LOG_MULTIPLIER_MIN, LOG_MULTIPLIER_MAX).exp()
                losses["loss_lambda_c"] = log_multiplier_loss(
                    log_lambda, q_ood - epsilon, mask, self._lambda_c_params, c.multiplier_l2)
            else:
                lambda_ood = self._multiplier(self.lambda_c, pairs.kappa)
                losses["loss_lambda_c"] = cost_multiplier_loss(
                    lambda_ood, q_ood, epsilon, mask, self._lambda_c_params, c.multiplier_l2)
            losses["loss_cost_critic"] = cost_critic_loss(q_cost, cost_target, q_ood, lambda_ood,
                                                          epsilon, mask)
        # Without OOD pairs lambda_c has no loss, and the reference then steps no multiplier.
        multiplier = () if pairs is None else (self._multiplier_optimizers[0],)
        self.step(("value", "reward_critic", "cost_critic", *multiplier), sum(losses.values()))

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
        return metrics

    def _actor_step(self, batch: Batch, x: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        xa_pi = torch.cat([x, self.actor.sample(x)], dim=1)
        q_reward_pi = self.reward_critic(xa_pi, detach_params=True).min(0).values
        q_cost_pi = self._aggregate_cost(self.cost_values(xa_pi, batch.kappa,
                                                          detach_params=True))
        bound = self.actor_cost_bound(batch, x)
        if c.multiplier_loss == "log":
            log_lambda = self._multiplier(self.lambda_a, batch.kappa, log=True)
            lambda_a = log_lambda.clamp(LOG_MULTIPLIER_MIN, LOG_MULTIPLIER_MAX).exp()
            loss_lambda_a = log_multiplier_loss(log_lambda, bound - q_cost_pi, None,
                                                self._lambda_a_params, c.multiplier_l2)
        else:
            lambda_a = self._multiplier(self.lambda_a, batch.kappa)
            loss_lambda_a = actor_multiplier_loss(lambda_a, q_cost_pi, bound,
                                                  self._lambda_a_params, c.multiplier_l2)
        loss_actor = actor_loss(q_reward_pi, q_cost_pi, lambda_a, bound,
                                bc_weight=c.bc_weight, act_pi=xa_pi[:, -self.act_dim:],
                                act_data=batch.act)
        self.step(("actor", self._multiplier_optimizers[1]), loss_actor + loss_lambda_a)
        return {"loss_actor": loss_actor.detach(), "loss_lambda_a": loss_lambda_a.detach(),
                "q_reward_pi": q_reward_pi.detach().mean(), "q_cost_pi": q_cost_pi.detach().mean(),
                "actor_bound": bound.mean(), "lambda_a": lambda_a.detach().mean()}

    @torch.no_grad()
    def actor_cost_bound(self, batch: Batch, x: torch.Tensor) -> torch.Tensor:
        """The bound the actor keeps its Q_c under, per row: kappa (Eq. 8), or with
        ``actor_bound=data`` the cost critic's own value at the batch's action,
        Q_c(s, a, kappa), aggregated like the actor's.

        On the data a pair's kappa label is its cost-to-go, so an exact critic gives
        Q_c(s, a, kappa) = kappa there and both bounds agree. A fitted critic is off by an amount
        that varies with the state (the OOD push bleeds into its neighbours, the ensemble's
        aggregate has a bias); against kappa that offset can make the bound infeasible at every
        action, and the multiplier then saturates. Measured against the data's own action, an
        offset shared by all actions at a state cancels: the actor may do what the trajectories
        of that budget did, and must not pick actions the critic rates costlier.

        It is still a bound on the episode's cost: by the performance difference lemma
        (undiscounted), J_c(pi) - J_c(beta) = sum_t E_beta[Q_c^pi(s_t, pi) - Q_c^pi(s_t, a_t)]
        over the states and actions of the behaviour beta, here the trajectories whose
        cost-to-go was kappa, so keeping every term <= 0 keeps pi's cost at most beta's,
        kappa."""
        if self.config.actor_bound == "kappa":
            return batch.kappa
        return self._cost_at_data_action(batch, x)

    @torch.no_grad()
    def _cost_at_data_action(self, batch: Batch, x: torch.Tensor) -> torch.Tensor:
        """Q_c(s, a, kappa) at the batch's own action, aggregated like the actor's: the
        reference value of both ``actor_bound=data`` and ``epsilon=data``."""
        return self._aggregate_cost(self.cost_values(torch.cat([x, batch.act], dim=1),
                                                     batch.kappa))

    def cost_values(self, xa: torch.Tensor, kappa: torch.Tensor, critic: nn.Module | None = None,
                    detach_params: bool = False) -> torch.Tensor:
        """Q_c per member (E, B) at critic inputs ``xa`` = [s, kappa feature, a] whose raw
        budgets are ``kappa`` (B,); ``critic`` defaults to the online cost critic.

        ``cost_critic_form=residual`` reads the network as the excess of the cost-to-go over
        the budget: Q_c = kappa + net. A dataset pair's kappa label is its own cost-to-go, so
        on the data the Bellman targets are met by net = 0 exactly (undiscounted, bootstrapped
        at the data's next action: c + kappa' = kappa), and the network's capacity goes to
        where the OOD push lifts Q_c above the budget. The direct form must learn the identity
        in kappa from scratch at every state, and a few thousand steps leave it well off at
        rarely seen (state, budget) pairs such as a start state with a small budget."""
        q = (self.cost_critic if critic is None else critic)(xa, detach_params=detach_params)
        return q + kappa if self.config.cost_critic_form == "residual" else q

    def ood_threshold(self, kappa: torch.Tensor, baseline: torch.Tensor | None = None
                      ) -> torch.Tensor | float:
        """epsilon of the OOD constraint Q_c(s~, a~, kappa) >= epsilon for pairs of budget kappa.

        With epsilon = kappa (the reference) a flagged pair is pushed exactly onto the actor's
        own bound Q_c <= kappa, so the actor is indifferent to it; ``epsilon_margin`` > 0 puts
        it past that bound by a fixed number of cost units. epsilon = "data" starts from the
        pairs' ``baseline`` instead (kappa where not given): for the actor's flagged actions,
        the critic's value at the data's action at the same state, the bound the actor keeps
        with ``actor_bound=data``. A margin past kappa stops separating anything once the push
        has raised Q_c everywhere above kappa + margin; a margin past the data action's value
        keeps the flagged actions costlier than what the data did there."""
        c = self.config
        if c.epsilon == "data":
            base = kappa if baseline is None else baseline
        else:
            base = kappa if c.constant_epsilon is None else c.constant_epsilon
        return base + c.epsilon_margin

    def _aggregate_cost(self, q_cost: torch.Tensor) -> torch.Tensor:
        """Q_c over the ensemble (E, B) -> (B,) for the Bellman target and the actor. The
        reference takes the min, which is optimistic for a cost: an action one member
        underrates looks cheap. ``max`` is the pessimistic choice, but its bias compounds
        through the Bellman targets; ``mean`` sits between. The OOD term always takes the
        min: pushing the lowest member up is what raises every member over time."""
        if self.config.cost_aggregate == "max":
            return q_cost.max(0).values
        if self.config.cost_aggregate == "mean":
            return q_cost.mean(0)
        return q_cost.min(0).values

    def _multiplier(self, net: nn.Module, kappa: torch.Tensor, log: bool = False
                    ) -> torch.Tensor:
        """net(kappa) (``log``: its raw log lambda), evaluated once per distinct budget. Costs
        are mostly 0/1, so a batch's cost-to-go labels are a few dozen integers: the 512-unit
        multiplier networks (a third of an update's FLOPs otherwise) then run on those only.
        Gathering the values back makes the gradient the sum over each budget's rows, the same
        as evaluating every row."""
        fn = net.log_lambda if log else net
        if not self.dedupe_kappa:
            return fn(self.kappa_scale(kappa))
        values, inverse = torch.unique(kappa, return_inverse=True)
        return fn(self.kappa_scale(values))[inverse]

    def evaluation_metrics(self, data: Dataset, budgets) -> dict[float, dict[str, float]]:
        """Training-curve figures per budget, from the dataset (ccac.diagnostics)."""
        from ccac.diagnostics import evaluation_metrics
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
