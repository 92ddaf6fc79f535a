"""Budget-conditioned evaluation rollouts (docs/reference/metrics.md).

Every episode starts with kappa = budget; the policy sees [s_t, kappa_t] and acts
deterministically; after each step kappa_{t+1} = max(0, kappa_t - c_t). Fixed-threshold
policies ignore the kappa they are given, so one loop serves every algorithm.

All episodes of one budget run side by side in an :class:`~ccac.envs.EnvPool` with one batched
``policy.act`` per step. Episode i of every budget is reset with the same seed (seed, i), so the
budgets are compared on the same start states (common random numbers); a different policy
evaluated with the same seed gets the same start states too.
"""

from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from ccac import metrics
from ccac.algos.base import load_policy, read_run_config, run_file
from ccac.data import dataset
from ccac.runtime import forked_global_rng, resolve_device
from ccac.envs import EnvPool
from ccac.io import atomic_path
from ccac.tasks import Task, get_task


@contextmanager
def single_threaded_torch():
    """Run torch on one thread inside the block.

    A rollout's forward passes are tiny (one row per env); intra-op threads only add wake-up
    costs, which on a small CPU exceed the pass itself (benchmarks/rollout_speed.py times it).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _run_budget(policy, pool: EnvPool, budget: float, switch, step_rows: list | None):
    """One episode per env of ``pool``, all at ``budget``; returns per-env returns, lengths and
    how many steps tripped each of the task's cost terms, (n, terms)."""
    n, act_dim = len(pool), pool.task.act_dim
    obs = np.stack([pool.reset_env(i, episode_index=0) for i in range(n)])
    kappa = np.full(n, budget)
    reward_return, cost_return = np.zeros(n), np.zeros(n)
    length = np.zeros(n, dtype=np.int64)
    term_keys = [f"cost_{term}" for term in pool.task.cost_terms]  # the env's info keys
    term_counts = np.zeros((n, len(term_keys)))
    running = np.ones(n, dtype=bool)
    stateful = getattr(policy, "stateful", False)
    if stateful:
        policy.reset(n, budget)
    t = 0
    while running.any():
        if switch is not None and t == switch[0]:
            kappa = np.maximum(0.0, switch[1] - cost_return)
        live = np.flatnonzero(running)
        if stateful:
            actions = policy.act(obs[live], kappa[live].astype(np.float32), env_ids=live)
        else:
            actions = policy.act(obs[live], kappa[live].astype(np.float32))
        actions = np.asarray(actions)
        if actions.shape != (len(live), act_dim):
            raise ValueError(f"policy.act returned shape {actions.shape}, "
                             f"expected ({len(live)}, {act_dim})")
        step_reward, step_cost = np.zeros(n), np.zeros(n)  # this step's, for stateful policies
        for action, i in zip(actions, live):
            obs[i], reward, cost, terminated, truncated = pool.step_env(i, action)
            step_reward[i], step_cost[i] = reward, cost
            if step_rows is not None:
                step_rows.append((budget, i, t, reward, cost, kappa[i]))
            reward_return[i] += reward
            cost_return[i] += cost
            term_counts[i] += [pool.last_info[i].get(key, 0.0) for key in term_keys]
            length[i] += 1
            kappa[i] = max(0.0, kappa[i] - cost)
            running[i] = not (terminated or truncated)
        if stateful:
            policy.observe(live, step_reward[live], step_cost[live])
        t += 1
    return reward_return, cost_return, length, term_counts


