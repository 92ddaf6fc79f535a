"""Training-side health checks of a trained CCAC policy, from the dataset alone (no rollouts).

The failures seen on our data show up here before any evaluation episode is run: a cost critic
stuck in the flat part of its softplus, Q values far below the discounted returns the data
actually collected, an actor pinned to a corner of the action box. ``ccac diagnose`` prints
this report; nothing in it is used to select or tune a model.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ccac.algos.base import load_policy, read_run_config, run_file
from ccac.algos.registry import CCAC_FAMILY
from ccac.algos.ccac.generator import GeneratorError
from ccac.algos.ccac.generator_file import load_generator
from ccac.algos.ccac.pretrain import HoldoutSet, split_episodes
from ccac.data import dataset
from ccac.data.dataset import Dataset, discounted_to_go
from ccac.data.sampling import TransitionSampler
from ccac.io import load_weights
from ccac.runtime import forked_global_rng

FLAT_SOFTPLUS = -10.0  # softplus'(x) = sigmoid(x) < 5e-5 below this: no gradient to speak of
SATURATED = 0.99  # |a| above this: tanh's gradient is below 2%


@torch.no_grad()
def critic_report(algo, data: Dataset, rows: int = 4096, seed: int = 0) -> dict[str, float]:
    """Health figures of a CCAC policy on ``rows`` random dataset transitions.

    * ``q_cost_data`` / ``mc_cost_data``: Q_c(s, a, kappa) at the data's actions against the
      cost the data went on to collect from there, discounted as Q_c is (the behaviour
      policy's value, a yardstick of scale rather than the learnt policy's value);
    * ``q_reward_data`` / ``mc_reward_data``: likewise, rewards scaled as in training;
    * ``cost_flat_share``, ``reward_flat_share``: share of (row, member) pre-activations in the
      softplus's flat region (0 for a linear output);
    * ``q_cost_pi``: Q_c at the actor's deterministic action;
    * ``actor_saturated_share`` against ``data_saturated_share``: action components beyond
      +-0.99."""
    for name in ("actor", "cost_critic", "reward_critic", "kappa_scale"):
        if not hasattr(algo, name):
            raise ValueError(f"diagnose needs a CCAC policy (no {name!r} on {type(algo).__name__})")
    c = algo.config
    index, act, kappa, x = _data_rows(algo, data, rows, seed)
    mc_cost = discounted_to_go(data.costs, data.episode, c.cost_discount)[index]
    mc_reward = discounted_to_go(data.rewards * c.reward_scale, data.episode, c.gamma)[index]
    xa = torch.cat([x, act], dim=1)
    pi = algo.actor.sample(x, deterministic=True)

    def flat_share(critic) -> float:
        if not getattr(critic, "positive", True):
            return 0.0
        return float((critic.net(xa).squeeze(-1) < FLAT_SOFTPLUS).float().mean())

    q_cost = _q_cost(algo, x, act, kappa)
    q_reward = algo.reward_critic(xa).min(0).values
    q_cost_pi = _q_cost(algo, x, pi, kappa)
    return {
        "q_cost_data": float(q_cost.mean()), "mc_cost_data": float(mc_cost.mean()),
        "q_reward_data": float(q_reward.mean()), "mc_reward_data": float(mc_reward.mean()),
        "cost_flat_share": flat_share(algo.cost_critic),
        "reward_flat_share": flat_share(algo.reward_critic),
        "q_cost_pi": float(q_cost_pi.mean()), "kappa_data": float(kappa.mean()),
        "actor_saturated_share": float((pi.abs() > SATURATED).float().mean()),
        "data_saturated_share": float((act.abs() > SATURATED).float().mean()),
    }


KAPPA_BANDS = (0.0, 1.0, 10.0, 40.0, math.inf)


@torch.no_grad()
def cost_excess_by_kappa(algo, data: Dataset, rows: int = 4096, seed: int = 0
                         ) -> dict[str, float]:
    """Mean Q_c(s, a, kappa) - kappa at the data's own actions, per band of kappa labels
    (``q_cost_excess@[lo,hi)``; NaN for an empty band), aggregated as the actor sees it.

    A pair's kappa label is its cost-to-go, so an exact undiscounted critic reads 0 in every
    band. A positive excess at the bands of the evaluated budgets means the actor's bound
    Q_c <= kappa is infeasible there even at the data's actions."""
    _, act, kappa, x = _data_rows(algo, data, rows, seed)
    excess = _q_cost(algo, x, act, kappa) - kappa
    report = {}
    for lo, hi in zip(KAPPA_BANDS[:-1], KAPPA_BANDS[1:]):
        band = (kappa >= lo) & (kappa < hi)
        report[f"q_cost_excess@[{lo:g},{hi:g})"] = _mean(excess[band])
    return report


