"""Every setting of CCAC's policy and generator, importable without torch.

* :class:`CCACConfig` (``--algo ccac``): the paper's method. Its defaults are the paper's
  values and, where the paper is silent, its authors' code; the settings are the four points
  where paper and code differ (docs/reference/ccac.md), the paper's ablations, and the sizes and rates.
* :class:`CCACVariantConfig` (``--algo ccac_variant``): the same plus every departure from
  the paper, each off by default, so a variant is one or more of them switched on.
* :class:`CCACTunedConfig` (``--algo ccac_tuned``): the variant with the nine departures that
  config/experiments/compare.yaml measured together, as its defaults.
* :class:`GeneratorConfig` (``ccac train-generator``): the CVAE and classifier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from ccac.algos.configs import AlgoConfig

OOD_SOURCES = ("cvae", "offline", "both", "none")
GENERATED_SOURCES = ("cvae", "both")  # the sources that decode pairs with the CVAE
REWARD_CRITICS = ("bellman", "iql")
GENERATOR_MODES = ("finetune", "frozen")
MULTIPLIER_OPTIMIZERS = ("shared", "separate")
LAMBDA_C_KINDS = ("network", "scalar")
KAPPA_INPUTS = ("raw", "normalised", "log")
COST_AGGREGATES = ("min", "mean", "max")
CRITIC_OUTPUTS = ("softplus", "linear")
MULTIPLIER_LOSSES = ("lambda", "log")
ACTOR_BOUNDS = ("kappa", "data")
COST_BOOTSTRAPS = ("policy", "data", "label")
COST_CRITIC_FORMS = ("direct", "residual")


def _check_choices(config, choices) -> None:
    for name, allowed in choices:
        if getattr(config, name) not in allowed:
            raise ValueError(f"{name} must be one of {', '.join(allowed)}, "
                             f"got {getattr(config, name)!r}")


@dataclass(frozen=True)
class CCACConfig(AlgoConfig):
    """The paper's method; defaults are the reference values of docs/reference/ccac.md."""

    algorithm = "ccac.algos.ccac.method:CCAC"
    default_steps = 200_000
    budget_adaptive = True
    stacked_form = "ccac.algos.ccac.stacked:StackedCCAC"

    # Words ``epsilon`` may be besides a number (a variant adds "data").
    EPSILON_WORDS: ClassVar[tuple[str, ...]] = ("kappa",)
    UNKNOWN_SETTING_HINT: ClassVar[str] = (
        " (the departures from the paper are settings of the algorithm ccac_variant: "
        "`ccac settings ccac_variant`)")

    gamma: float = 0.99  # discount of both critics (and V)
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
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
    ood_source: str = "cvae"  # OOD pairs for Q_c: cvae | offline | both | none (Fig. 5)
    epsilon: str = "kappa"  # OOD constraint Q_c(s~, a~, kappa) >= epsilon: kappa | a number
    lambda_c: str = "network"  # the OOD multiplier: "network" of kappa, or one "scalar"
    reward_critic: str = "bellman"  # bellman (Eq. 7) | iql (expectile V, Table 6)
    iql_tau: float = 0.7  # expectile of the IQL value regression
    generator_mode: str = "finetune"  # finetune: one generator step per policy step (reference
    # code; Algorithm 1 line 14) | frozen: the pre-trained generator as it is

    def __post_init__(self):
        super().__post_init__()
        _check_choices(self, (("ood_source", OOD_SOURCES), ("reward_critic", REWARD_CRITICS),
                              ("generator_mode", GENERATOR_MODES),
                              ("multiplier_optimizer", MULTIPLIER_OPTIMIZERS),
                              ("lambda_c", LAMBDA_C_KINDS)))
        if self.epsilon not in self.EPSILON_WORDS:
            words = ", ".join(repr(word) for word in self.EPSILON_WORDS)
            try:
                value = float(self.epsilon)
            except ValueError:
                raise ValueError(f"epsilon must be {words} or a number, got "
                                 f"{self.epsilon!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"epsilon must be finite, got {self.epsilon!r}")
        for name in ("hidden_dim", "hidden_layers", "reward_critics", "cost_critics",
                     "multiplier_hidden_dim", "multiplier_hidden_layers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.tau <= 1.0 or not 0.0 <= self.gamma <= 1.0:
            raise ValueError("tau must be in (0, 1] and gamma in [0, 1]")
        if not 0.0 < self.iql_tau < 1.0:
            raise ValueError(f"iql_tau must be in (0, 1), got {self.iql_tau}")

    @property
    def constant_epsilon(self) -> float | None:
        """The constant threshold, or None for a per-pair one (epsilon a word)."""
        return None if self.epsilon in self.EPSILON_WORDS else float(self.epsilon)

    @property
    def cost_discount(self) -> float:
        """The cost critic's discount (the reward critic's in the paper)."""
        return self.gamma

    @property
    def uses_generator(self) -> bool:
        return self.ood_source in GENERATED_SOURCES


@dataclass(frozen=True)
class CCACVariantConfig(CCACConfig):
    """The paper's settings plus every departure from it, each off by default
    (docs/findings/ has what each was measured to do)."""

    algorithm = "ccac.algos.ccac.variants:CCACVariant"
    variant_of = "ccac"
    stacked_form = None  # its hooks draw in place (relabelled budgets, the actor's OOD pairs)

    EPSILON_WORDS: ClassVar[tuple[str, ...]] = ("kappa", "data")
    UNKNOWN_SETTING_HINT: ClassVar[str] = ""

    # epsilon may also be "data": Q_c at the data's action at the pair's state (actor's pairs)
    epsilon_margin: float = 0.0  # added to epsilon: > 0 puts flagged pairs past the actor's bound
    cost_gamma: float = 0.99  # discount of the cost critic (the paper: gamma); 1: undiscounted
    kappa_input: str = "raw"  # network input: raw (the paper) | normalised (/ max) | log (log1p)
    cost_aggregate: str = "min"  # Q_c over members for targets and actor: min (the paper)|mean|max
    critic_output: str = "softplus"  # critics' output: softplus, Q >= 0 (the paper) | linear
    multiplier_loss: str = "lambda"  # multipliers' loss on lambda (the paper) | log (log lambda)
    policy_ood: bool = False  # also OOD: the actor's own a~ ~ pi(s, kappa) the classifier flags
    bc_weight: float = 0.0  # > 0: TD3+BC form, bc_weight * Eq. 8 / mean|Eq. 8| + ||a~ - a||^2
    actor_bound: str = "kappa"  # actor keeps Q_c(s, a~) <= kappa (Eq. 8) | <= Q_c(s, a_data)
    cost_bootstrap: str = "policy"  # y_c at a' ~ pi (Eq. 6) | the data's a' | label: y_c = kappa
    cost_critic_form: str = "direct"  # Q_c = the network (the paper) | kappa + the network
    kappa_relabel: float = 0.0  # share of rows trained at another row's budget (0: own label)

    def __post_init__(self):
        super().__post_init__()
        _check_choices(self, (("kappa_input", KAPPA_INPUTS), ("cost_aggregate", COST_AGGREGATES),
                              ("critic_output", CRITIC_OUTPUTS),
                              ("multiplier_loss", MULTIPLIER_LOSSES),
                              ("actor_bound", ACTOR_BOUNDS), ("cost_bootstrap", COST_BOOTSTRAPS),
                              ("cost_critic_form", COST_CRITIC_FORMS)))
        if not 0.0 <= self.cost_gamma <= 1.0:
            raise ValueError(f"cost_gamma must be in [0, 1], got {self.cost_gamma}")
        if self.cost_bootstrap == "label" and self.cost_gamma != 1.0:
            raise ValueError("cost_bootstrap=label regresses Q_c on the kappa labels, undiscounted "
                             f"sums of cost: it needs cost_gamma=1, got {self.cost_gamma}")
        if not math.isfinite(self.epsilon_margin):
            raise ValueError(f"epsilon_margin must be finite, got {self.epsilon_margin}")
        if self.bc_weight < 0 or not math.isfinite(self.bc_weight):
            raise ValueError(f"bc_weight must be a finite number >= 0, got {self.bc_weight}")
        if not 0.0 <= self.kappa_relabel <= 1.0:
            raise ValueError(f"kappa_relabel must be in [0, 1], got {self.kappa_relabel}")
        if self.kappa_relabel > 0 and (self.ood_source in ("offline", "both")
                                       or self.cost_bootstrap == "label"):
            # Both read batch.kappa as the pair's own cost-to-go, which a relabelled row lacks.
            raise ValueError("kappa_relabel > 0 needs kappa labels to stay labels: not with "
                             "ood_source=offline or both, nor with cost_bootstrap=label")

    @property
    def cost_discount(self) -> float:
        return self.cost_gamma

    @property
    def uses_generator(self) -> bool:
        return super().uses_generator or self.policy_ood


@dataclass(frozen=True)
class CCACTunedConfig(CCACVariantConfig):
    """The nine departures config/experiments/compare.yaml measured together, and a frozen generator."""

    algorithm = "ccac.algos.ccac.variants:CCACTuned"

    critic_lr: float = 1e-4
    generator_mode: str = "frozen"
    epsilon_margin: float = 10.0
    cost_gamma: float = 1.0
    kappa_input: str = "log"
    cost_aggregate: str = "mean"
    multiplier_loss: str = "log"
    policy_ood: bool = True
    bc_weight: float = 0.5
    cost_bootstrap: str = "data"


@dataclass(frozen=True)
class GeneratorConfig:
    latent_dim: int = 64  # size of the CVAE latent z
    hidden_dim: int = 512  # width of each hidden layer of encoder, decoder and classifier
    hidden_layers: int = 2  # number of hidden layers of each of the three networks
    beta: float = 0.5  # weight of the KL term in the CVAE loss (Eq. 3)
    cvae_lr: float = 1e-3  # Adam learning rate of the CVAE
    classifier_lr: float = 1e-3  # Adam learning rate of the classifier
    batch_size: int = 512  # transitions per generator step
    log_std_min: float = -4.0  # clamp of the encoder's log-std
    log_std_max: float = 15.0
    latent_clip: float = 1.0  # sample() draws z ~ N(0, I) clipped to [-latent_clip, latent_clip]
    ood_threshold: float = 0.5  # classifier score above which a pair counts as OOD
    holdout_fraction: float = 0.05  # share of episodes held out (never trained on) for metrics
    holdout_transitions: int = 4096  # at most this many held-out transitions per evaluation
    kappa_input: str = "raw"  # networks' kappa input: raw (reference) | normalised (/ max) | log

    def __post_init__(self):
        for name in ("latent_dim", "hidden_dim", "hidden_layers", "batch_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.holdout_transitions <= 0:
            raise ValueError(f"holdout_transitions must be positive, got "
                             f"{self.holdout_transitions}")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if self.log_std_min > self.log_std_max:
            raise ValueError("log_std_min must not exceed log_std_max")
        if self.beta < 0 or self.cvae_lr <= 0 or self.classifier_lr <= 0 or self.latent_clip <= 0:
            raise ValueError("beta must be >= 0; cvae_lr, classifier_lr and latent_clip > 0")
        if not 0.0 < self.ood_threshold < 1.0:
            raise ValueError(f"ood_threshold must be in (0, 1), got {self.ood_threshold}")
        _check_choices(self, (("kappa_input", KAPPA_INPUTS),))

    @property
    def hidden(self) -> tuple[int, ...]:
        return (self.hidden_dim,) * self.hidden_layers