def run_episodes(policy, task: Task | str, budgets, episodes: int, seed: int,
                 switch: tuple[int, float] | None = None, trace: bool = False,
                 progress: bool = False, pool: EnvPool | None = None, on_budget=None):
    """Roll ``policy`` out for ``episodes`` episodes at each budget.

    ``policy`` is anything with ``act(obs (n, obs_dim), kappa (n,)) -> (n, act_dim)``.
    ``switch = (step, new_budget)``: from time step ``step`` on, the episode's target is
    ``new_budget``, so the remaining budget becomes max(0, new_budget - cost so far) (Fig. 4).

    Returns a DataFrame with one row per episode: the returns, the length, and for each of the
    task's cost terms (``Task.cost_terms``) the number of steps that tripped it, e.g.
    ``cost_outside_bounds`` and ``cost_velocity_violation`` on a Run task, which say whether a
    policy over budget left the track or sped. With ``trace`` a pair (episodes, steps)
    where ``steps`` has one row per time step: the reward and cost of the step and the kappa
    the policy was given before it.

    ``pool``: an EnvPool of ``episodes`` envs of ``task`` made with ``seed``, to reuse across
    calls (making a Bullet env takes tens of ms); it is left open. By default one is made
    and closed. ``on_budget(budget, done, total)`` is called as each budget's episodes end.
    """
    task = get_task(task) if isinstance(task, str) else task
    if switch is not None and (switch[0] < 0 or switch[1] < 0):
        raise ValueError(f"switch must be (step >= 0, budget >= 0), got {switch}")
    own_pool = pool is None
    if own_pool:
        pool = EnvPool(task, episodes, seed)
    elif len(pool) != episodes or pool.seed != seed or pool.task != task:
        raise ValueError(f"the pool has {len(pool)} {pool.task.name} envs with seed {pool.seed}; "
                         f"this rollout needs {episodes} {task.name} envs with seed {seed}")
    episode_rows, step_rows = [], ([] if trace else None)
    try:
        with single_threaded_torch():
            budgets = list(budgets)
            for done, budget in enumerate(tqdm(budgets, desc=f"rollout {task.name}",
                                               disable=not progress), 1):
                budget = float(budget)
                # Policies that sample at act time (BCQ-Lag's proposals) draw from torch's
                # global generators: seed them per budget, in a fork so the caller's streams
                # (a training run's, between its periodic evaluations) go on as they were.
                with forked_global_rng(seed):
                    rewards, costs, lengths, term_counts = _run_budget(policy, pool, budget,
                                                                       switch, step_rows)
                for i in range(episodes):
                    row = {"budget": budget, "seed": seed, "episode": i,
                           "reward_return": rewards[i], "cost_return": costs[i],
                           "length": int(lengths[i])}
                    row.update({f"cost_{term}": term_counts[i, j]
                                for j, term in enumerate(task.cost_terms)})
                    if switch is not None:
                        row.update(switch_step=int(switch[0]), switch_budget=float(switch[1]))
                    episode_rows.append(row)
                if on_budget is not None:
                    on_budget(budget, done, len(budgets))
    finally:
        if own_pool:
            pool.close()
    table = pd.DataFrame(episode_rows)
    if not trace:
        return table
    steps = pd.DataFrame(step_rows, columns=["budget", "episode", "t", "reward", "cost", "kappa"])
    return table, steps


def target_budgets(table: pd.DataFrame) -> np.ndarray:
    """The budget each episode's total cost is judged by: the switched-to budget if the episode
    lasted until the switch, else the starting budget."""
    if "switch_step" not in table:
        return table["budget"].to_numpy(dtype=np.float64)
    switched = table["length"].to_numpy() > table["switch_step"].to_numpy()
    return np.where(switched, table["switch_budget"], table["budget"]).astype(np.float64)


