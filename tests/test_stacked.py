"""K runs of one algorithm in one process (``ccac.train.train_stacked``) against the same
runs trained apart: same logged losses and weights, a single run's files, resumable."""

from __future__ import annotations

import pandas as pd
import pytest
import torch

from ccac.algos.bc_safe import StackedBCSafe
from ccac.algos.bcq_lag import StackedBCQLag
from ccac.algos.ccac.generator import Generator, GeneratorConfig
from ccac.algos.ccac.generator_file import read_generator_file, save_generator
from ccac.algos.ccac.pretrain import log_paths, train_generator, train_generators
from ccac.algos.ccac.stacked import StackedCCAC
from ccac.data import dataset
from ccac.io import load_weights
from ccac.nets import EnsembleMLP, merge_adam_states, mlp, split_adam_state
from ccac.train import train, train_stacked

SEEDS = (0, 1, 2)
SMALL = ["batch_size=32", "hidden_dim=32"]
CCAC_SMALL = ["batch_size=32", "hidden_dim=16", "multiplier_hidden_dim=16"]
# The algorithms with a stacked form, at small sizes: case -> (algorithm, settings). CCAC's
# reference recipe fine-tunes each run's generator; a frozen one must be each run's too.
CASES = {"bc_safe": ("bc_safe", SMALL), "bcq_lag": ("bcq_lag", [*SMALL, "vae_hidden_dim=32"]),
         "ccac": ("ccac", CCAC_SMALL),
         "ccac_frozen_generator": ("ccac", [*CCAC_SMALL, "generator_mode=frozen"])}


def _generators(tmp_path, data_file, algo, seeds) -> list[str] | None:
    """A generator file per seed for CCAC, each a different network (None otherwise)."""
    if algo != "ccac":
        return None
    paths = []
    for seed in seeds:
        torch.manual_seed(100 + seed)
        path = tmp_path / f"G{seed}.pt"
        save_generator(Generator.for_dataset(dataset.load(data_file),
                                             GeneratorConfig(latent_dim=4, hidden_dim=16)),
                       path, data_path=data_file)
        paths.append(str(path))
    return paths


def _losses(run) -> list[float]:
    """Every logged value of every logged step, in order (the clock's column aside)."""
    log = pd.read_csv(run / "train_log.csv").drop(columns="time_s")
    return log.to_numpy().ravel().tolist()


def _weights(run) -> dict[str, torch.Tensor]:
    nets = load_weights(run / "policy.pt")["nets"]
    return {f"{net}.{name}": value for net, state in nets.items()
            for name, value in state.items()}


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm().clamp(min=1e-12)).item()


def test_ensemble_stack_computes_each_mlp_and_round_trips_adam_moments():
    torch.manual_seed(0)
    nets = [mlp(3, 2, (5, 4)) for _ in range(3)]
    ensemble = EnsembleMLP.stack(nets)
    x = torch.randn(3, 7, 3)
    for k, net in enumerate(nets):
        torch.testing.assert_close(ensemble(x)[k], net(x[k]))
    # Adam moments of one stacked optimiser split into each run's layout and merged back.
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=0.1)
    ensemble(x).sum().backward()
    optimizer.step()
    singles = [torch.optim.Adam(net.parameters(), lr=0.1) for net in nets]
    states = [split_adam_state(optimizer.state_dict(), k, ensemble.member_tensors,
                               single.state_dict()["param_groups"])
              for k, single in enumerate(singles)]
    for state, net in zip(states, nets):
        shapes = [tuple(p.shape) for p in net.parameters()]
        assert [tuple(s["exp_avg"].shape) for s in state["state"].values()] == shapes
    fresh = torch.optim.Adam(EnsembleMLP.stack(nets).parameters(), lr=0.1)
    merge_adam_states(fresh, states, ensemble.set_member_tensors)
    for a, b in zip(fresh.state_dict()["state"].values(), optimizer.state_dict()["state"].values()):
        assert all(torch.equal(a[key], b[key]) for key in ("step", "exp_avg", "exp_avg_sq"))


@pytest.mark.parametrize("case", CASES)
def test_three_stacked_runs_equal_three_runs_apart(tmp_path, data_file, case):
    algo, settings = CASES[case]
    common = dict(algo=algo, data_path=data_file, steps=200, overrides=settings,
                  device="cpu", progress=False, log_every=20)
    generators = _generators(tmp_path, data_file, algo, SEEDS)
    for seed in SEEDS:
        train(out_dir=tmp_path / f"apart{seed}", seed=seed,
              generator=generators and generators[seed], **common)
    agents = train_stacked(out_dirs=[tmp_path / f"stacked{s}" for s in SEEDS],
                           seeds=list(SEEDS), generators=generators, **common)
    assert len(agents) == 3
    for seed in SEEDS:
        apart, stacked = tmp_path / f"apart{seed}", tmp_path / f"stacked{seed}"
        assert _losses(stacked) == pytest.approx(_losses(apart), rel=1e-5)
        weights_apart, weights_stacked = _weights(apart), _weights(stacked)
        assert weights_apart.keys() == weights_stacked.keys()
        for name in weights_apart:
            assert _relative(weights_stacked[name], weights_apart[name]) < 1e-5, name
        assert sorted(p.name for p in stacked.iterdir()) == sorted(p.name for p in apart.iterdir())
    # Different seeds gave different runs: the runs were not one run copied.
    assert _losses(tmp_path / "stacked0") != _losses(tmp_path / "stacked1")


