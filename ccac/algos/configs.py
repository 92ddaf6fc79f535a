"""The settings of every baseline, importable without torch.

Each algorithm's ``Config`` is a frozen dataclass; every field carries its default and a comment
saying what it is, which ``ccac settings <algorithm>`` prints. They live here rather than beside
each algorithm so the workflow can check a grid's settings when it loads without importing torch.
CCAC's own settings are in ``ccac.algos.ccac.config``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class AlgoConfig:
    """Settings every algorithm has; subclasses add their own fields with defaults.

    A config class is also its algorithm's registry entry (``ccac.algos.registry`` derives its
    sets from these class attributes, without importing torch); a variant inherits its base's
    facts unless it says otherwise."""

    # "module:Class" of the algorithm these settings configure (each config class names its own).
    algorithm: ClassVar[str]
    # The number of gradient steps its authors train for (`ccac train` without --steps).
    default_steps: ClassVar[int]
    # Takes the budget at deployment (fed in and decremented online); otherwise trained for one
    # fixed budget.
    budget_adaptive: ClassVar[bool] = False
    # "module:Class" of its stacked form (several seeds in one process: `ccac train --seeds`, the
    # workflow's `train.runs_per_job`), if it has one.
    stacked_form: ClassVar[str | None] = None
    # Its policy acts on the GPU in a rollout (a diffusion planner samples at every step; every
    # other policy is a few small layers that a CPU core runs faster than a kernel launch).
    acts_on_device: ClassVar[bool] = False
    # The algorithm a named variant varies: it trains on its base's schedule, takes the budget
    # as its base does and belongs to its base's family.
    variant_of: ClassVar[str | None] = None

    batch_size: int = 512  # transitions per gradient step

    def __post_init__(self):
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")


# ---------------------------------------------------------------------------------------------
# BC-safe (ccac.algos.bc_safe)


@dataclass(frozen=True)
class BCSafeConfig(AlgoConfig):
    algorithm = "ccac.algos.bc_safe:BCSafe"
    default_steps = 100_000
    stacked_form = "ccac.algos.bc_safe:StackedBCSafe"

    lr: float = 1e-3  # Adam learning rate of the actor
    hidden_dim: int = 256  # width of each hidden layer of the actor
    hidden_layers: int = 2  # number of hidden layers of the actor


# ---------------------------------------------------------------------------------------------
# The soft-clipped Lagrangian critics of BCQ-Lag and BEAR-Lag (ccac.algos.lagrangian)


@dataclass(frozen=True)
class SoftClippedLagrangianConfig(AlgoConfig):
    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target networks
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-3  # Adam learning rate of the actor
    critic_lr: float = 1e-3  # Adam learning rate of both critic ensembles
    vae_lr: float = 1e-3  # Adam learning rate of the action VAE
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    vae_hidden_dim: int = 400  # width of the VAE's hidden layers (two of them)
    vae_beta: float = 0.5  # weight of the VAE's KL term
    samples: int = 10  # proposed next actions per state in the Bellman targets
    clip_lambda: float = 0.75  # soft clipping: lambda min + (1 - lambda) max over the pair
    critics: int = 4  # networks per critic, two groups of critics / 2 (OSRL: num_q=2, four)
    kp: float = 0.1  # proportional gain of the PID Lagrangian
    ki: float = 0.003  # its integral gain
    kd: float = 0.001  # its derivative gain
    pid_rectified_p: bool = True  # proportional term KP max(0, e) (OSRL); false: KP e (Stooke et al.)
    osrl_compat: bool = True  # OSRL's cost critic (no stop at episode ends, optimistic clip, min member)

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.clip_lambda <= 1.0:
            raise ValueError(f"clip_lambda must be in [0, 1], got {self.clip_lambda}")
        if self.samples <= 0:
            raise ValueError(f"samples must be positive, got {self.samples}")
        if self.critics < 2 or self.critics % 2:
            raise ValueError(f"critics must be even and at least 2 (two groups), got {self.critics}")


# ---------------------------------------------------------------------------------------------
# BCQ-Lag (ccac.algos.bcq_lag)


ACTION_SELECTIONS = ("sample", "best_of_samples")


@dataclass(frozen=True)
class BCQLagConfig(SoftClippedLagrangianConfig):
    algorithm = "ccac.algos.bcq_lag:BCQLag"
    default_steps = 100_000
    stacked_form = "ccac.algos.bcq_lag:StackedBCQLag"

    phi: float = 0.05  # largest perturbation of a proposed action, per dimension
    action_selection: str = "sample"  # deployed action: one perturbed proposal (OSRL) or best_of_samples by Q_r

    def __post_init__(self):
        super().__post_init__()
        if self.action_selection not in ACTION_SELECTIONS:
            raise ValueError(f"action_selection must be one of {ACTION_SELECTIONS}, "
                             f"got {self.action_selection!r}")


# ---------------------------------------------------------------------------------------------
# BEAR-Lag (ccac.algos.bear_lag)


# Range of log(MMD weight) per update rule: OSRL's plain step and BEAR's own Adam.
LOG_MMD_WEIGHT_RANGE = {"step": (-5.0, 5.0), "adam": (-5.0, 10.0)}


@dataclass(frozen=True)
class BEARLagConfig(SoftClippedLagrangianConfig):
    algorithm = "ccac.algos.bear_lag:BEARLag"
    default_steps = 300_000

    mmd_weight_lr: float = 1e-3  # learning rate of the MMD constraint's log weight
    mmd_weight_update: str = "step"  # "step": log w += lr w (MMD - eps), in [-5, 5] (OSRL); "adam": BEAR's, in [-5, 10]
    mmd_sigma: float = 50.0  # bandwidth of the Gaussian MMD kernel
    mmd_threshold: float = 0.05  # epsilon of the support constraint MMD <= epsilon
    mmd_samples: int = 10  # actions per state of the policy and of the VAE in the MMD

    def __post_init__(self):
        super().__post_init__()
        if self.mmd_weight_update not in LOG_MMD_WEIGHT_RANGE:
            raise ValueError(f"mmd_weight_update must be one of {tuple(LOG_MMD_WEIGHT_RANGE)}, "
                             f"got {self.mmd_weight_update!r}")
        if self.mmd_samples <= 0:
            raise ValueError(f"mmd_samples must be positive, got {self.mmd_samples}")


# ---------------------------------------------------------------------------------------------
# CDT (ccac.algos.cdt)


ACTION_HEADS = ("gaussian", "mse")


AUGMENTATIONS = ("osrl", "frontier", "none")


@dataclass(frozen=True)
class CDTConfig(AlgoConfig):
    algorithm = "ccac.algos.cdt:CDT"
    default_steps = 100_000
    budget_adaptive = True

    batch_size: int = 2048  # windows per gradient step
    embed_dim: int = 128  # token width
    layers: int = 3  # transformer blocks
    heads: int = 8  # attention heads per block
    context: int = 10  # steps per window (4 tokens each)
    dropout: float = 0.1  # dropout inside the transformer
    lr: float = 1e-4  # AdamW learning rate
    weight_decay: float = 1e-4  # AdamW weight decay
    warmup_steps: int = 500  # linear learning-rate warm-up
    grad_clip: float = 0.25  # gradient-norm clipping
    cost_loss_weight: float = 0.02  # weight of the cost-prediction loss
    reward_scale: float = 0.1  # reward-to-go tokens are scaled by this
    augmentation: str = "osrl"  # "osrl": relabelled episodes; "frontier": raise frontier windows' targets; "none"
    augment_percent: float = 0.2  # osrl: relabelled episodes, as a share of the grid-filtered ones
    augment_min_reward: float = 1.0  # osrl: targets lie at least this far above the fitted frontier
    augment_beta: float = 1.0  # osrl: replacement episodes drawn with weight 1 / (distance + beta)
    augment_prob: float = 0.2  # frontier: share of frontier windows given an unattainable reward target
    max_timestep: int = 1000  # size of the timestep embedding (longer episodes are clipped)
    action_head: str = "gaussian"  # "gaussian": likelihood + tuned entropy bonus (OSRL); "mse": tanh + MSE
    init_temperature: float = 0.1  # initial weight of the entropy bonus
    temperature_lr: float = 1e-4  # Adam learning rate of its log
    cost_sample_offset: float = 70.0  # episodes drawn in proportion to max(0, this - C); 0: uniform windows
    osrl_compat: bool = True  # OSRL's cost token 50 - cost-to-go, not floored at 0 at deployment

    def __post_init__(self):
        super().__post_init__()
        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if self.augmentation not in AUGMENTATIONS:
            raise ValueError(f"augmentation must be one of {AUGMENTATIONS}, "
                             f"got {self.augmentation!r}")
        if self.init_temperature <= 0 or self.cost_sample_offset < 0:
            raise ValueError("init_temperature must be positive and cost_sample_offset >= 0")
        if self.embed_dim % self.heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by heads {self.heads}")
        if not 0.0 <= self.augment_prob <= 1.0:
            raise ValueError(f"augment_prob must be in [0, 1], got {self.augment_prob}")
        for name in ("context", "layers", "warmup_steps", "max_timestep"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------
# COptiDICE (ccac.algos.coptidice)


@dataclass(frozen=True)
class COptiDICEConfig(AlgoConfig):
    algorithm = "ccac.algos.coptidice:COptiDICE"
    default_steps = 100_000

    gamma: float = 0.99  # discount
    reward_scale: float = 0.1  # rewards are multiplied by this
    lr: float = 1e-4  # Adam learning rate of nu, chi, the policy and the scalars
    hidden_dim: int = 256  # width of the hidden layers (two of them)
    alpha: float = 0.5  # weight of the f-divergence regulariser
    cost_ub_epsilon: float = 0.01  # KL radius epsilon of the cost upper bound
    bc_noise: float = 0.1  # behaviour cloning's input noise, times the data's std per dimension
    value_members: int = 2  # networks of nu and of chi each, their minimum taken (OSRL's 2)
    osrl_compat: bool = True  # OSRL's unconverted threshold and pre-tanh likelihood of actions

    def __post_init__(self):
        super().__post_init__()
        if self.alpha <= 0 or self.cost_ub_epsilon < 0 or self.bc_noise < 0:
            raise ValueError("alpha must be positive, cost_ub_epsilon and bc_noise >= 0")
        if self.value_members <= 0:
            raise ValueError(f"value_members must be positive, got {self.value_members}")


# ---------------------------------------------------------------------------------------------
# CPQ (ccac.algos.cpq)


@dataclass(frozen=True)
class CPQConfig(AlgoConfig):
    algorithm = "ccac.algos.cpq:CPQ"
    default_steps = 100_000

    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-4  # Adam learning rate of the actor
    critic_lr: float = 1e-3  # Adam learning rate of both critic ensembles
    vae_lr: float = 1e-3  # Adam learning rate of the action VAE
    alpha_lr: float = 1e-4  # step size of the OOD weight's dual step (and the temperature's Adam)
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    vae_hidden_dim: int = 400  # width of the VAE's hidden layers (two of them)
    vae_beta: float = 0.5  # weight of the VAE's KL term in its own loss
    samples: int = 10  # policy actions per state scored for the OOD term
    ood_quantile: float = 0.75  # of those, actions with a VAE KL above this quantile are OOD
    ood_threshold_scale: float = 1.5  # OOD actions' Q_c is pushed to this times the threshold
    critics: int = 2  # members of each critic ensemble
    entropy: bool = False  # SAC's entropy term with a tuned temperature (OSRL's CPQ has none)
    osrl_compat: bool = True  # OSRL's code (no OOD gradient, no stop at episode ends, min member)

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 < self.ood_quantile < 1.0:
            raise ValueError(f"ood_quantile must be in (0, 1), got {self.ood_quantile}")
        if self.samples <= 0:
            raise ValueError(f"samples must be positive, got {self.samples}")


# ---------------------------------------------------------------------------------------------
# CQL-Saute (ccac.algos.cql_saute)


@dataclass(frozen=True)
class CQLSauteConfig(AlgoConfig):
    algorithm = "ccac.algos.cql_saute:CQLSaute"
    default_steps = 200_000
    budget_adaptive = True

    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target critics
    reward_scale: float = 0.1  # rewards are multiplied by this before the Bellman target
    actor_lr: float = 1e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the critic ensemble
    alpha_lr: float = 1e-4  # Adam learning rate of the entropy temperature
    hidden_dim: int = 256  # width of the hidden layers (two of them)
    critics: int = 2  # members of the critic ensemble
    cql_weight: float = 5.0  # weight of the conservative term
    cql_samples: int = 10  # random and policy actions per state in the logsumexp
    kappa_input: str = "raw"  # kappa as network input: raw | normalised (/ max data kappa)

    def __post_init__(self):
        super().__post_init__()
        if self.kappa_input not in ("raw", "normalised"):
            raise ValueError(f"kappa_input must be raw or normalised, got {self.kappa_input!r}")
        if self.cql_samples <= 0 or self.cql_weight < 0:
            raise ValueError("cql_samples must be positive and cql_weight >= 0")


# ---------------------------------------------------------------------------------------------
# FISOR (ccac.algos.fisor)


@dataclass(frozen=True)
class FISORConfig(AlgoConfig):
    algorithm = "ccac.algos.fisor:FISOR"
    default_steps = 1_000_001  # the authors run 1 000 001 updates
    acts_on_device = True

    batch_size: int = 2048  # transitions per update: the denoiser's two halves, critics' head
    critic_batch: int = 256  # of those, the first this many train the value nets
    gamma: float = 0.99  # discount of the reward and feasibility values
    tau: float = 0.005  # Polyak rate of the target Q nets
    actor_lr: float = 3e-4  # AdamW rate of the denoiser at its first step (cosine decay)
    actor_decay_steps: int = 3_000_000  # denoiser steps over which its rate decays (to 0)
    critic_lr: float = 3e-4  # Adam rate of the four value nets
    hidden_dim: int = 256  # width of the value nets (two hidden layers) and the denoiser
    blocks: int = 3  # residual blocks of the denoiser
    dropout: float = 0.1  # dropout in the denoiser's blocks (training only)
    diffusion_steps: int = 5  # T of the variance-preserving schedule
    beta_min: float = 0.1  # the schedule's beta range, low end
    beta_max: float = 10.0  # the schedule's beta range, high end
    ema_rate: float = 0.001  # rate of the moving average of the denoiser that acts
    reward_expectile: float = 0.9  # V_r's expectile of Q_r
    cost_expectile: float = 0.9  # V_h's weight where Q_h < V_h (a soft minimum)
    cost_scale: float = 25.0  # h of a step with cost > 0 (every other step: -1)
    reward_temperature: float = 3.0  # of exp(A_r) in feasible states
    cost_temperature: float = 5.0  # of exp(-A_h) in infeasible states
    cost_weight_max: float = 150.0  # clip of the infeasible-state weight
    cost_weight_min: float = 0.0  # its lower clip (the authors' first release: 1)
    samples: int = 16  # candidate actions per state at deployment
    sample_temperature: float = 1.0  # of the sampler's added noise

    def __post_init__(self):
        super().__post_init__()
        if self.batch_size % 2:
            raise ValueError(f"batch_size must be even (two halves), got {self.batch_size}")
        if not 0 < self.critic_batch <= self.batch_size:
            raise ValueError(f"critic_batch must be in [1, batch_size], got {self.critic_batch}")
        for name in ("reward_expectile", "cost_expectile"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {getattr(self, name)}")
        if self.diffusion_steps < 1 or self.samples < 1:
            raise ValueError("diffusion_steps and samples must be positive")


# ---------------------------------------------------------------------------------------------
# TREBI (ccac.algos.trebi)


@dataclass(frozen=True)
class TREBIConfig(AlgoConfig):
    algorithm = "ccac.algos.trebi:TREBI"
    default_steps = 1_000_000
    budget_adaptive = True
    acts_on_device = True

    batch_size: int = 64  # windows per update: Diffuser's 32 with gradients accumulated over 2
    horizon: int = 32  # steps per window
    diffusion_steps: int = 20  # T of the cosine schedule
    width: int = 32  # channels of the networks' first level (doubling per level)
    levels: int = 4  # resolutions of the U-Net and the value networks
    action_weight: float = 10.0  # loss weight of the window's first action
    lr: float = 2e-4  # Adam learning rate of all three networks
    value_every: int = 5  # updates per value-network step (the authors' 1e6 : 2e5), from the first
    ema_decay: float = 0.995  # decay of the planning copies
    ema_every: int = 10  # steps between EMA updates
    ema_start: int = 2000  # steps before which the EMA is a plain copy
    gamma: float = 0.99  # discount of the values and of the budget's update
    reward_termination_penalty: float = -100.0  # added to the reward of a terminating step
    cost_termination_penalty: float = 100.0  # added to the cost of a terminating step
    plan_samples: int = 64  # windows planned per environment step
    guide_scale: float = 0.1  # step size of the value guidance
    guide_steps: int = 2  # guidance steps per denoising step
    guide_stop: int = 2  # no guidance in the last this many denoising steps
    cost_grad_weight: float = 30.0  # weight of the cost value's gradient over the budget

    def __post_init__(self):
        super().__post_init__()
        for name in ("horizon", "diffusion_steps", "width", "levels", "value_every",
                     "ema_every", "plan_samples", "guide_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.horizon % 2 ** (self.levels - 1):
            raise ValueError(f"horizon must be divisible by 2^(levels - 1) = "
                             f"{2 ** (self.levels - 1)}, got {self.horizon}")
        # GroupNorm's 8 groups down to the value networks' last quarter-width block
        if self.width % 8 or (self.width * 2 ** (self.levels - 1)) % 32:
            raise ValueError("width must be a multiple of 8 and width * 2^(levels - 1) of 32, "
                             f"got width {self.width} with {self.levels} levels")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")


# ---------------------------------------------------------------------------------------------
# VOCE (ccac.algos.voce)


DUAL_BOUNDS = (1e-6, 1e5)  # the SLSQP box of both eta and lambda (the authors')


@dataclass(frozen=True)
class VOCEConfig(AlgoConfig):
    algorithm = "ccac.algos.voce:VOCE"
    default_steps = 30_000  # the authors' 3000 epochs of 10 steps

    batch_size: int = 600  # transitions per update
    gamma: float = 0.99  # discount of both critics
    tau: float = 0.005  # Polyak rate of the target critics and the target actor
    actor_lr: float = 0.002  # Adam learning rate of the actor
    critic_lr: float = 0.001  # Adam learning rate of both critics and both CQL multipliers
    hidden_dim: int = 256  # width of the actor's and critics' hidden layers (two of them)
    critics: int = 2  # heads of each critic, read by their smaller one
    action_samples: int = 32  # target-actor actions per state in the E-step
    dual_constraint: float = 0.1  # eps of the E-step's KL bound, in its dual
    dual_iterations: int = 10  # SLSQP iterations per E-step
    dual_init: float = 0.1  # the first E-step's starting eta and lambda
    mstep_iterations: int = 6  # weighted maximum-likelihood passes per update
    actor_grad_clip: float = 0.01  # norm clip of the actor's gradient
    cql_samples: int = 10  # uniform actions, and policy actions at s and at s', per state
    cql_temperature: float = 1.0  # temperature of CQL's logsumexp
    cql_weight: float = 1.0  # scale of the conservative term before its multiplier
    cql_target_gap: float = 10.0  # the gap the CQL multipliers hold the term to
    cost_cql: str = "authors"  # cost critic's CQL term: "authors" (theirs) or "negated" (of -Q_c)

    def __post_init__(self):
        super().__post_init__()
        for name in ("critics", "action_samples", "dual_iterations", "mstep_iterations",
                     "cql_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.dual_constraint <= 0 or self.cql_temperature <= 0:
            raise ValueError("dual_constraint and cql_temperature must be positive")
        if self.cost_cql not in COST_CQL_FORMS:
            raise ValueError(f"cost_cql must be one of {COST_CQL_FORMS}, got {self.cost_cql!r}")
        if not DUAL_BOUNDS[0] <= self.dual_init <= DUAL_BOUNDS[1]:
            raise ValueError(f"dual_init must be in {list(DUAL_BOUNDS)}, got {self.dual_init}")


COST_CQL_FORMS = ("authors", "negated")


# ---------------------------------------------------------------------------------------------
# The corrected forms: each baseline where OSRL's code departs from its own method's paper,
# as a named variant whose only change is ``osrl_compat: false`` (docs/reference/baselines-osrl.md)


@dataclass(frozen=True)
class BCQLagFixedConfig(BCQLagConfig):
    """BCQ-Lag with the consistent cost critic: backups stop at episode ends, clipping and the
    actor's cost member on the pessimistic side."""

    algorithm = "ccac.algos.bcq_lag:BCQLagFixed"
    variant_of = "bcq_lag"

    osrl_compat: bool = False


@dataclass(frozen=True)
class BEARLagFixedConfig(BEARLagConfig):
    """BEAR-Lag with the consistent cost critic, as ``BCQLagFixedConfig``."""

    algorithm = "ccac.algos.bear_lag:BEARLagFixed"
    variant_of = "bear_lag"

    osrl_compat: bool = False


@dataclass(frozen=True)
class CPQFixedConfig(CPQConfig):
    """CPQ with the OOD term's gradient, the cost backup stopped at episode ends and the
    largest cost member."""

    algorithm = "ccac.algos.cpq:CPQFixed"
    variant_of = "cpq"

    osrl_compat: bool = False


@dataclass(frozen=True)
class COptiDICEFixedConfig(COptiDICEConfig):
    """COptiDICE with the threshold in the units of its cost estimate and the behaviour
    cloning's likelihood that of the squashed policy."""

    algorithm = "ccac.algos.coptidice:COptiDICEFixed"
    variant_of = "coptidice"

    osrl_compat: bool = False