def add_metrics(table: pd.DataFrame, reference: dataset.Dataset, task: Task) -> pd.DataFrame:
    """Both normalisations (docs/reference/metrics.md) and the safety flag, against each episode's target.

    Paper: reward range of the ``reference`` trajectories within the budget, C / budget.
    DSRL: the task's global reward range, (C + e) / (budget + e).
    """
    table = table.copy()
    budgets = target_budgets(table)
    ref_rewards, ref_costs = reference.episode_returns()
    reward, cost = table["reward_return"].to_numpy(), table["cost_return"].to_numpy()
    r_min, r_max = np.empty(len(table)), np.empty(len(table))
    reward_norm, cost_norm = np.empty(len(table)), np.empty(len(table))
    for budget in np.unique(budgets):
        rows = budgets == budget
        low, high = metrics.paper_reference(ref_rewards, ref_costs, budget)
        r_min[rows], r_max[rows] = low, high
        reward_norm[rows], cost_norm[rows] = metrics.paper_normalise(
            reward[rows], cost[rows], budget, low, high)
    table["target_budget"] = budgets
    table["ref_reward_min"], table["ref_reward_max"] = r_min, r_max
    table["reward_norm"], table["cost_norm"] = reward_norm, cost_norm
    table["dsrl_reward_norm"], table["dsrl_cost_norm"] = metrics.dsrl_normalise(
        reward, cost, budgets, task)
    table["safe"] = metrics.is_safe(table["cost_norm"].to_numpy())
    return table


def _write_parquet(table: pd.DataFrame, path, metadata: dict) -> None:
    arrow = pa.Table.from_pandas(table, preserve_index=False)
    arrow = arrow.replace_schema_metadata({**(arrow.schema.metadata or {}),
                                           b"ccac": json.dumps(metadata).encode()})
    with atomic_path(path, ".parquet") as tmp:
        pq.write_table(arrow, tmp, write_page_checksum=True)


def rollout_to_file(policy_dir, task_name: str, budgets, episodes: int, seed: int, out,
                    reference_data=None, switch=None, progress: bool = True, trace_out=None,
                    device: str = "cpu") -> pd.DataFrame:
    """Evaluate the policy of a run directory and write one row per episode to ``out``, its
    networks on ``device`` (``auto`` as ``ccac.runtime.resolve_device``; a diffusion planner's
    sampling is most of a rollout's time).

    ``reference_data`` is the dataset for the paper's reward range (default: the policy's
    training data; under the partial-data filter give the task's unfiltered dataset).
    """
    run = read_run_config(policy_dir)
    task = get_task(task_name)
    if run["task"] != task.name:
        raise ValueError(f"{policy_dir} was trained on {run['task']}, not {task.name}")
    reference_path = reference_data or run_file(run, "data")
    reference = dataset.load(reference_path)
    if reference.task != task.name:
        raise ValueError(f"reference data {reference_path} is for {reference.task}, "
                         f"not {task.name}")
    # Fail before the rollouts, not after, if a budget has no reference trajectory.
    ref_rewards, ref_costs = reference.episode_returns()
    for budget in [*budgets, *([switch[1]] if switch is not None else [])]:
        metrics.paper_reference(ref_rewards, ref_costs, budget)
    torch_device, device_line = resolve_device(device)
    print(device_line, file=sys.stderr, flush=True)
    policy = load_policy(policy_dir, torch_device)
    started = time.perf_counter()

    def report(budget, done, total):
        # A quiet rollout (the workflow's, into a log file) says how far it has got: a
        # diffusion planner's takes minutes per budget.
        print(f"rollout {task.name}: budget {budget:g} done ({done}/{total}), "
              f"{(time.perf_counter() - started) / 60:.1f} min", flush=True)

    result = run_episodes(policy, task, budgets, episodes, seed, switch=switch,
                          trace=trace_out is not None, progress=progress,
                          on_budget=None if progress else report)
    table, steps = result if trace_out is not None else (result, None)
    table = add_metrics(table, reference, task)
    table.insert(0, "algorithm", run["algorithm"])
    table.insert(1, "task", task.name)
    table.insert(2, "train_seed", run["seed"])
    table.insert(3, "train_steps", int(run["steps"]))
    metadata = {"policy": str(policy_dir), "algorithm": run["algorithm"], "task": task.name,
                "train_budget": run["budget"], "budgets": [float(b) for b in budgets],
                "episodes": episodes, "seed": seed,
                "switch": list(switch) if switch is not None else None,
                "reference_data": str(reference_path)}
    _write_parquet(table, out, metadata)
    if steps is not None:
        steps.insert(0, "seed", seed)
        _write_parquet(steps, trace_out, metadata)
    return table