@pytest.mark.parametrize("case", ["bc_safe", "bcq_lag", "ccac"])
def test_stacked_runs_resume_from_their_checkpoints(tmp_path, data_file, case):
    # BCQ-Lag and CCAC draw noise in every update: the checkpoints carry each run's streams.
    algo, settings = CASES[case]
    generators = _generators(tmp_path, data_file, algo, SEEDS[:2])
    common = dict(algo=algo, data_path=data_file, overrides=settings, device="cpu",
                  progress=False, log_every=10, checkpoint_every=20)
    whole = [tmp_path / f"whole{s}" for s in SEEDS[:2]]
    broken = [tmp_path / f"broken{s}" for s in SEEDS[:2]]
    train_stacked(out_dirs=whole, seeds=list(SEEDS[:2]), steps=60, generators=generators,
                  **common)
    train_stacked(out_dirs=broken, seeds=list(SEEDS[:2]), steps=40, generators=generators,
                  **common)
    assert all(torch.load(b / "checkpoint.pt", weights_only=True)["step"] == 40 for b in broken)
    train_stacked(out_dirs=broken, seeds=list(SEEDS[:2]), steps=60, generators=generators,
                  **common)
    for w, b in zip(whole, broken):
        assert all(torch.equal(_weights(w)[n], _weights(b)[n]) for n in _weights(w))
        assert _losses(w) == _losses(b)
        assert "resumed from" in (b / "train.log").read_text()
    # A stacked run's checkpoint is a single run's: `train` alone resumes it.
    alone = tmp_path / "alone"
    train_stacked(out_dirs=[alone, tmp_path / "other"], seeds=[0, 1], steps=40,
                  generators=generators, **common)
    train(out_dir=alone, seed=0, steps=60, generator=generators and generators[0], **common)
    for name, value in _weights(whole[0]).items():
        assert _relative(_weights(alone)[name], value) < 1e-5


def test_an_algorithm_without_a_stacked_form_refuses_several_runs(tmp_path, data_file):
    outs = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(ValueError, match="cpq trains one run per process.*bc_safe, bcq_lag"):
        train_stacked("cpq", data_file, outs, [0, 1], steps=2, device="cpu", progress=False)
    assert not any(out.exists() for out in outs)
    with pytest.raises(ValueError, match="one run folder per seed"):
        train_stacked("bc_safe", data_file, outs, [0], steps=2, device="cpu", progress=False)


def test_the_registry_names_the_algorithms_with_a_stacked_form():
    from ccac.algos.base import ALGORITHMS, get_algorithm
    from ccac.algos.registry import STACKED

    assert get_algorithm("bc_safe").Stacked is StackedBCSafe
    assert get_algorithm("bcq_lag").Stacked is StackedBCQLag
    assert get_algorithm("ccac").Stacked is StackedCCAC
    assert get_algorithm("ccac_variant").Stacked is None  # its hooks draw in place
    assert STACKED == {name for name in ALGORITHMS if get_algorithm(name).Stacked is not None}
    assert STACKED == {"bc_safe", "bcq_lag", "bcq_lag_fixed", "ccac"}


def test_cli_trains_several_seeds_in_one_process(tmp_path, data_file, capsys):
    from ccac import cli

    outs = [tmp_path / "s3", tmp_path / "s4"]
    argv = ["train", "--algo", "bc_safe", "--data", str(data_file), "--steps", "5", "--quiet",
            "--set", "batch_size=16", "--seeds", "3,4", "--out", str(outs[0]), "--out",
            str(outs[1])]
    assert cli.main(argv) == 0
    import json

    assert [json.loads((o / "config.json").read_text())["seed"] for o in outs] == [3, 4]
    assert all((o / "policy.pt").exists() for o in outs)
    # One folder short, an algorithm without a stacked form: clear errors, nothing written.
    assert cli.main(argv[:-2]) == 2
    assert "one run folder per seed" in capsys.readouterr().err
    other = [tmp_path / "c0", tmp_path / "c1"]
    assert cli.main(["train", "--algo", "cpq", "--data", str(data_file), "--steps", "2",
                     "--quiet", "--seeds", "0,1", "--out", str(other[0]), "--out",
                     str(other[1])]) == 2
    assert "cpq trains one run per process" in capsys.readouterr().err
    assert not any(o.exists() for o in other)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["bc_safe", "bcq_lag"])