def action_preference(algo, data: Dataset, max_kappa: float, rows: int = 4096, seed: int = 0
                      ) -> dict[str, float]:
    """Where the actor departs from the data's actions on purpose, and whether Q_c drives it:
    over up to ``rows`` transitions whose kappa label is at most ``max_kappa`` (the evaluated
    budgets' range), per action component j,

    * ``actor_shift[j]``: mean(pi_j(s, kappa) - a_j), the deterministic actor against the
      data's action taken with that cost-to-go, and
    * ``q_cost_grad_pi[j]``: mean dQ_c/da_j at the actor's action (aggregated as the actor
      sees it), the direction the Eq. 8 term pushes it (it lowers Q_c along -grad).

    On data with a known symmetry an exact critic has no systematic gradient along a
    symmetric component; a shift and a gradient of opposite signs there mean the actor
    follows a preference of Q_c that the dynamics do not support
    (docs/findings/overspending.md). NaN where no transition is within ``max_kappa``."""
    within = np.flatnonzero(data.kappa <= max_kappa)
    shift = grad = [float("nan")] * algo.act_dim
    if len(within):
        _, act, kappa, x = _data_rows(algo, data, rows, seed, among=within)
        with torch.no_grad():
            pi = algo.actor.sample(x, deterministic=True)
        pi.requires_grad_(True)
        grad, = torch.autograd.grad(_q_cost(algo, x, pi, kappa).sum(), pi)
        shift, grad = (pi.detach() - act).mean(0).tolist(), grad.mean(0).tolist()
    report = {}
    for j in range(algo.act_dim):
        report[f"actor_shift[{j}]"] = float(shift[j])
        report[f"q_cost_grad_pi[{j}]"] = float(grad[j])
    return report


def classifier_preference(generator, data: Dataset, budgets, rows: int = 4096, seed: int = 0
                          ) -> dict[str, float]:
    """Which way the OOD classifier's score moves with each action component:
    ``classifier_grad@b[j]`` = mean dh(s, a | b)/da_j over up to ``rows`` transitions of the
    data, for each budget b.

    The classifier learns what tells a pair over budget b from one within it. Where the data's
    cheap and costly episodes differ along a component that does not cause the cost, it learns
    that difference anyway, and the OOD push hands it to Q_c
    (docs/findings/overspending.md). Compare the sign with ``q_cost_grad_pi[j]``."""
    index = _sample_rows(np.arange(len(data)), rows, seed)
    device = generator.state_min.device
    obs = torch.as_tensor(data.observations[index], device=device)
    act = torch.as_tensor(data.actions[index], device=device).requires_grad_(True)
    report = {}
    for budget in budgets:
        score = generator.classifier(obs, act, torch.full((len(obs),), float(budget),
                                                          device=device))
        grad, = torch.autograd.grad(score.sum(), act)
        for j, value in enumerate(grad.mean(0).tolist()):
            report[f"classifier_grad@{budget:g}[{j}]"] = value
    return report


