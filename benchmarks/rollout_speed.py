"""Environment steps per second of evaluation rollouts, with and without a policy, per task.

    (a) one env, random actions, plain gymnasium loop: the raw simulator rate
    (b) ccac.rollout.run_episodes with random actions: the batched loop's own bookkeeping
    (c) ccac.rollout.run_episodes with an untrained policy: BC-safe's (obs -> 256 -> 256 ->
        act) unless --algo names another, on --device (a diffusion planner, FISOR or TREBI,
        acts on the GPU; every other policy is small enough for the CPU)
    (d) as (c), the policy's own actions replayed without the network

(b), (c) and (d) share one EnvPool, whose creation (tens of ms per Bullet env) is timed on its
own. The policy's cost is (c) against (d): the same actions, so the same simulation. Against
(b) it would include the simulator's own change of pace, which is large on MuJoCo: a
HalfCheetah flailing under random actions steps faster than one under a policy's smooth ones.
An episode runs to its end (the horizon, or a fall of the Hopper), so the Velocity tasks'
episodes, 1000 steps where the robot does not fall, dominate the time.

The goal is that the policy costs under 20% of the loop's time, i.e. (d) / (c) - 1 < 0.2.
Usage: python benchmarks/rollout_speed.py [--tasks BallRun,HopperVelocity,HalfCheetahVelocity]
       [--episodes 20] [--budgets 3] [--repeats 3]  (~1 min)
       [--algo fisor --device cuda --data results/data/BallRun/full.parquet]  (a planner needs
       the task's dataset for its normalisers and value targets)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ccac.algos.base import get_algorithm
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.envs import EnvPool, make_env, seed_global_generators
from ccac.rollout import run_episodes
from ccac.tasks import get_task


class Replay:
    """The actions a policy took, in the order it took them, without computing them."""

    def __init__(self, actions: list[np.ndarray]):
        self.actions, self.calls = actions, 0

    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        action = self.actions[self.calls % len(self.actions)]
        self.calls += 1
        return action


class Recorder:
    """The policy, keeping each action it returns; a stateful one (a planner, CDT) keeps its
    per-env state through the calls the rollout makes."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []
        self.stateful = getattr(policy, "stateful", False)

    def reset(self, n: int, budget: float) -> None:
        self.policy.reset(n, budget)

    def observe(self, *args) -> None:
        self.policy.observe(*args)

    def act(self, obs: np.ndarray, kappa: np.ndarray, **kwargs) -> np.ndarray:
        action = self.policy.act(obs, kappa, **kwargs)
        self.actions.append(action)
        return action


class RandomPolicy:
    def __init__(self, act_dim: int, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.act_dim = act_dim

    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=(len(obs), self.act_dim)).astype(np.float32)


def plain_loop(task, steps: int) -> float:
    env = make_env(task)
    seed_global_generators(0)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def batched(policy, pool: EnvPool, budgets: int) -> float:
    start = time.perf_counter()
    table = run_episodes(policy, pool.task, budgets=[5.0] * budgets, episodes=len(pool),
                         seed=pool.seed, pool=pool)
    return table["length"].sum() / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="BallRun,HopperVelocity,HalfCheetahVelocity")
    parser.add_argument("--episodes", type=int, default=20, help="envs side by side")
    parser.add_argument("--budgets", type=int, default=3, help="budgets (passes) per rollout")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many (b)/(c) runs")
    parser.add_argument("--algo", default="bc_safe", help="the policy of (c), untrained")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of that algorithm (e.g. smaller networks)")
    parser.add_argument("--device", default="cpu", help="where the policy acts: cpu or cuda[:N]")
    parser.add_argument("--data", default=None,
                        help="the task's dataset, for an algorithm that prepares from it")
    args = parser.parse_args()
    if args.data is not None and len(args.tasks.split(",")) != 1:
        parser.error("--data is one task's dataset: name that task alone in --tasks")
    for name in args.tasks.split(","):
        benchmark(get_task(name), args)


def build_policy(task, args):
    """The untrained policy of (c) on ``args.device``, prepared from ``args.data`` if given."""
    cls = get_algorithm(args.algo)
    torch.manual_seed(0)
    policy = cls(apply_overrides(cls.Config(), args.set), task.obs_dim, task.act_dim,
                 budget=task.eval_budget, device=torch.device(args.device))
    if args.data is not None:
        policy.prepare_data(dataset.load(args.data))
    return policy


def benchmark(task, args) -> None:
    policy = build_policy(task, args)
    steps = args.episodes * args.budgets * task.horizon

    raw = plain_loop(task, steps)
    start = time.perf_counter()
    pool = EnvPool(task, args.episodes, seed=0)
    creation = time.perf_counter() - start
    recorder = Recorder(policy)  # its pass warms the policy up too
    batched(recorder, pool, args.budgets)
    # Interleaved repeats, best of each: on a shared machine the noise is one-sided (slower).
    random_rates, policy_rates, replay_rates = [], [], []
    for _ in range(args.repeats):
        random_rates.append(batched(RandomPolicy(task.act_dim), pool, args.budgets))
        policy_rates.append(batched(policy, pool, args.budgets))
        replay_rates.append(batched(Replay(recorder.actions), pool, args.budgets))
    pool.close()
    pool_random, pool_policy, pool_replay = max(random_rates), max(policy_rates), max(replay_rates)

    print(f"{task.name}, {args.episodes} episodes x {args.budgets} budgets (up to {steps} env "
          f"steps), "
          f"torch threads {torch.get_num_threads()} (rollouts run torch on 1)")
    print(f"    EnvPool creation                   : {creation:8.2f} s "
          f"({1000 * creation / args.episodes:.0f} ms per env, not in the rates below)")
    print(f"(a) plain one-env loop, random actions : {raw:8.0f} steps/s")
    print(f"(b) batched rollout, random actions    : {pool_random:8.0f} steps/s")
    print(f"(c) batched rollout, the policy        : {pool_policy:8.0f} steps/s "
          f"({args.algo} on {args.device})")
    print(f"(d) batched rollout, (c)'s actions     : {pool_replay:8.0f} steps/s")
    overhead = pool_replay / pool_policy - 1
    print(f"policy cost: (c)/(d) = {pool_policy / pool_replay:.3f}, extra time per step "
          f"{100 * overhead:.1f}% of the same loop without the network (goal < 20%): "
          f"{'OK' if overhead < 0.2 else 'ABOVE GOAL'}")
    print(f"batched loop vs raw simulator: (b)/(a) = {pool_random / raw:.3f}\n")


if __name__ == "__main__":
    main()