def test_stacked_runs_log_the_periodic_evaluation_of_runs_apart(tmp_path, data_file, algo):
    # BCQ-Lag's policy draws as it acts: each run's evaluation must draw from its own stream,
    # and its training go on from there.
    common = dict(algo=algo, data_path=data_file, steps=20, overrides=CASES[algo][1],
                  device="cpu", progress=False, log_every=10, eval_every=10, eval_episodes=2)
    for seed in (0, 1):
        train(out_dir=tmp_path / f"apart{seed}", seed=seed, **common)
    train_stacked(out_dirs=[tmp_path / "stacked0", tmp_path / "stacked1"], seeds=[0, 1],
                  **common)
    for seed in (0, 1):
        apart = pd.read_csv(tmp_path / f"apart{seed}" / "eval_log.csv")
        stacked = pd.read_csv(tmp_path / f"stacked{seed}" / "eval_log.csv")
        assert stacked["step"].tolist() == apart["step"].tolist() == [10, 20]
        assert stacked["cost_return"].tolist() == pytest.approx(
            apart["cost_return"].tolist(), abs=1e-6)
        assert stacked["reward_return"].tolist() == pytest.approx(
            apart["reward_return"].tolist(), rel=1e-4)
        assert _losses(tmp_path / f"stacked{seed}") == pytest.approx(
            _losses(tmp_path / f"apart{seed}"), rel=1e-5)


GENERATOR_SMALL = ["hidden_dim=16", "latent_dim=4", "batch_size=32"]


def _generator_log(path) -> list[float]:
    log = pd.read_csv(log_paths(path)[0]).drop(columns="time_s")
    return log.to_numpy().ravel().tolist()


def _generator_weights(path) -> dict[str, torch.Tensor]:
    return read_generator_file(path)["weights"]


def test_three_stacked_generators_equal_three_trained_apart(tmp_path, data_file):
    common = dict(data_path=data_file, steps=200, overrides=GENERATOR_SMALL, device="cpu",
                  progress=False, log_every=50)
    for seed in SEEDS:
        train_generator(out=tmp_path / f"apart{seed}.pt", seed=seed, **common)
    train_generators(outs=[tmp_path / f"stacked{s}.pt" for s in SEEDS], seeds=list(SEEDS),
                     **common)
    for seed in SEEDS:
        apart, stacked = tmp_path / f"apart{seed}.pt", tmp_path / f"stacked{seed}.pt"
        # Train losses and the held-out metrics of every log row.
        assert _generator_log(stacked) == pytest.approx(_generator_log(apart), rel=1e-5)
        for name, value in _generator_weights(apart).items():
            assert _relative(_generator_weights(stacked)[name], value) < 1e-5, name
    assert _generator_log(tmp_path / "stacked0.pt") != _generator_log(tmp_path / "stacked1.pt")


def test_stacked_generators_resume_and_a_run_resumes_alone(tmp_path, data_file):
    common = dict(data_path=data_file, overrides=GENERATOR_SMALL, device="cpu", progress=False,
                  log_every=10, checkpoint_every=20)
    whole = [tmp_path / f"whole{s}.pt" for s in (0, 1)]
    broken = [tmp_path / f"broken{s}.pt" for s in (0, 1)]
    train_generators(outs=whole, seeds=[0, 1], steps=60, **common)
    train_generators(outs=broken, seeds=[0, 1], steps=40, **common)
    train_generators(outs=broken, seeds=[0, 1], steps=60, **common)
    for w, b in zip(whole, broken):
        assert _generator_log(w) == _generator_log(b)
        assert all(torch.equal(v, _generator_weights(b)[n])
                   for n, v in _generator_weights(w).items())
    alone = tmp_path / "alone.pt"
    train_generators(outs=[alone, tmp_path / "other.pt"], seeds=[0, 1], steps=40, **common)
    train_generator(out=alone, seed=0, steps=60, **common)
    for name, value in _generator_weights(whole[0]).items():
        assert _relative(_generator_weights(alone)[name], value) < 1e-5, name


def test_stacked_runs_on_one_dataset_hold_it_on_the_device_once(tmp_path, data_file,
                                                                 monkeypatch):
    """The K samplers share one copy of the transitions; each still draws the batches a run
    alone draws (a reseeded sampler against a fresh one of the same seed)."""
    from ccac.data.sampling import TransitionSampler

    built = []
    original = TransitionSampler.__init__

    def counting(self, *args, **kwargs):
        built.append(self)
        original(self, *args, **kwargs)

    monkeypatch.setattr(TransitionSampler, "__init__", counting)
    train_stacked("bc_safe", data_file, [tmp_path / f"run{s}" for s in SEEDS], list(SEEDS),
                  steps=2, overrides=SMALL, device="cpu", progress=False, log_every=1)
    assert len(built) == 1
    data = dataset.load(data_file)
    first = TransitionSampler(data, "cpu", seed=0)
    shared, alone = first.reseeded(5), TransitionSampler(data, "cpu", seed=5)
    assert shared.tensors["obs"] is first.tensors["obs"]
    for _ in range(3):
        a, b = shared.sample(8), alone.sample(8)
        assert torch.equal(a.obs, b.obs) and torch.equal(a.kappa, b.kappa)
