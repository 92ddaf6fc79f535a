"""K runs of one algorithm stepped as one, through ``torch.func.vmap``.

:class:`StackedRuns` holds K agents' networks as one set of tensors with a leading run axis
and evaluates the algorithm's own code on all K at once: ``call(fn, *args)`` runs ``fn`` (which
uses the first agent's modules) under ``vmap`` with each run's weights swapped in by
``functional_call``, so each run computes what it computes alone, in batched kernels. One
optimiser per name of the agents' steps all K runs; Adam is elementwise, so that is K Adams.

What an algorithm's stacked form (``Algorithm.Stacked``) writes on top is its update's order of
calls and steps, and whatever state lives outside its networks (a PID multiplier). Its
update must draw no noise inside ``call`` (vmap refuses random operations): it draws each
run's noise up front from that run's generator, in the order the run alone draws it from
torch's, so K stacked runs are the K runs trained apart (to rounding; tests/test_stacked.py).
"""

from __future__ import annotations

from dataclasses import fields

import torch
from torch import nn
from torch.func import functional_call, vmap
from torch.utils._pytree import tree_map

from ccac.data.sampling import Batch


# Optimiser state the K runs share (they step together); every other entry (Adam's moments)
# is shaped like its parameter and per run.
SHARED_STATE = frozenset({"step"})


class _Apply(nn.Module):
    """The agent's networks as one module, whose forward runs a function: ``functional_call``
    swaps every network's weights at once for the function's duration."""

    def __init__(self, nets: dict[str, nn.Module]):
        super().__init__()
        self.nets = nn.ModuleDict(nets)

    def forward(self, fn, *args):
        return fn(*args)


def _stack(tensors: list[torch.Tensor], requires_grad: bool) -> torch.Tensor:
    return torch.stack([t.detach() for t in tensors]).requires_grad_(requires_grad)


class StackedRuns:
    """K agents of one algorithm and configuration as stacked tensors (see the module
    docstring). ``call`` and ``step`` are the update's pieces; ``tensors(params)`` gives the
    stacked tensors of some of the first agent's parameters (for Polyak averaging);
    ``unstack()`` writes the weights and optimiser states back into the K agents, whose files
    are then a single run's, ``restack()`` reads them from there."""

    def __init__(self, agents: list, modules=None):
        """``modules(agent)``: the networks each run has its own of, by name (default the
        agent's ``nets``; add those that are not trained or saved, such as a frozen
        generator, or the first run's would serve every run)."""
        modules = modules or (lambda agent: agent.nets)
        self.agents = agents
        self.template = _Apply(modules(agents[0]))
        self._wrapped = [_Apply(modules(agent)) for agent in agents]
        named = [dict(w.named_parameters()) for w in self._wrapped]
        self.params = {name: _stack([n[name] for n in named], p.requires_grad)
                       for name, p in named[0].items()}
        buffers = [dict(w.named_buffers()) for w in self._wrapped]
        self.buffers = {name: _stack([b[name] for b in buffers], False) for name in buffers[0]}
        self._name_of = {id(p): name for name, p in named[0].items()}
        self.optimizers = {}
        for key, optimizer in agents[0].optimizers.items():
            (group,) = optimizer.param_groups  # one group per optimiser, as every algorithm has
            settings = {k: v for k, v in group.items() if k != "params"}
            self.optimizers[key] = type(optimizer)(
                [self.params[self._name_of[id(p)]] for p in group["params"]], **settings)
        self.zeroed_not_dropped = agents[0].grads_zeroed_not_dropped
        self.restack()

    # -- the update's pieces -------------------------------------------------------------------
    def call(self, fn, *args):
        """``fn(*args)`` for every run at once: ``fn`` uses the first agent's networks, each
        argument has a leading run axis (a :class:`Batch`'s fields too), and so has every
        tensor it returns."""
        def one_run(params, buffers, *run_args):
            run_args = [_as_batch(a) for a in run_args]
            return functional_call(self.template, (params, buffers), (fn, *run_args))

        args = [_as_fields(a) for a in args]
        # Tensors carry the run axis; None (a draw a run's settings do not make) carries none.
        in_dims = tree_map(lambda leaf: None if leaf is None else 0, (self.params, self.buffers,
                                                                      *args))
        return vmap(one_run, in_dims=in_dims)(self.params, self.buffers, *args)

    def step(self, names: tuple[str, ...] | str, loss: torch.Tensor) -> None:
        """``Algorithm.step`` for the K runs: ``loss`` is the sum of the runs' losses, whose
        gradient in each run's slice is that run's own."""
        names = (names,) if isinstance(names, str) else names
        optimizers = [(name, self.optimizers[name]) for name in names
                      if name in self.optimizers]
        for name, optimizer in optimizers:
            optimizer.zero_grad(set_to_none=name not in self.zeroed_not_dropped)
        loss.backward()
        for _, optimizer in optimizers:
            optimizer.step()

    def tensors(self, params) -> list[torch.Tensor]:
        """The stacked tensors of some of the first agent's parameters, in their order."""
        return [self.params[self._name_of[id(p)]] for p in params]

    # -- to and from the agents ----------------------------------------------------------------
    @torch.no_grad()
    def unstack(self) -> None:
        for index, (agent, wrapped) in enumerate(zip(self.agents, self._wrapped)):
            for name, tensor in wrapped.named_parameters():
                tensor.copy_(self.params[name][index])
            for name, tensor in wrapped.named_buffers():
                tensor.copy_(self.buffers[name][index])
            for key, stacked in self.optimizers.items():
                own = agent.optimizers[key]
                state = {}
                for i, leaf in enumerate(stacked.param_groups[0]["params"]):
                    if leaf in stacked.state:
                        state[i] = {k: v.clone() if k in SHARED_STATE else v[index].clone()
                                    for k, v in stacked.state[leaf].items()}
                own.load_state_dict({"state": state,
                                     "param_groups": own.state_dict()["param_groups"]})

    @torch.no_grad()
    def restack(self) -> None:
        for index, wrapped in enumerate(self._wrapped):
            for name, tensor in wrapped.named_parameters():
                self.params[name][index].copy_(tensor)
            for name, tensor in wrapped.named_buffers():
                self.buffers[name][index].copy_(tensor)
        for key, stacked in self.optimizers.items():
            states = [agent.optimizers[key].state_dict()["state"] for agent in self.agents]
            if not states[0]:
                continue  # not stepped yet: the stacked optimiser stays fresh
            merged = {}
            for i, leaf in enumerate(stacked.param_groups[0]["params"]):
                merged[i] = {k: v.clone() if k in SHARED_STATE
                             else torch.stack([s[i][k] for s in states])
                             for k, v in states[0][i].items()}
            stacked.load_state_dict({"state": merged,
                                     "param_groups": stacked.state_dict()["param_groups"]})
            if key in self.zeroed_not_dropped:
                for leaf in stacked.param_groups[0]["params"]:
                    if leaf.grad is None:
                        leaf.grad = torch.zeros_like(leaf)


def _as_fields(value):
    return {f.name: getattr(value, f.name) for f in fields(Batch)} if isinstance(value, Batch) \
        else value


def _as_batch(value):
    return Batch(**value) if isinstance(value, dict) and value.keys() == _BATCH_FIELDS else value


_BATCH_FIELDS = {f.name for f in fields(Batch)}
