"""What every algorithm provides, the registry of algorithms, and loading a trained policy.

An algorithm is a class with

* ``name`` and ``Config`` (a frozen dataclass of documented settings, deriving from
  :class:`AlgoConfig`, in a module that imports no torch) as class attributes; the config
  class also carries the algorithm's registry facts (its authors' number of steps, whether it
  is budget-adaptive, its stacked form), which the class reads from it;
* ``__init__(config, obs_dim, act_dim, budget, device)``: builds its networks and optimisers,
  registers them in ``self.nets`` / ``self.optimizers`` (that is all checkpointing needs);
* ``prepare_data(data, source)``: the dataset it trains on (default: all of it; BC-safe keeps
  the safe trajectories; data statistics an algorithm needs at act time belong in buffers of
  its nets, so they are saved with the weights);
* ``update(batch) -> metrics``: one gradient step on a :class:`~ccac.data.sampling.Batch`;
* ``act(obs, kappa) -> actions``: deterministic, batched numpy in and out. Fixed-threshold
  methods were trained for ``budget`` and ignore ``kappa``; budget-adaptive ones feed it in.

The training loop (``ccac.train``) and the rollout (``ccac.rollout``) use nothing else.
"""

from __future__ import annotations

import importlib
import json
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from ccac.algos.configs import AlgoConfig
from ccac.algos.registry import ALGORITHMS
from ccac.data.dataset import Dataset
from ccac.data.sampling import Batch, TransitionSampler
from ccac.io import load_weights
from ccac.nets import critic_and_target


class _ConfigFact:
    """A class attribute read off the algorithm's config class (its registry entry), so each
    fact is stated once, there."""

    def __set_name__(self, owner, name: str):
        self.name = name

    def __get__(self, instance, owner):
        return getattr(owner.Config, self.name)


class _StackedForm:
    """The stacked form the config names (``AlgoConfig.stacked_form``), imported on first use;
    None where the algorithm has none."""

    def __get__(self, instance, owner):
        path = owner.Config.stacked_form
        if path is None:
            return None
        module_name, class_name = path.split(":")
        return getattr(importlib.import_module(module_name), class_name)


