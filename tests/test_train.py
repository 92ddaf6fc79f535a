"""The training stage: config overrides, the sampler, BC-safe, the loop's outputs and resume."""

from __future__ import annotations

import csv
import re
import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import torch

from ccac import cli
from ccac.algos.base import get_algorithm, load_policy
from ccac.algos.bc_safe import BCSafe, BCSafeConfig, NoSafeTrajectoryError
from ccac.config import apply_overrides
from ccac.data import dataset
from ccac.data.sampling import Batch, TransitionSampler
from ccac.train import train

OBS_DIM, ACT_DIM = 7, 2  # BallRun


def learnable(data: dataset.Dataset, seed: int = 0) -> dataset.Dataset:
    """The same episodes with actions a deterministic function of the observation."""
    weights = np.random.default_rng(seed).normal(size=(OBS_DIM, ACT_DIM))
    return replace(data, actions=np.tanh(data.observations @ weights).astype(np.float32))


@pytest.fixture
def data_file(tmp_path, make_dataset):
    """Six 20-step episodes, cost returns 0, 2, 4, 6, 8, 10; actions learnable from obs."""
    costs = [[1.0] * (2 * k) + [0.0] * (20 - 2 * k) for k in range(6)]
    path = tmp_path / "data.parquet"
    dataset.save(learnable(make_dataset(costs)), path)
    return path


def small_bc(**changes) -> BCSafeConfig:
    return replace(BCSafeConfig(batch_size=64, hidden_dim=32), **changes)


# ---------------------------------------------------------------------------------------------
# config overrides


def test_overrides_are_typed():
    config = apply_overrides(BCSafeConfig(), ["lr=3e-4", "batch_size=64"])
    assert config.lr == pytest.approx(3e-4) and isinstance(config.lr, float)
    assert config.batch_size == 64 and isinstance(config.batch_size, int)
    assert BCSafeConfig().lr == pytest.approx(1e-3)  # defaults untouched (frozen copy)


@pytest.mark.parametrize("override, message", [
    ("learning_rate=1e-3", "unknown setting 'learning_rate'"),
    ("batch_size=many", "cannot read 'many'"),
    ("batch_size=0", "batch_size must be positive"),
    ("lr", "not KEY=VALUE"),
])
def test_bad_overrides_are_rejected(override, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(BCSafeConfig(), [override])


def test_train_rejects_unknown_override_before_writing(tmp_path, data_file):
    with pytest.raises(ValueError, match="unknown setting"):
        train("bc_safe", data_file, tmp_path / "run", steps=5, overrides=["nope=1"],
              progress=False)
    assert not (tmp_path / "run").exists()


def test_unknown_algorithm():
    with pytest.raises(ValueError, match="unknown algorithm 'nope'.*bc_safe"):
        get_algorithm("nope")


# ---------------------------------------------------------------------------------------------
# sampler


def test_sampler_shapes_dtypes_and_row_coherence(make_dataset):
    data = make_dataset([[0, 1, 0], [1, 1]], terminated=[True, False])
    batch = TransitionSampler(data, "cpu", seed=0).sample(32)
    assert isinstance(batch, Batch) and len(batch) == 32
    for name in ("obs", "next_obs"):
        assert getattr(batch, name).shape == (32, OBS_DIM)
    assert batch.act.shape == batch.next_act.shape == (32, ACT_DIM)
    for name in ("reward", "cost", "done", "kappa", "next_kappa", "first"):
        assert getattr(batch, name).shape == (32,)
    for value in vars(batch).values():
        assert value.dtype == torch.float32
    # Every field of a batch row comes from the same dataset row.
    for i in range(32):
        row = int(np.flatnonzero((data.observations == batch.obs[i].numpy()).all(1))[0])
        assert np.array_equal(batch.act[i].numpy(), data.actions[row])
        assert np.array_equal(batch.next_obs[i].numpy(), data.next_observations[row])
        assert batch.kappa[i] == data.kappa[row] and batch.next_kappa[i] == data.next_kappa[row]
        assert batch.cost[i] == data.costs[row] and batch.reward[i] == data.rewards[row]
        assert batch.done[i] == float(data.dones[row])
        # first: the row opens its episode (row 0, or the one after an episode's end)
        assert batch.first[i] == float(row == 0 or data.episode[row - 1] != data.episode[row])
        # the next row's action inside an episode, the row's own where it ended
        following = row if data.dones[row] else row + 1
        assert data.dones[row] or data.episode[row + 1] == data.episode[row]
        assert np.array_equal(batch.next_act[i].numpy(), data.actions[following])


def test_sampler_is_deterministic_per_seed(make_dataset):
    data = make_dataset([[0.0] * 50, [1.0] * 50])
    first = TransitionSampler(data, "cpu", seed=3)
    second = TransitionSampler(data, "cpu", seed=3)
    other = TransitionSampler(data, "cpu", seed=4)
    for _ in range(3):
        a, b, c = first.sample(16), second.sample(16), other.sample(16)
        assert torch.equal(a.obs, b.obs)
    assert not torch.equal(a.obs, c.obs)


def test_sampler_state_replays_batches(make_dataset):
    sampler = TransitionSampler(make_dataset([[0.0] * 50]), "cpu", seed=0)
    state = sampler.get_state()
    first = sampler.sample(8)
    sampler.set_state(state)
    assert torch.equal(first.obs, sampler.sample(8).obs)


# ---------------------------------------------------------------------------------------------
# BC-safe


def test_bc_safe_keeps_only_trajectories_within_budget(make_dataset):
    # cost returns 0, 3, 1, 6 -> at budget 2 episodes 0 and 2 remain (1 is above, as is 3)
    data = make_dataset([[0, 0], [1, 1, 1], [0, 1], [5, 1]])
    kept = BCSafe(small_bc(), OBS_DIM, ACT_DIM, budget=2.0).prepare_data(data)
    assert kept.n_episodes == 2 and len(kept) == 4
    assert np.array_equal(kept.observations, data.observations[[0, 1, 5, 6]])
    assert np.array_equal(kept.episode_returns()[1], [0.0, 1.0])
    # A trajectory exactly at the budget qualifies.
    assert BCSafe(small_bc(), OBS_DIM, ACT_DIM, budget=3.0).prepare_data(data).n_episodes == 3


def test_bc_safe_without_safe_trajectory_names_data_and_budget(make_dataset):
    data = make_dataset([[1, 1], [1, 0]])
    message = r"my\.parquet.*budget 0\.5.*lowest cost return: 1"
    with pytest.raises(NoSafeTrajectoryError, match=message):
        BCSafe(small_bc(), OBS_DIM, ACT_DIM, budget=0.5).prepare_data(data, source="my.parquet")


def test_bc_safe_loss_goes_down(make_dataset):
    torch.manual_seed(0)
    data = learnable(make_dataset([[0.0] * 50] * 4))
    algo = BCSafe(small_bc(lr=3e-3), OBS_DIM, ACT_DIM, budget=5.0)
    sampler = TransitionSampler(algo.prepare_data(data), "cpu", seed=0)
    losses = [float(algo.update(sampler.sample(64))["loss"]) for _ in range(300)]
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])


