"""The cost model behind the workflow's time limits and grid_cost.py's hours, by hand."""

from __future__ import annotations

import pytest

from ccac import costs

COSTS = {"margin": 3.0, "start_minutes": 10, "gpu_launch_us": 10, "gpu_tflops": 20,
         "update_ms": {"bc_safe": 6.0}, "update_ops": {"bc_safe": 80},
         "update_gflop": {"bc_safe": 0.2}, "act_ms": {"bc_safe": 0.2},
         "env_step_ms": {"BallRun": 0.05}, "generator_update_ms": 100.0,
         "generator_update_ops": 200, "generator_update_gflop": 50.0}


def test_a_time_limit_is_margin_times_work_plus_start_up_per_attempt_capped():
    # 60000 ms of work x 3 = 3 minutes, plus 10: 13; the second attempt 26.
    assert costs.job_minutes(COSTS, 60_000) == 13
    assert costs.job_minutes(COSTS, 60_000, attempt=2) == 26
    assert costs.job_minutes(COSTS, 60_000, attempt=2, max_minutes=20) == 20
    assert costs.job_minutes(COSTS, 1) == 11  # minutes round up


def test_a_job_longer_than_the_limit_needs_a_chain_of_attempts():
    # 20 minutes of work: 70 minutes asked for; under a 30-minute limit, three attempts.
    assert costs.attempts_needed(COSTS, 20 * 60_000, 30) == 3
    assert costs.attempts_needed(COSTS, 20 * 60_000, 70) == 1
    assert costs.attempts_needed(COSTS, 20 * 60_000, None) == 1


def test_gpu_updates_are_launch_or_flop_bound_whichever_is_longer():
    # bc_safe: 80 ops x 10 us = 0.8 ms against 0.2 GFLOP at 20 TFLOP/s = 0.01 ms.
    assert costs.update_ms(COSTS, {"algo": "bc_safe"}, on_gpu=True) == pytest.approx(0.8)
    assert costs.update_ms(COSTS, {"algo": "bc_safe"}) == 6.0
    # An entry with its own measured costs is priced at them.
    own = {"algo": "bc_safe", "costs": {"update_ms": 2.0, "update_ops": 10}}
    assert costs.update_ms(COSTS, own) == 2.0
    assert costs.update_ms(COSTS, own, on_gpu=True) == pytest.approx(0.1)
    # The generator: 200 ops x 10 us = 2 ms against 50 GFLOP / 20 TFLOP/s = 2.5 ms.
    assert costs.generator_update_ms(COSTS, on_gpu=True) == pytest.approx(2.5)


def test_a_rollout_steps_every_budgets_episodes_through_the_horizon():
    # BallRun's horizon, 2 budgets, 20 episodes: per step 2 act calls of 10 states (0.4 ms)
    # and 20 environment steps (1 ms).
    from ccac.tasks import get_task

    horizon = get_task("BallRun").horizon
    assert costs.rollout_ms(COSTS, {"algo": "bc_safe"}, "BallRun", budgets=2,
                            episodes=20) == pytest.approx(2 * horizon * 1.4)


def test_stacked_runs_on_a_gpu_share_their_launches_and_add_their_flops():
    # 16 bc_safe runs stacked: 80 launches (0.8 ms) against 16 x 0.2 GFLOP (0.16 ms): still
    # launch-bound, so the 16 runs cost what one does; on the CPU 16 times one.
    entry = {"algo": "bc_safe"}
    assert costs.update_ms(COSTS, entry, on_gpu=True, runs=16) == pytest.approx(0.8)
    assert costs.update_ms(COSTS, entry, runs=16) == 16 * 6.0
    # 100 runs: 20 GFLOP at 20 TFLOP/s, 1 ms: FLOP-bound.
    assert costs.update_ms(COSTS, entry, on_gpu=True, runs=100) == pytest.approx(1.0)
    assert costs.generator_update_ms(COSTS, on_gpu=True, runs=2) == pytest.approx(5.0)
