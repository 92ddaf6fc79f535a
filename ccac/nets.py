"""Networks shared by every algorithm: a ReLU MLP, the two actor heads built on it, batched
critic ensembles and the budget-conditioned Lagrange multiplier.

Budget-conditioned algorithms feed kappa as one extra raw input column (docs/reference/ccac.md), so nothing
here knows about budgets: callers concatenate ``[obs, kappa]`` themselves.
"""

from __future__ import annotations

import copy
import itertools
import math

import torch
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (256, 256),
        activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """Linear layers of the given hidden widths with ``activation`` (ReLU) between them; a
    linear output."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, size), activation()]
        width = size
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class DeterministicActor(nn.Module):
    """a = tanh(MLP(x)): a deterministic policy inside the [-1, 1] action box."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.net = mlp(in_dim, act_dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(x))


class SquashedGaussianActor(nn.Module):
    """a = tanh(u), u ~ N(mean(x), std(x)), with state-dependent log-std heads (docs/reference/ccac.md)."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.trunk = mlp(in_dim, hidden[-1], hidden[:-1])
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def _mean_log_std(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # The trunk's last layer is linear in mlp(); the ReLU makes it a hidden layer here.
        h = torch.relu(self.trunk(x))
        return self.mean(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, x: torch.Tensor, deterministic: bool = False,
               noise: torch.Tensor | None = None) -> torch.Tensor:
        """The action alone, reparameterised: for losses without an entropy term, which
        need not pay for the log-probability. ``noise``: the standard normal draw
        ``(B, act_dim)`` (torch's global generator's if None)."""
        return torch.tanh(self.sample_pre_tanh(x, deterministic, noise))

    def sample_pre_tanh(self, x: torch.Tensor, deterministic: bool = False,
                        noise: torch.Tensor | None = None) -> torch.Tensor:
        """u of the action tanh(u), reparameterised (BEAR's MMD compares actions there)."""
        mean, log_std = self._mean_log_std(x)
        if deterministic:
            return mean
        return mean + log_std.exp() * (torch.randn_like(mean) if noise is None else noise)

    def forward(self, x: torch.Tensor, deterministic: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, log-probability of the action), reparameterised so gradients flow."""
        mean, log_std = self._mean_log_std(x)
        std = log_std.exp()
        u = mean if deterministic else mean + std * torch.randn_like(mean)
        log_prob = torch.distributions.Normal(mean, std, validate_args=False).log_prob(u).sum(-1)
        # Change of variables for tanh, in the numerically stable form used by SAC codebases:
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
        log_prob = log_prob - (2 * (math.log(2.0) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def pre_tanh_log_prob(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """log N(u; mean(x), std(x)) of a pre-tanh value, without the change of variables."""
        mean, log_std = self._mean_log_std(x)
        return torch.distributions.Normal(mean, log_std.exp(),
                                          validate_args=False).log_prob(u).sum(-1)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """log pi(action | x) of given actions (weighted behaviour cloning); actions on the
        box's edge are pulled in by ``eps`` so their pre-tanh value is finite."""
        action = action.clamp(-1.0 + eps, 1.0 - eps)
        return (self.pre_tanh_log_prob(x, torch.atanh(action))
                - torch.log1p(-action.pow(2)).sum(-1))


# ------------------------------------------------------------------------------------------------
# Batched ensembles and the multiplier network (CCAC, docs/reference/ccac.md)


def _uniform_like_linear(tensor: torch.Tensor, fan_in: int) -> None:
    # nn.Linear's default initialisation, so an ensemble member starts like a plain MLP would.
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(tensor, -bound, bound)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: (E, B, in) -> (E, B, out).

    A 2-d input (B, in) is shared by every member (the usual case: all critics see the same
    pairs); it is broadcast without a copy.
    """

    def __init__(self, members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.members, self.in_dim, self.out_dim = members, in_dim, out_dim
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim))
        _uniform_like_linear(self.weight, in_dim)
        _uniform_like_linear(self.bias, in_dim)

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        weight, bias = self.weight, self.bias
        if detach_params:
            weight, bias = weight.detach(), bias.detach()
        if x.dim() == 2:
            x = x.expand(self.members, *x.shape)
        return torch.baddbmm(bias, x, weight)

    def extra_repr(self) -> str:
        return f"members={self.members}, in_dim={self.in_dim}, out_dim={self.out_dim}"


class EnsembleMLP(nn.Module):
    """E ReLU MLPs of the same shape evaluated together: (B, in) or (E, B, in) -> (E, B, out).

    One batched matmul per layer instead of one matmul per member and layer: at CCAC's sizes
    (4 members, 256 units, batch 512) the per-op overhead of a member-by-member loop is a
    visible share of an update (benchmarks/update_speed.py measures both).
    """

    def __init__(self, members: int, in_dim: int, out_dim: int,
                 hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        widths = (in_dim, *hidden, out_dim)
        self.members = members
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b)
                                    for a, b in itertools.pairwise(widths))

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``detach_params``: gradients reach the input but not the weights (an actor loss
        differentiates through a critic it does not train; this skips the weight gradients)."""
        for layer in self.layers[:-1]:
            # In place: baddbmm's backward needs its inputs, not its output, and these
            # activations are the largest tensors of an update (allocating them anew is slower).
            x = layer(x, detach_params).relu_()
        return self.layers[-1](x, detach_params)

    @classmethod
    def stack(cls, nets: list[nn.Sequential]) -> EnsembleMLP:
        """One member per plain ``mlp`` (linear layers, ReLU between), its weights copied:
        several runs' networks as one ensemble."""
        layers = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        first = layers[0]
        ensemble = cls(len(nets), first[0].in_features, first[-1].out_features,
                       tuple(linear.out_features for linear in first[:-1]))
        ensemble.to(first[0].weight.device)
        for index, linears in enumerate(layers):
            ensemble.set_member_tensors(list(ensemble.parameters()), index,
                                        [p for linear in linears for p in linear.parameters()])
        return ensemble

    def member_tensors(self, stacked: list[torch.Tensor], index: int) -> list[torch.Tensor]:
        """Of tensors shaped like this ensemble's parameters, in their order (the weights
        themselves, or an optimiser's moments of them), member ``index``'s, shaped and ordered
        like the parameters of the plain ``mlp`` it stands for."""
        return [t[index].T if i % 2 == 0 else t[index, 0] for i, t in enumerate(stacked)]

    @torch.no_grad()
    def set_member_tensors(self, stacked: list[torch.Tensor], index: int,
                           tensors: list[torch.Tensor]) -> None:
        """The inverse of :meth:`member_tensors`: write a plain mlp's tensors into member
        ``index`` of ``stacked``."""
        for i, (slot, tensor) in enumerate(zip(stacked, tensors, strict=True)):
            (slot[index] if i % 2 == 0 else slot[index, 0]).copy_(
                tensor.T if i % 2 == 0 else tensor)

    def member(self, index: int) -> nn.Sequential:
        """A standalone copy of one member as a plain ``mlp`` (for checks and comparisons)."""
        linears = [nn.Linear(layer.in_dim, layer.out_dim) for layer in self.layers]
        with torch.no_grad():
            for param, value in zip((p for linear in linears for p in linear.parameters()),
                                    self.member_tensors(list(self.parameters()), index)):
                param.copy_(value)
        modules: list[nn.Module] = []
        for linear in linears[:-1]:
            modules += [linear, nn.ReLU()]
        return nn.Sequential(*modules, linears[-1]).to(self.layers[0].weight.device)


class EnsembleCritic(nn.Module):
    """Q^1..Q^E(x) of x = [s, (kappa,) a]: an ensemble MLP, ``(B, in) -> (E, B)``.

    ``positive``: a softplus output, Q >= 0 (CCAC's critics, docs/reference/ccac.md); otherwise linear (the
    baselines', whose rewards may be negative)."""

    def __init__(self, in_dim: int, members: int = 4, hidden: tuple[int, ...] = (256, 256),
                 positive: bool = True):
        super().__init__()
        self.members = members
        self.positive = positive
        self.net = EnsembleMLP(members, in_dim, 1, hidden)

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        q = self.net(x, detach_params).squeeze(-1)
        return nn.functional.softplus(q) if self.positive else q


def critic_and_target(in_dim: int, members: int, hidden: tuple[int, ...], device,
                      positive: bool = True) -> tuple[EnsembleCritic, EnsembleCritic]:
    """A critic ensemble on ``device`` and its target copy (no gradients), for Polyak updates."""
    critic = EnsembleCritic(in_dim, members, hidden, positive=positive).to(device)
    return critic, copy.deepcopy(critic).requires_grad_(False)


class LoopEnsembleCritic(nn.Module):
    """The same function as :class:`EnsembleCritic`, evaluated one member at a time.

    The straightforward implementation, kept as the reference the batched one is checked and
    timed against; same interface, ``(B, in) -> (E, B)``.
    """

    def __init__(self, in_dim: int, members: int = 4, hidden: tuple[int, ...] = (256, 256),
                 positive: bool = True):
        super().__init__()
        self.members = members
        self.positive = positive
        self.nets = nn.ModuleList(mlp(in_dim, 1, hidden) for _ in range(members))

    @classmethod
    def from_ensemble(cls, critic: EnsembleCritic) -> LoopEnsembleCritic:
        loop = cls.__new__(cls)
        nn.Module.__init__(loop)
        loop.members = critic.members
        loop.positive = critic.positive
        loop.nets = nn.ModuleList(critic.net.member(i) for i in range(critic.members))
        return loop

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        outputs = []
        for net in self.nets:
            h = x
            for module in net:
                if isinstance(module, nn.Linear):
                    weight, bias = module.weight, module.bias
                    if detach_params:
                        weight, bias = weight.detach(), bias.detach()
                    h = nn.functional.linear(h, weight, bias)
                else:
                    h = module(h)
            outputs.append(h.squeeze(-1))
        q = torch.stack(outputs)
        return nn.functional.softplus(q) if self.positive else q


LOG_MULTIPLIER_MIN, LOG_MULTIPLIER_MAX = -20.0, 5.0


def clamp_straight_through(x: torch.Tensor, low: float | torch.Tensor,
                           high: float | torch.Tensor) -> torch.Tensor:
    """The clamped value with the gradient of the identity; ``low``/``high`` are numbers or
    tensors broadcast against ``x`` (per-column bounds).

    The reference code clamps in place on ``.data`` (the multipliers' log lambda, the CVAE
    decoder's output), which is this: a saturated multiplier still receives its loss's
    gradient, so once the constraint holds it can come down again (a plain clamp would leave it
    stuck at exp(5), pulled back only by the L2 term), and a decoder output outside the box
    is still pulled towards its target. ``x - x.detach()`` is exactly 0, so the value is the
    clamped one to the last bit (``x + (clamp(x) - x).detach()`` may round off the bound)."""
    return (x - x.detach()) + x.clamp(low, high).detach()


class MultiplierNet(nn.Module):
    """lambda(kappa) = exp(clamp(MLP(kappa), -20, 5)) > 0: a Lagrange multiplier per budget
    (the clamp passes gradients straight through, see :func:`clamp_straight_through`)."""

    def __init__(self, hidden: tuple[int, ...] = (512, 512)):
        super().__init__()
        self.net = mlp(1, 1, hidden)

    def log_lambda(self, kappa: torch.Tensor) -> torch.Tensor:
        """``kappa (B,)`` -> the network's raw output ``(B,)``, log lambda before the clamp."""
        return self.net(kappa.unsqueeze(-1)).squeeze(-1)

    def forward(self, kappa: torch.Tensor) -> torch.Tensor:
        """``kappa (B,)`` -> ``lambda (B,)``."""
        return clamp_straight_through(self.log_lambda(kappa), LOG_MULTIPLIER_MIN,
                                      LOG_MULTIPLIER_MAX).exp()


class KappaScale(nn.Module):
    """kappa as a network input: ``kappa * scale``, or with ``log`` ``log(1 + kappa) * scale``.
    The constraints keep comparing Q_c with the raw budget; only what the networks see is
    rescaled. ``scale`` is a buffer, so a loaded policy feeds its networks exactly as in
    training (``log`` comes from the algorithm's config).

    Why not raw kappa (the reference code): budgets of 0-200 next to observations of order 1
    dominate the first layer of every network, and the multiplier networks, whose only input it
    is, change by about kappa^2 times more per Adam step, so lambda can saturate before the
    critics have learnt anything."""

    def __init__(self, scale: float = 1.0, log: bool = False):
        super().__init__()
        self.log = log
        self.register_buffer("scale", torch.tensor(float(scale)))

    def set_from_max(self, kappa_max: float) -> None:
        """Map [0, kappa_max] onto [0, 1] (kappa_max below 1 is treated as 1)."""
        kappa_max = max(1.0, float(kappa_max))
        self.scale.fill_(1.0 / (math.log1p(kappa_max) if self.log else kappa_max))

    def forward(self, kappa: torch.Tensor) -> torch.Tensor:
        return (torch.log1p(kappa) if self.log else kappa) * self.scale


class ScalarMultiplier(nn.Module):
    """One lambda for every budget (the paper's scalar lambda_c); same interface as
    :class:`MultiplierNet`. Starts at lambda = 1, like a freshly initialised network roughly."""

    def __init__(self):
        super().__init__()
        self.log_lambda_param = nn.Parameter(torch.zeros(()))

    def log_lambda(self, kappa: torch.Tensor) -> torch.Tensor:
        # Project the parameter itself (the analogue of the reference's in-place clamp of a
        # network output): a straight-through clamp of a parameter would let it wind up far
        # past the bound while the constraint is violated, and keep lambda saturated as long.
        with torch.no_grad():
            self.log_lambda_param.clamp_(LOG_MULTIPLIER_MIN, LOG_MULTIPLIER_MAX)
        return self.log_lambda_param.expand(kappa.shape)

    def forward(self, kappa: torch.Tensor) -> torch.Tensor:
        return self.log_lambda(kappa).exp()


# ------------------------------------------------------------------------------------------------
# The behaviour model of BCQ-Lag, BEAR-Lag and CPQ


class ActionVAE(nn.Module):
    """A VAE of the dataset's actions given the state: q(z | s, a), p(a | s, z) with
    a = tanh(decoder). ``decode(s)`` samples z from the prior clipped to [-0.5, 0.5] (BCQ's
    choice: the decoder's well-covered centre, so samples stay near the data)."""

    LOG_STD_MIN, LOG_STD_MAX = -4.0, 15.0

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (400, 400),
                 latent_dim: int | None = None):
        super().__init__()
        self.latent_dim = latent_dim or 2 * act_dim
        self.encoder = mlp(obs_dim + act_dim, 2 * self.latent_dim, hidden)
        self.decoder = mlp(obs_dim + self.latent_dim, act_dim, hidden)

    def encode(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.encoder(torch.cat([s, a], dim=-1)).chunk(2, dim=-1)
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def decode(self, s: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        return torch.tanh(self.decode_pre_tanh(s, z))

    def decode_pre_tanh(self, s: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """The decoder's output before the tanh that puts it in the action box."""
        if z is None:
            z = self.prior_latents(s.shape[:-1], s.device)
        return self.decoder(torch.cat([s, z], dim=-1))

    def prior_latents(self, shape: tuple[int, ...], device, generator: torch.Generator | None
                      = None) -> torch.Tensor:
        """What ``decode`` draws when given no z: the prior clipped to [-0.5, 0.5]."""
        return torch.randn(*shape, self.latent_dim, device=device,
                           generator=generator).clamp(-0.5, 0.5)

    def kl(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """KL(q(z | s, a) || N(0, I)) per pair, averaged over latent dimensions: ``(B,)``."""
        mean, log_std = self.encode(s, a)
        return 0.5 * (mean.pow(2) + (2 * log_std).exp() - 1 - 2 * log_std).mean(-1)

    def loss(self, s: torch.Tensor, a: torch.Tensor, beta: float = 0.5,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """MSE reconstruction + beta * KL (both means); ``noise`` is the reparameterisation's
        standard normal draw ``(B, latent_dim)`` (drawn here if None)."""
        mean, log_std = self.encode(s, a)
        if noise is None:
            noise = torch.randn_like(mean)
        recon = self.decode(s, mean + log_std.exp() * noise)
        kl = 0.5 * (mean.pow(2) + (2 * log_std).exp() - 1 - 2 * log_std).mean()
        return nn.functional.mse_loss(recon, a) + beta * kl


class LogScalar(nn.Module):
    """A learnable positive scalar exp(log_value): an entropy temperature or a penalty weight
    tuned by dual ascent. A module so it is saved and loaded with the other weights."""

    def __init__(self, log_init: float = 0.0):
        super().__init__()
        self.log_value = nn.Parameter(torch.tensor(float(log_init)))

    def forward(self) -> torch.Tensor:
        return self.log_value.exp()


class SoftplusScalar(nn.Module):
    """A learnable non-negative scalar softplus(raw), ``raw`` starting at ``raw_init`` (OSRL's
    COptiDICE parametrises its lambda and tau so, from 1)."""

    def __init__(self, raw_init: float = 1.0):
        super().__init__()
        self.raw = nn.Parameter(torch.tensor(float(raw_init)))

    def forward(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw)


def dual_step(log_value: torch.Tensor, violation: torch.Tensor | float, lr: float,
              bounds: tuple[float, float]) -> None:
    """OSRL's dual ascent on a log-parametrised weight w, in place: log w += lr w violation,
    then clamped to ``bounds`` (the gradient of w * violation with respect to log w).
    ``violation`` may stay a tensor on the device (no wait for it); it is rounded to the
    weight's dtype first, as a Python float would be."""
    with torch.no_grad():
        if isinstance(violation, torch.Tensor):
            violation = violation.to(log_value.dtype)
        log_value += lr * log_value.exp() * violation
        log_value.clamp_(*bounds)


def fused_adam(params, lr: float) -> torch.optim.Optimizer:
    """Adam in torch's fused kernel: the same algorithm in one pass over each tensor, about 3x
    faster than the default per-tensor loop on a CPU (torch >= 2.4; older versions lack it)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def split_adam_state(stacked: dict, index: int, to_member, param_groups: list) -> dict:
    """Run ``index``'s Adam state dict out of one Adam over stacked parameters: each moment
    through ``to_member(tensors, index)`` (a list over the parameters, in order), the shared
    step count copied, ``param_groups`` the run's own optimiser's (its settings and ids). Adam
    is elementwise, so one Adam over K stacked runs is K Adams."""
    state = stacked["state"]
    ids = sorted(state)
    out = {i: {"step": state[i]["step"].clone()} for i in ids}
    for key in ("exp_avg", "exp_avg_sq"):
        for i, tensor in zip(ids, to_member([state[i][key] for i in ids], index)):
            out[i][key] = tensor.clone()
    return {"state": out, "param_groups": param_groups}


def merge_adam_states(optimizer: torch.optim.Optimizer, states: list[dict], set_member) -> None:
    """Load K runs' Adam state dicts into ``optimizer`` over their stacked parameters, each
    run's moments written by ``set_member(slots, index, tensors)``. States without moments
    (an optimiser that has not stepped) leave ``optimizer`` fresh."""
    if not states[0]["state"]:
        return
    params = [p for group in optimizer.param_groups for p in group["params"]]
    ids = sorted(states[0]["state"])
    merged = {}
    for i, param in zip(ids, params, strict=True):
        merged[i] = {"step": states[0]["state"][i]["step"].clone(),
                     "exp_avg": torch.zeros_like(param), "exp_avg_sq": torch.zeros_like(param)}
    for index, state in enumerate(states):
        for key in ("exp_avg", "exp_avg_sq"):
            set_member([merged[i][key] for i in ids], index, [state["state"][i][key] for i in ids])
    optimizer.load_state_dict({"state": merged,
                               "param_groups": optimizer.state_dict()["param_groups"]})


@torch.no_grad()
def polyak_update(pairs, tau: float) -> None:
    """target <- (1 - tau) target + tau online for each (target, online) module pair, in one
    fused pass over all their parameters."""
    targets = [p for target, _ in pairs for p in target.parameters()]
    onlines = [p for _, online in pairs for p in online.parameters()]
    torch._foreach_lerp_(targets, onlines, tau)