def test_bc_safe_act_is_batched_deterministic_and_ignores_kappa():
    algo = BCSafe(small_bc(), OBS_DIM, ACT_DIM, budget=5.0)
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    actions = algo.act(obs, np.zeros(5, np.float32))
    assert actions.shape == (5, ACT_DIM) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1)
    assert np.array_equal(actions, algo.act(obs, np.full(5, 50.0, np.float32)))
    # One row alone gives the same action up to float rounding (other matmul kernels).
    np.testing.assert_allclose(actions[2:3], algo.act(obs[2:3], np.zeros(1, np.float32)),
                               atol=1e-6)


# ---------------------------------------------------------------------------------------------
# the training loop


def test_saved_policy_reproduces_actions(tmp_path, data_file):
    algo = train("bc_safe", data_file, tmp_path / "run", steps=30, seed=1,
                 overrides=["batch_size=32", "hidden_dim=32"], device="cpu", progress=False)
    loaded = load_policy(tmp_path / "run")
    assert isinstance(loaded, BCSafe) and loaded.budget == 5.0
    obs = np.random.default_rng(0).normal(size=(10, OBS_DIM)).astype(np.float32)
    kappa = np.zeros(10, np.float32)
    assert np.array_equal(algo.act(obs, kappa), loaded.act(obs, kappa))