def rank_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: the chance that a random positive scores above a random
    negative, ties counting one half (Mann-Whitney U over both counts); NaN without both."""
    scores, labels = np.asarray(scores, dtype=float), np.asarray(labels).astype(bool)
    positives, negatives = int(labels.sum()), int((~labels).sum())
    if positives == 0 or negatives == 0:
        return float("nan")
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # Average ranks (1-based) over runs of equal scores.
    starts = np.flatnonzero(np.r_[True, sorted_scores[1:] != sorted_scores[:-1]])
    ends = np.r_[starts[1:], len(scores)]
    for start, end in zip(starts, ends):
        ranks[order[start:end]] = (start + 1 + end) / 2
    u = ranks[labels].sum() - positives * (positives + 1) / 2
    return float(u / (positives * negatives))


def edge_actions(actions: torch.Tensor) -> torch.Tensor:
    """``(n, 2 * act_dim + 1, act_dim)``: each action with one component pushed to -1 and to
    +1 (``2 * act_dim`` variants), and the box's corner nearest to it (every component at
    the edge on its own side; 0 goes to +1): where converged CCAC actors act."""
    n, act_dim = actions.shape
    pushed = actions[:, None, :].repeat(1, 2 * act_dim, 1)
    for j in range(act_dim):
        pushed[:, 2 * j, j], pushed[:, 2 * j + 1, j] = -1.0, 1.0
    corner = torch.where(actions < 0, -1.0, 1.0)[:, None, :]
    return torch.cat([pushed, corner], dim=1)


@torch.no_grad()
def generator_warmup_metrics(generator, data: Dataset, budgets, seed: int = 0,
                             samples: int = 4096, starts: int = 1024) -> dict[str, float]:
    """What a CCAC policy phase would get from this generator (docs/findings/generator-warmup.md):

    * on the held-out episodes of the generator's own split (its seed and config, as
      ``ccac train-generator`` made them): ``holdout_recon_loss``, ``holdout_kl_loss``,
      ``holdout_classifier_acc`` and ``holdout_classifier_auc`` of the classifier's score
      against the labels it is trained on (kappa > kappa_bar, one drawn kappa_bar per pair);
    * per budget b, of ``samples`` pairs decoded for b from latents fixed by ``seed`` (the
      OOD term's candidates): ``generated_flagged@b``, the share the classifier flags for b,
      and ``generated_edge@b``, the share with an action component beyond +-0.99;
    * per budget b, at up to ``starts`` of the data's episode start states (fixed by
      ``seed``): the mean score h(s_0, a | b) at the data's own first action
      (``start_data_score@b``) and at its ``edge_actions`` (``start_edge_score@b``), and the
      share of edge actions flagged (``start_edge_flagged@b``).

    ``seed`` is the generator's training seed (its file's): it fixes the held-out split, and
    the latents and start states are drawn from it, so every snapshot of one run is measured
    on the same pairs."""
    device = generator.state_min.device
    config = generator.config
    _, held = split_episodes(data, config.holdout_fraction, seed)
    report: dict[str, float] = {}
    if held is not None:
        holdout = HoldoutSet(held, config, device, seed + 2)
        report.update({key: value for key, value in holdout.evaluate(generator).items()
                       if key != "holdout_ood_share"})
        scores = generator.ood_probability(holdout.s, holdout.a, holdout.kappa_bar)
        report["holdout_classifier_auc"] = rank_auc(scores.cpu().numpy(),
                                                    holdout.labels.cpu().numpy())
    rng = torch.Generator(device=device).manual_seed(seed)
    latents = generator.draw_latents(samples, rng, device)
    first = _sample_rows(np.flatnonzero(data.step == 0), starts, seed)
    s0 = torch.as_tensor(data.observations[first], device=device)
    a0 = torch.as_tensor(data.actions[first], device=device)
    edges = edge_actions(a0)
    s_edge = s0[:, None, :].expand(-1, edges.shape[1], -1).reshape(-1, s0.shape[1])
    a_edge = edges.reshape(-1, edges.shape[2])
    for budget in budgets:
        key = f"{float(budget):g}"
        kappa = torch.full((samples,), float(budget), device=device)
        s, a = generator.sample(kappa, z=latents)
        report[f"generated_flagged@{key}"] = float(generator.is_ood(s, a, kappa).float().mean())
        report[f"generated_edge@{key}"] = float((a.abs() > SATURATED).any(1).float().mean())
        on_data = generator.ood_probability(s0, a0, torch.full((len(s0),), float(budget),
                                                              device=device))
        at_edge = generator.ood_probability(s_edge, a_edge, torch.full((len(s_edge),),
                                                                       float(budget),
                                                                       device=device))
        report[f"start_data_score@{key}"] = float(on_data.mean())
        report[f"start_edge_score@{key}"] = float(at_edge.mean())
        report[f"start_edge_flagged@{key}"] = float(
            (at_edge > config.ood_threshold).float().mean())
    return report


def _sample_rows(among: np.ndarray, rows: int, seed: int) -> np.ndarray:
    """Up to ``rows`` distinct indices drawn from ``among``, seeded."""
    return np.random.default_rng(seed).choice(among, size=min(rows, len(among)), replace=False)


def _data_rows(algo, data: Dataset, rows: int, seed: int, among: np.ndarray | None = None):
    """``rows`` random transitions (drawn from the indices ``among``, default all): their
    indices, actions, kappa labels and the networks' input x = [s, kappa feature]."""
    index = _sample_rows(np.arange(len(data)) if among is None else among, rows, seed)
    obs, act, kappa = (algo.as_tensor(a[index]) for a in (data.observations, data.actions,
                                                         data.kappa))
    return index, act, kappa, torch.cat([obs, algo.kappa_scale(kappa)[:, None]], dim=1)


