"""Does FISOR's own learner run here? Build its agent at its BallRun-style sizes, update it on
random batches, act.

    .peer/fisor/bin/python benchmarks/peer/fisor_smoke.py FISOR_CHECKOUT

Prints the first update's time (JAX compiles it), the time of 20 more, and an action's shape.
The settings are FISOR's ``FISOR.create`` defaults with its config's ``extract_method="minqc"``
and ``cost_limit``/``env_max_steps`` of BallRun at budget 5.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    sys.path[:0] = [str(HERE / "shim_fisor"), argv[0]]
    import flax

    flax.config.update("flax_return_frozendict", True)  # what flax 0.5 returned
    import gymnasium as gym
    from flax.core import frozen_dict
    from jaxrl5.agents import FISOR

    obs_dim, act_dim, batch_size = 8, 2, 256
    agent = FISOR.create(0, gym.spaces.Box(-1, 1, (obs_dim,), np.float32),
                         gym.spaces.Box(-1, 1, (act_dim,), np.float32), cost_limit=5.0,
                         env_max_steps=100, extract_method="minqc")
    rng = np.random.default_rng(0)

    def array(*shape):
        return rng.normal(size=shape).astype(np.float32)

    batch = frozen_dict.freeze({
        "observations": array(batch_size, obs_dim), "next_observations": array(batch_size, obs_dim),
        "actions": np.tanh(array(batch_size, act_dim)), "rewards": array(batch_size),
        "costs": (rng.random(batch_size) < 0.1).astype(np.float32),
        "masks": np.ones(batch_size, np.float32), "dones": np.zeros(batch_size, np.float32)})
    started = time.perf_counter()
    agent, info = agent.update(batch)
    print(f"first update {time.perf_counter() - started:.1f} s (compiling); "
          f"logged {', '.join(sorted(info))}")
    started = time.perf_counter()
    for _ in range(20):
        agent, info = agent.update(batch)
    print(f"20 updates {time.perf_counter() - started:.2f} s")
    action, agent = agent.eval_actions(array(obs_dim))
    print(f"action shape {np.asarray(action).shape}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
