"""The grid's expansion and pricing (ccac/grid.py) on small hand-written grids, without
starting Snakemake; tests/test_workflow.py checks that the workflow's jobs are these."""

import pytest

from ccac.grid import Grid, Run, fraction_label


def grid_config(**changes):
    config = {
        "tasks": ["BallRun", "HopperVelocity"],
        "seeds": [0, 1],
        "fractions": [1.0, 0.5],
        "filters": ["full", "partial"],
        "methods": {
            "ccac": {"algo": "ccac", "steps": 100, "overrides": {}},
            "bc_safe": {"algo": "bc_safe", "steps": 50, "filters": ["full"],
                        "fractions": [1], "tasks": ["BallRun"], "overrides": {}},
        },
        "data": {"collect": {"default_steps": 1000, "steps": {"HopperVelocity": 3000}}},
        "generator": {"steps": 10},
        "train": {"device": "auto", "eval_every": None},
        "rollout": {"budgets": [3, 5], "episodes": 20},
    }
    config.update(changes)
    return config


# Round numbers, so every price below is worked out by hand.
COSTS = {"update_ms": {"ccac": 100.0, "bc_safe": 2.0}, "act_ms": {"ccac": 1.0, "bc_safe": 1.0},
         "env_step_ms": {"BallRun": 0.5, "HopperVelocity": 0.25},
         "collect_step_ms": {"BallRun": 0.5, "HopperVelocity": 2.0},
         "generator_update_ms": 40.0, "update_ops": {"ccac": 500, "bc_safe": 20},
         "update_gflop": {"ccac": 0.1, "bc_safe": 0.001}, "generator_update_ops": 200,
         "generator_update_gflop": 0.05, "gpu_launch_us": 10.0, "gpu_tflops": 20.0}


def test_runs_cross_each_methods_own_tasks_filters_fractions_and_the_seeds():
    grid = Grid(grid_config())
    runs = grid.runs()
    # CCAC: 2 tasks x 2 filters x 2 fractions x 2 seeds; BC-safe: BallRun, full, 1.0, 2 seeds.
    assert len(runs) == 16 + 2
    assert runs[0] == Run("BallRun", "ccac", "full", "1.0", 0)
    assert [r for r in runs if r.method == "bc_safe"] == [
        Run("BallRun", "bc_safe", "full", "1.0", 0), Run("BallRun", "bc_safe", "full", "1.0", 1)]
    assert runs[0].wildcards() == {"task": "BallRun", "method": "ccac", "filter": "full",
                                   "fraction": "1.0", "seed": 0}
    # An entry's fractions are matched as numbers: its 1 is the grid's 1.0.
    assert grid.method_fractions("bc_safe") == ["1.0"]
    assert fraction_label(0.75) == "0.75" and fraction_label(1) == "1.0"


def test_a_restriction_to_what_the_grid_lacks_leaves_the_method_without_runs():
    config = grid_config()
    config["methods"]["bc_safe"]["tasks"] = ["CarRun"]
    assert [r for r in Grid(config).runs() if r.method == "bc_safe"] == []


@pytest.mark.parametrize("algo, overrides, expected", [
    ("ccac", {}, True),
    ("ccac", {"ood_source": "both"}, True),
    ("ccac", {"ood_source": "offline"}, False),
    ("ccac", {"ood_source": "none"}, False),
    # The variant's own OOD from the policy also needs the classifier, whatever the source.
    ("ccac_variant", {"ood_source": "offline", "policy_ood": True}, True),
    ("ccac_variant", {"ood_source": "offline"}, False),
    ("bc_safe", {}, False),
])
def test_generator_need_is_what_the_algorithms_settings_say(algo, overrides, expected):
    config = grid_config(methods={"m": {"algo": algo, "steps": 1, "overrides": overrides}})
    assert Grid(config).uses_generator("m") is expected


def test_bad_overrides_fail_naming_the_setting():
    config = grid_config(methods={"m": {"algo": "ccac", "steps": 1,
                                        "overrides": {"no_such_setting": 1}}})
    with pytest.raises(ValueError, match="no_such_setting"):
        Grid(config).settings("m")


def test_rollout_budgets_add_the_tasks_evaluation_budget_to_the_chosen_ones():
    grid = Grid(grid_config())
    assert grid.rollout_budgets("BallRun") == [3.0, 5.0]
    # A Velocity task sweeps its own budgets (Fig. 10's), evaluated at 10.
    assert grid.rollout_budgets("HopperVelocity") == [3.0, 6.0, 9.0, 10.0, 12.0, 15.0, 18.0]
    config = grid_config(rollout={"budgets": [3], "episodes": 20,
                                  "task_budgets": {"BallRun": [7, 9]}})
    assert Grid(config).rollout_budgets("BallRun") == [5.0, 7.0, 9.0]


def test_jobs_are_priced_from_the_costs_by_hand():
    grid = Grid(grid_config(), COSTS)
    # Training: 100 steps x 100 ms; no periodic evaluation.
    assert grid.train_ms("ccac", "BallRun") == 100 * 100.0
    # Two runs stacked on the CPU cost what they cost apart.
    assert grid.train_ms("ccac", "BallRun", runs=2) == 2 * 100 * 100.0
    # On a GPU: 500 launches x 10 us = 5 ms, above 0.1 GFLOP at 20 TFLOP/s.
    assert grid.train_ms("ccac", "BallRun", on_gpu=True) == pytest.approx(100 * 5.0)
    # A rollout: 2 budgets x T 100 x (1 act call per 10 episodes x 2 + 20 episodes x 0.5 ms).
    assert grid.rollout_job_ms("ccac", "BallRun") == pytest.approx(2 * 100 * (2 * 1.0 + 10.0))
    assert grid.generator_ms() == 10 * 40.0
    assert grid.collect_ms("BallRun") == 1000 * 0.5
    assert grid.collect_ms("HopperVelocity") == 3000 * 2.0


def test_periodic_evaluations_are_part_of_a_training_jobs_work():
    config = grid_config(train={"device": "cuda", "eval_every": 25, "eval_episodes": 10,
                                "eval_budgets": [3, 5, 7]})
    config["methods"]["bc_safe"]["eval_every"] = None  # its own: none
    grid = Grid(config, COSTS)
    assert grid.on_gpu
    evaluation = 3 * 100 * (1 * 1.0 + 10 * 0.5)  # 3 budgets, T 100, 10 episodes
    assert grid.train_ms("ccac", "BallRun") == pytest.approx(100 * 5.0 + 4 * evaluation)
    assert grid.eval_every("bc_safe") is None
    assert grid.train_ms("bc_safe", "BallRun", on_gpu=False) == 50 * 2.0


def test_an_entry_that_resizes_its_algorithm_is_told_apart():
    config = grid_config(methods={
        "small": {"algo": "cdt", "steps": 1, "overrides": {"embed_dim": 64}},
        "slower": {"algo": "cdt", "steps": 1, "overrides": {"lr": 0.001}}})
    grid = Grid(config)
    assert grid.resized("small") and grid.settings("small").embed_dim == 64
    assert not grid.resized("slower")