def test_cli_train_writes_run_directory(tmp_path, data_file):
    out = tmp_path / "run"
    assert cli.main(["train", "--algo", "bc_safe", "--data", str(data_file), "--out", str(out),
                     "--steps", "25", "--seed", "2", "--budget", "4", "--set", "batch_size=32",
                     "--log-every", "10", "--quiet"]) == 0
    assert {p.name for p in out.iterdir()} == {"policy.pt", "config.json", "train_log.csv",
                                               "train.log"}
    config = json.loads((out / "config.json").read_text())
    assert config["algorithm"] == "bc_safe" and config["task"] == "BallRun"
    assert config["budget"] == 4.0 and config["seed"] == 2 and config["steps"] == 25
    assert config["config"]["batch_size"] == 32 and config["device"] == "cpu"
    assert config["data"] == str(data_file)
    # cost returns 0, 2, 4 are within budget 4
    assert config["dataset"]["train_episodes"] == 3 and config["dataset"]["episodes"] == 6
    with open(out / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [10, 20, 25]  # every interval, plus the last step
    assert all(float(r["loss"]) > 0 for r in rows)
    assert "step 25/25" in (out / "train.log").read_text()


@pytest.mark.parametrize("keep", [False, True])
def test_a_finished_cli_run_deletes_its_checkpoint_unless_kept(tmp_path, data_file, keep):
    from ccac.algos.ccac.pretrain import checkpoint_path

    out = tmp_path / "run"
    flags = ["--keep-checkpoint"] if keep else []
    assert cli.main(["train", "--algo", "bc_safe", "--data", str(data_file), "--out", str(out),
                     "--steps", "6", "--set", "batch_size=32", "--log-every", "3",
                     "--checkpoint-every", "3", "--quiet", *flags]) == 0
    assert (out / "checkpoint.pt").exists() == keep
    assert {"policy.pt", "config.json", "train_log.csv", "train.log"} <= {
        p.name for p in out.iterdir()}
    generator = tmp_path / "G.pt"
    assert cli.main(["train-generator", "--data", str(data_file), "--out", str(generator),
                     "--steps", "4", "--checkpoint-every", "2", "--log-every", "2",
                     "--set", "hidden_dim=16", "--set", "latent_dim=4", "--quiet",
                     *flags]) == 0
    assert generator.exists() and checkpoint_path(generator).exists() == keep


def test_a_run_says_its_pace_before_its_first_log_row(tmp_path, data_file, capsys):
    assert cli.main(["train", "--algo", "bc_safe", "--data", str(data_file), "--out",
                     str(tmp_path / "run"), "--steps", "30", "--set", "batch_size=32",
                     "--log-every", "25", "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    pace = [i for i, line in enumerate(lines)
            if line.startswith("step 20/30: the first 20 steps of this process took ")]
    first_row = [i for i, line in enumerate(lines) if line.startswith("step 25/30  ")]
    assert len(pace) == 1 and first_row and pace[0] < first_row[0]
    assert "at that pace the rest takes ~" in lines[pace[0]]


def test_cli_train_reports_bad_settings(tmp_path, data_file, capsys):
    argv = ["train", "--algo", "bc_safe", "--data", str(data_file), "--out", str(tmp_path / "r"),
            "--steps", "5", "--quiet"]
    assert cli.main(argv + ["--set", "nope=1"]) == 2
    assert cli.main(argv + ["--budget", "-1"]) == 2  # no trajectory has cost <= -1
    err = capsys.readouterr().err
    assert "unknown setting 'nope'" in err and "no trajectory" in err


def _weights(run_dir):
    return torch.load(run_dir / "policy.pt", weights_only=True)["nets"]["actor"]


def _losses(run_dir):
    with open(run_dir / "train_log.csv") as f:
        return [(r["step"], r["loss"]) for r in csv.DictReader(f)]


def test_resumed_run_equals_uninterrupted_run(tmp_path, data_file, monkeypatch, capsys):
    kwargs = dict(algo="bc_safe", data_path=data_file, steps=60, seed=0,
                  overrides=["batch_size=32", "hidden_dim=32"], device="cpu", progress=False,
                  log_every=15, checkpoint_every=20)
    train(out_dir=tmp_path / "whole", **kwargs)

    # Kill the second run during step 45: the last checkpoint is at step 40.
    original_update = BCSafe.update
    calls = {"n": 0}

    def dying_update(self, batch):
        calls["n"] += 1
        if calls["n"] == 45:
            raise KeyboardInterrupt
        return original_update(self, batch)

    monkeypatch.setattr(BCSafe, "update", dying_update)
    broken = tmp_path / "broken"
    with pytest.raises(KeyboardInterrupt):
        train(out_dir=broken, **kwargs)
    assert not (broken / "policy.pt").exists()
    assert torch.load(broken / "checkpoint.pt", weights_only=True)["step"] == 40
    assert not [p for p in broken.iterdir() if ".tmp" in p.name]  # nothing half-written
    monkeypatch.setattr(BCSafe, "update", original_update)

    capsys.readouterr()
    train(out_dir=broken, **kwargs)  # the same command again resumes
    # Its printout (a job's log, written afresh each attempt) starts with the lines before.
    printed = capsys.readouterr().out.splitlines()
    assert re.fullmatch(r"\(the \d+ lines the run logged before its checkpoint at step 40:\)",
                        printed[0])
    assert printed[1].startswith("  bc_safe on ") and any(
        line == "  step 30/60" or line.startswith("  step 30/60 ") for line in printed)
    whole, resumed = _weights(tmp_path / "whole"), _weights(broken)
    assert all(torch.equal(whole[name], resumed[name]) for name in whole)
    assert _losses(tmp_path / "whole") == _losses(broken)
    assert "resumed from" in (broken / "train.log").read_text()


def test_a_truncated_checkpoint_is_set_aside_and_the_run_starts_over(tmp_path, data_file,
                                                                     capsys):
    """A checkpoint cut short (a full disk, a copy interrupted) is renamed, not deleted, and
    the run trains from scratch to the weights of an unbroken run, saying so."""
    kwargs = dict(algo="bc_safe", data_path=data_file, steps=40, seed=0,
                  overrides=["batch_size=32", "hidden_dim=32"], device="cpu", progress=False,
                  log_every=20, checkpoint_every=20)
    train(out_dir=tmp_path / "whole", **kwargs)
    run = tmp_path / "run"
    run.mkdir()
    whole_checkpoint = (tmp_path / "whole" / "checkpoint.pt").read_bytes()
    for attempt in range(2):  # a second broken file does not overwrite the first one set aside
        (run / "checkpoint.pt").write_bytes(whole_checkpoint[:len(whole_checkpoint) // 2])
        train(out_dir=run, **kwargs)
        assert "not a readable weights file" in capsys.readouterr().err
        (run / "policy.pt").unlink()
    assert sorted(p.name for p in run.glob("checkpoint.pt.broken*")) == [
        "checkpoint.pt.broken", "checkpoint.pt.broken1"]
    train(out_dir=run, **kwargs)  # the good checkpoint of the last run: resumed, no step taken
    whole, rerun = _weights(tmp_path / "whole"), _weights(run)
    assert all(torch.equal(whole[name], rerun[name]) for name in whole)


def test_a_truncated_policy_file_is_an_error_naming_it(tmp_path, data_file, capsys):
    from ccac import cli

    run = tmp_path / "run"
    train(out_dir=run, algo="bc_safe", data_path=data_file, steps=5, seed=0,
          overrides=["batch_size=16"], device="cpu", progress=False)
    policy = run / "policy.pt"
    policy.write_bytes(policy.read_bytes()[:100])
    code = cli.main(["rollout", "--policy", str(run), "--task", "BallRun", "--budgets", "5",
                     "--episodes", "1",
                     "--out", str(tmp_path / "r.parquet")])
    err = capsys.readouterr().err
    assert code == 2 and f"error: {policy}: not a readable weights file" in err
    assert not (tmp_path / "r.parquet").exists()


def test_run_killed_after_its_final_checkpoint_resumes_to_every_output(tmp_path, data_file):
    # Killed after the last checkpoint but before the outputs: the rerun takes no step and
    # still writes the policy and both logs, as the uninterrupted run did.
    kwargs = dict(algo="bc_safe", data_path=data_file, steps=20, seed=0, log_every=10,
                  overrides=["batch_size=16"], device="cpu", progress=False,
                  checkpoint_every=10, eval_every=10, eval_episodes=1)
    run = tmp_path / "run"
    train(out_dir=run, **kwargs)
    expected = {name: (run / name).read_text() for name in ("train_log.csv", "eval_log.csv")}
    for name in ("policy.pt", "train_log.csv", "eval_log.csv"):
        (run / name).unlink()
    train(out_dir=run, **kwargs)
    assert "resumed from" in (run / "train.log").read_text()
    assert (run / "policy.pt").exists()
    assert {name: (run / name).read_text() for name in expected} == expected


def test_checkpoint_of_another_run_is_not_resumed(tmp_path, data_file):
    kwargs = dict(algo="bc_safe", data_path=data_file, out_dir=tmp_path / "run", steps=10,
                  device="cpu", progress=False, checkpoint_every=5)
    train(overrides=["batch_size=32"], **kwargs)
    with pytest.raises(ValueError, match="different run.*config"):
        train(overrides=["batch_size=16"], **kwargs)


def test_periodic_evaluation_logs_curves_without_changing_training(tmp_path, data_file):
    plain, evaluated = tmp_path / "plain", tmp_path / "evaluated"
    common = dict(algo="bc_safe", data_path=str(data_file), steps=30, seed=4, log_every=10,
                  device="cpu", progress=False, overrides=["batch_size=16"])
    train(out_dir=str(plain), **common)
    train(out_dir=str(evaluated), eval_every=15, eval_episodes=2, eval_budgets=[3.0, 5.0],
          **common)
    log = pd.read_csv(evaluated / "eval_log.csv")
    assert log["step"].tolist() == [15, 15, 30, 30]
    assert log["budget"].tolist() == [3.0, 5.0, 3.0, 5.0]
    assert np.isfinite(log[["reward_return", "cost_return", "reward_norm_dsrl"]].to_numpy()).all()
    # The envs re-seed the global generators; training must not notice.
    for name, weights in _weights(plain).items():
        torch.testing.assert_close(weights, _weights(evaluated)[name], rtol=0, atol=0)
    assert not (plain / "eval_log.csv").exists()