class Algorithm(ABC):
    name: ClassVar[str]
    Config: ClassVar[type[AlgoConfig]]
    budget_adaptive = _ConfigFact()
    # A stateful policy acts on its own history: the rollout calls reset(n, budget) before n
    # episodes, act(obs, kappa, env_ids) with the envs' ids, and observe(env_ids, rewards,
    # costs) after each step.
    stateful: ClassVar[bool] = False
    # K runs of the algorithm trained as one (``ccac.train.train_runs``): a class built from
    # the K agents and K torch generators (each continuing its run's stream of torch draws),
    # with ``update(batch with a leading run axis) -> [metrics per run]``, ``unstack()`` and
    # ``restack()``; None where the algorithm trains one run per process.
    Stacked = _StackedForm()
    # Optimisers whose gradients ``step`` zeroes instead of dropping (set_to_none=False), so
    # Adam also moves, by its momentum, parameters that the pass's loss does not involve.
    grads_zeroed_not_dropped: frozenset[str] = frozenset()

    def __init__(self, config: AlgoConfig, obs_dim: int, act_dim: int, budget: float,
                 device: str | torch.device = "cpu"):
        self.config = config
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.budget = float(budget)
        self.device = torch.device(device)
        # Subclasses register everything with state here; state_dict() walks these two.
        self.nets: dict[str, nn.Module] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    def prepare_data(self, data: Dataset, source: str = "<dataset>") -> Dataset:
        """The part of ``data`` to train on. ``source`` names the file in error messages."""
        return data

    def make_sampler(self, data: Dataset, device: torch.device, seed: int):
        """What ``update`` is fed: uniform transitions by default (sequence models override
        this). Anything with ``sample(batch_size)``, ``get_state()`` and ``set_state()``."""
        return TransitionSampler(data, device, seed)

    @abstractmethod
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step. Metric values are detached 0-d tensors, never Python floats: the
        training loop sums them on the device and converts only at its log steps, so a GPU run
        does not wait for the device on every update (tests/test_algorithms.py checks both)."""

    @abstractmethod
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """Deterministic float32 actions ``(n, act_dim)`` for ``obs (n, obs_dim)``,
        ``kappa (n,)``."""

    # -- state -----------------------------------------------------------------------------------
    def extra_state(self) -> dict:
        """Non-tensor training state outside nets/optimisers (e.g. a PID integrator)."""
        return {}

    def load_extra_state(self, state: dict) -> None:
        pass

    def state_dict(self, optimizers: bool = True) -> dict:
        """Weights (always) and optimiser states (for checkpoints; the policy file omits them)."""
        state = {"nets": {name: net.state_dict() for name, net in self.nets.items()},
                 "extra": self.extra_state()}
        if optimizers:
            state["optimizers"] = {name: opt.state_dict() for name, opt in self.optimizers.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        for name, net in self.nets.items():
            net.load_state_dict(state["nets"][name])
        for name, opt in self.optimizers.items():
            if "optimizers" in state:
                opt.load_state_dict(state["optimizers"][name])
                if name in self.grads_zeroed_not_dropped:
                    _restore_zeroed_grads(opt)
        self.load_extra_state(state.get("extra", {}))

    # -- helpers for subclasses --------------------------------------------------------------------
    def step(self, names: tuple[str, ...] | str, loss: torch.Tensor) -> None:
        """One backward pass of ``loss`` and a step of the named optimisers (names not
        registered, such as an optional network's, are skipped). Several optimisers share a
        pass when their losses involve disjoint parameters and detach every cross term."""
        names = (names,) if isinstance(names, str) else names
        names = [name for name in names if name in self.optimizers]
        optimizers = [self.optimizers[name] for name in names]
        for name, optimizer in zip(names, optimizers):
            optimizer.zero_grad(set_to_none=name not in self.grads_zeroed_not_dropped)
        loss.backward()
        for optimizer in optimizers:
            optimizer.step()

    def make_critics(self, in_dim: int, members: int, hidden: tuple[int, ...],
                     names: tuple[str, ...] = ("reward_critic", "cost_critic")
                     ) -> dict[str, nn.Module]:
        """Unbounded critic ensembles and their target copies, made in the order of ``names``
        (their initial weights follow from it) and set as attributes NAME and NAME_target;
        returns the four by those names, for ``self.nets``."""
        made = {}
        for name in names:
            critic, target = critic_and_target(in_dim, members, hidden, self.device,
                                               positive=False)
            setattr(self, name, critic)
            setattr(self, f"{name}_target", target)
            made[name], made[f"{name}_target"] = critic, target
        return made

    def as_tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)


def adam_optimizers(groups: dict[str, tuple[nn.Module | tuple[nn.Module, ...], float]]
                    ) -> dict[str, torch.optim.Optimizer]:
    """One Adam per name, over the parameters of its module(s) in order, at its learning rate:
    ``{"critics": ((reward_critic, cost_critic), 1e-3)}``. Plain Adam, no weight decay or
    clipping: what the baselines' authors use."""
    optimizers = {}
    for name, (modules, lr) in groups.items():
        modules = modules if isinstance(modules, tuple) else (modules,)
        optimizers[name] = torch.optim.Adam([p for m in modules for p in m.parameters()], lr=lr)
    return optimizers


def _restore_zeroed_grads(optimizer: torch.optim.Optimizer) -> None:
    """Give every parameter the optimiser has stepped a zero gradient, as it has in the run
    that saved the state: there each gradient, once made, is only ever zeroed, so Adam steps
    the parameter in every later pass. Without this a resumed run would skip those steps until
    the parameter's own loss came round again, and part from the unbroken run."""
    for group in optimizer.param_groups:
        for param in group["params"]:
            if param.grad is None and optimizer.state.get(param):
                param.grad = torch.zeros_like(param)


def get_algorithm(name: str) -> type[Algorithm]:
    try:
        module_name, class_name = ALGORITHMS[name].split(":")
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}") from None
    return getattr(importlib.import_module(module_name), class_name)


def read_run_config(run_dir: str | Path) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.json (not a run directory of `ccac train`)")
    return json.loads(path.read_text())


def run_file(run: dict, key: str) -> str | None:
    """A file a run's config.json names (``data``, ``generator``): the path as given if it
    exists (relative paths survive moving the project), else the absolute one recorded beside
    it as ``<key>_resolved``; None if the run has none."""
    path = run.get(key)
    if path is None:
        return None
    return path if Path(path).exists() else run.get(f"{key}_resolved", path)


def load_policy(run_dir: str | Path, device: str | torch.device = "cpu") -> Algorithm:
    """Rebuild the trained algorithm of a run directory (config.json + policy.pt)."""
    run = read_run_config(run_dir)
    weights = Path(run_dir) / "policy.pt"
    if not weights.exists():
        raise FileNotFoundError(f"{run_dir}: no policy.pt (training not finished?)")
    cls = get_algorithm(run["algorithm"])
    algo = cls(cls.Config(**run["config"]), run["obs_dim"], run["act_dim"], run["budget"], device)
    algo.load_state_dict(load_weights(weights))
    return algo