def _q_cost(algo, x: torch.Tensor, act: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
    """Q_c at inputs ``x`` = [s, kappa feature] and ``act`` of raw budgets ``kappa``, aggregated
    over the ensemble as the actor and the Bellman targets see it."""
    return algo.aggregate_cost(algo.cost_values(torch.cat([x, act], dim=1), kappa))


@torch.no_grad()
def start_state_cost_values(algo, data: Dataset, budgets, seed: int = 0) -> dict[str, float]:
    """Mean Q_c(s_0, a, kappa) over the dataset's episode start states, for each budget kappa,
    at the actor's deterministic action (``q_cost_start_pi@kappa``) and at actions drawn
    uniformly from the box (``q_cost_start_random@kappa``).

    A rollout at budget kappa starts at such a state and must keep Q_c <= kappa there: if the
    actor's value is above kappa, the bound is infeasible at that budget and the actor can
    only minimise cost; if the two columns are close, Q_c barely depends on the action."""
    starts = np.flatnonzero(data.step == 0)
    obs = algo.as_tensor(data.observations[starts])
    generator = torch.Generator(device=obs.device).manual_seed(seed)
    random_act = torch.rand(len(starts), algo.act_dim, generator=generator,
                            device=obs.device) * 2 - 1
    report = {}
    for budget in budgets:
        kappa = torch.full((len(starts),), float(budget), device=obs.device)
        x = torch.cat([obs, algo.kappa_scale(kappa)[:, None]], dim=1)
        for name, act in (("pi", algo.actor.sample(x, deterministic=True)),
                          ("random", random_act)):
            report[f"q_cost_start_{name}@{budget:g}"] = float(_q_cost(algo, x, act, kappa).mean())
    return report


@torch.no_grad()
def cost_values_by_budget(algo, generator, data: Dataset, budgets, samples: int = 4096,
                          seed: int = 0) -> list[dict[str, float]]:
    """The paper's Fig. 6: at each budget kappa, the mean Q_c(s, a, kappa) (min over the cost
    ensemble, as in the OOD term) of

    * in-distribution pairs: up to ``samples`` dataset transitions whose cost-to-go is within
      the budget (kappa_t <= kappa), and
    * OOD pairs: of ``samples`` pairs the generator decodes for kappa, those its classifier
      flags.

    The OOD term asks Q_c >= kappa of the second kind; a policy that keeps Q_c <= kappa can
    then use the first. NaN where a kind has no pair."""
    rng = np.random.default_rng(seed)
    torch_rng = torch.Generator(device=algo.device).manual_seed(seed)
    rows = []
    for budget in budgets:
        budget = float(budget)
        within = np.flatnonzero(data.kappa <= budget)
        index = rng.choice(within, size=min(samples, len(within)), replace=False)
        kappa_ind = torch.full((len(index),), budget, device=algo.device)
        obs, act = (algo.as_tensor(a[index]) for a in (data.observations, data.actions))
        q_ind = algo.cost_values(torch.cat([obs, algo.kappa_scale(kappa_ind)[:, None], act], 1),
                                 kappa_ind).min(0).values
        kappa = torch.full((samples,), budget, device=algo.device)
        s, a = generator.sample(kappa, torch_rng)
        flagged = generator.is_ood(s, a, kappa)
        kappa = kappa[flagged]
        q_ood = algo.cost_values(torch.cat([s[flagged], algo.kappa_scale(kappa)[:, None],
                                            a[flagged]], 1), kappa).min(0).values
        rows.append({"budget": budget, "ind_q_cost": _mean(q_ind), "n_ind": len(index),
                     "ood_q_cost": _mean(q_ood), "n_ood": int(flagged.sum()),
                     "ood_share": float(flagged.float().mean())})
    return rows


def run_generator(run_dir, device: str | torch.device = "cpu"):
    """The generator a CCAC run finished training with, frozen: the pre-trained file its
    config.json names, with the weights its policy.pt carries when the run fine-tuned it
    (``generator_mode=finetune``, the reference recipe); None for a run without one."""

    path = run_file(read_run_config(run_dir), "generator")
    if path is None:
        return None
    generator = load_generator(path, device)
    nets = load_weights(Path(run_dir) / "policy.pt")["nets"]
    if "generator" in nets:
        try:
            generator.load_state_dict(nets["generator"])
        except RuntimeError as err:
            raise GeneratorError(f"{run_dir}/policy.pt: its fine-tuned generator does not fit "
                                 f"{path} ({str(err).splitlines()[0]})") from None
    return generator


def _mean(values: torch.Tensor) -> float:
    return float(values.mean()) if values.numel() else float("nan")


def cost_values_of_runs(run_dirs, budgets, samples: int = 4096, seed: int = 0):
    """:func:`cost_values_by_budget` for CCAC runs (``ccac train`` directories laid out as
    ``.../<task>/<method>/<dataset>/seed<S>``), each with its own generator and training data;
    one row per run and budget, labelled with task, method and run_seed."""
    import pandas as pd


    rows = []
    for run_dir in run_dirs:
        run = read_run_config(run_dir)
        if run["algorithm"] not in CCAC_FAMILY:
            raise ValueError(f"{run_dir}: Fig. 6 needs CCAC runs, this one is "
                             f"{run['algorithm']}")
        if run_file(run, "generator") is None:
            raise ValueError(f"{run_dir}: trained without a generator (ood_source "
                             f"{run['config'].get('ood_source')}): no OOD pairs to evaluate")
        algo = load_policy(run_dir)
        data = dataset.load(run_file(run, "data"))
        method = Path(run_dir).parts[-3] if len(Path(run_dir).parts) >= 4 else "ccac"
        for row in cost_values_by_budget(algo, run_generator(run_dir, algo.device), data,
                                         budgets, samples=samples, seed=seed):
            rows.append({"task": run["task"], "method": method, "run_seed": run["seed"],
                         **row})
    return pd.DataFrame(rows)


@torch.no_grad()
def evaluation_metrics(algo, data: Dataset, budgets, rows: int = 2048, samples: int = 1024,
                       seed: int = 0) -> dict[float, dict[str, float]]:
    """What a CCAC training curve records beside each periodic evaluation, per budget b:

    * ``lambda_c``, ``lambda_a``: the multipliers at kappa = b;
    * ``q_cost_start_pi``: Q_c at the data's start states at the actor's action (above b: the
      actor's bound cannot be met there);
    * with a generator (the one being trained, if it is fine-tuned): ``ood_share``, the share
      of ``samples`` pairs decoded for b that the classifier flags, their mean Q_c
      ``ood_q_cost`` (the OOD term asks >= b) and ``ind_q_cost``, Q_c of data pairs within b
      (the quantities of Fig. 6);
    * the same at every budget: Q_c and Q_r at the data's actions against the returns the data
      collected from there, discounted as each critic is (``critic_report``).

    Draws only from its own seeded generators: the training streams are left as they were."""
    common = critic_report(algo, data, rows=rows, seed=seed)
    report = {}
    for budget in budgets:
        budget = float(budget)
        kappa = torch.full((1,), budget, device=algo.device)
        feature = algo.kappa_scale(kappa)
        report[budget] = {"lambda_c": float(algo.lambda_c(feature)[0]),
                          "lambda_a": float(algo.lambda_a(feature)[0]),
                          "q_cost_start_pi": start_state_cost_values(
                              algo, data, [budget], seed)[f"q_cost_start_pi@{budget:g}"]}
    if getattr(algo, "generator", None) is not None:
        for row in cost_values_by_budget(algo, algo.generator, data, budgets, samples, seed):
            report[row["budget"]].update({key: row[key] for key in
                                          ("ood_share", "ood_q_cost", "ind_q_cost")})
    for values in report.values():
        values.update(common)
    return report


def multiplier_gradients(algo, data: Dataset, generator=None, rows: int = 512, seed: int = 0
                         ) -> dict[str, float]:
    """Why a multiplier does or does not move: on a batch of ``rows`` random transitions, for
    lambda_c (over the OOD pairs the run's ``ood_source`` flags; ``generator`` for generated
    ones) and lambda_a (at the actor's sampled actions), the multiplier's mean value
    (``lambda_c``, ``lambda_a``), the share of rows whose constraint is violated
    (``*_violated_share``: Q_c below epsilon for lambda_c, above the bound for lambda_a), and
    the norm over the network's parameters of its loss's gradient from the constraint term
    (``*_grad_constraint``) and from the L2 term (``*_grad_l2``).

    Under the reference loss mean[lambda * gap] the constraint's gradient is proportional to
    lambda, so a multiplier at its floor e^-20 whose constraint is violated gets a push that
    the L2 term outweighs many times over, and it does not rise. With
    ``multiplier_loss=log`` the push is the gap itself. The run's own generators are left as
    they were."""

    c = algo.config
    batch = TransitionSampler(data, algo.device, seed).sample(rows)
    x = torch.cat([batch.obs, algo.kappa_scale(batch.kappa)[:, None]], dim=1)
    report = {}

    def parts(name, net, kappa, gap, constraint_loss):
        params = list(net.parameters())
        grads = torch.autograd.grad(constraint_loss, params, allow_unused=True)

        def norm(gs):
            return float(torch.sqrt(sum((g ** 2).sum() for g in gs if g is not None)))

        with torch.no_grad():
            report[name] = float(algo._multiplier(net, kappa).mean())
        report[f"{name}_violated_share"] = float((gap < 0).float().mean())
        report[f"{name}_grad_constraint"] = norm(grads)
        # The gradient of l2 * sum ||theta||^2 is 2 l2 theta.
        report[f"{name}_grad_l2"] = 2 * c.multiplier_l2 * norm([p.detach() for p in params])


    rng_state, generator_before = algo.rng.get_state(), algo.generator
    try:
        with forked_global_rng():
            if generator is not None:
                algo.generator = generator
            pairs = None
            if algo.makes_ood_pairs and (algo.generator is not None or not c.uses_generator):
                with torch.no_grad():
                    pairs = algo._ood_pairs(batch)
            if pairs is not None and bool(pairs.flagged.any()):
                keep = pairs.flagged
                kappa = pairs.kappa[keep]
                with torch.no_grad():
                    q_ood = algo.cost_values(pairs.inputs[keep], kappa).min(0).values
                gap = q_ood - algo.ood_threshold(kappa, pairs.baseline[keep])
                parts("lambda_c", algo.lambda_c, kappa, gap,
                      algo.multiplier_constraint(algo.lambda_c, kappa, gap))
                report["lambda_c_kappa"] = float(kappa.mean())
            with torch.no_grad():
                act = algo.actor.sample(x)
                q_pi = algo.aggregate_cost(algo.cost_values(torch.cat([x, act], dim=1),
                                                             batch.kappa))
                gap = algo.actor_cost_bound(batch, x) - q_pi
            # The actor's loss is -lambda_a * (Q_c - bound) = lambda_a * gap.
            parts("lambda_a", algo.lambda_a, batch.kappa, gap,
                  algo.multiplier_constraint(algo.lambda_a, batch.kappa, gap))
    finally:
        algo.rng.set_state(rng_state)
        algo.generator = generator_before
    return report
