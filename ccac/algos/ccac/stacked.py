"""K ``ccac`` runs trained as one (``ccac train --seeds``): the stacked form the config names
(``CCACConfig.stacked_form``), kept apart from the method so that ``method.py`` reads as the
paper's algorithm for one run. Each run's draws are made up front from its own streams
(``CCAC.draw``) and handed to the method's own loss functions under ``torch.func`` (through
``ccac.algos.stacking``)."""

from __future__ import annotations

import torch

from ccac.algos.ccac.generator import stacked_generator_step
from ccac.algos.ccac.method import CCAC, Draws
from ccac.algos.stacking import StackedRuns
from ccac.data.sampling import Batch


class StackedCCAC:
    """K ``ccac`` runs stepped as one (``ccac.algos.stacking``): ``CCAC.update``'s passes in
    its order (the fine-tuned generator's CVAE and classifier steps, the critics with
    lambda_c, the actor with lambda_a, Polyak averaging), each run's draws made up front from
    its own streams (``CCAC.draw``). Under vmap every row goes through with a mask, as on a
    GPU, not gathered (a data-dependent number of rows cannot be batched); the losses are the
    same. The named variants draw in their own hooks and train one run per process."""

    def __init__(self, agents: list[CCAC], generators: list[torch.Generator]):
        self.agents, self.generators = agents, generators
        # A frozen generator is not among the nets (not trained, not saved), but is each run's.
        self.runs = StackedRuns(agents, lambda agent: agent.nets if agent.generator is None
                                else {**agent.nets, "generator": agent.generator})
        self._targets = tuple(self.runs.tensors(params) for params in agents[0]._polyak_pairs)

    def update(self, batch: Batch) -> list[dict[str, torch.Tensor]]:
        first = self.agents[0]
        path = first.gather_ood, first.dedupe_kappa
        first.gather_ood = first.dedupe_kappa = False  # the calls below run the first agent's code
        try:
            return self._update(batch)
        finally:
            first.gather_ood, first.dedupe_kappa = path

    def _update(self, batch: Batch) -> list[dict[str, torch.Tensor]]:
        first, runs = self.agents[0], self.runs
        rows = batch.obs.shape[1]
        each = [agent.draw(rows, g) for agent, g in zip(self.agents, self.generators)]
        draws = Draws(*(None if parts[0] is None else torch.stack(parts)
                        for parts in zip(*each)))
        metrics: dict[str, torch.Tensor] = {}
        if first.generator_trainer is not None:
            generator_metrics = stacked_generator_step(runs, first.generator_trainer, batch,
                                                       draws.cvae, draws.pick, "generator_")
            metrics.update({f"generator_{k}": v for k, v in generator_metrics.items()})
        losses, critic_metrics = runs.call(
            lambda b, d: first.critic_losses(b, first.policy_input(b), d), batch, draws)
        runs.step(first.critic_optimizers, sum(losses.values()).sum())
        actor_loss_sum, actor_metrics = runs.call(
            lambda b, d: first.actor_losses(b, first.policy_input(b), d), batch, draws)
        runs.step(("actor", first._multiplier_optimizers[1]), actor_loss_sum.sum())
        with torch.no_grad():
            torch._foreach_lerp_(*self._targets, first.config.tau)
        metrics.update(critic_metrics)
        metrics.update(actor_metrics)
        return [{name: value[k] for name, value in metrics.items()}
                for k in range(len(self.agents))]

    def unstack(self) -> None:
        self.runs.unstack()

    def restack(self) -> None:
        self.runs.restack()
