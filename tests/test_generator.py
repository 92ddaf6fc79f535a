"""The generator stage: networks, the two losses by hand, learning, files and the CLI."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from ccac import cli
from ccac.data import dataset
from ccac.data.sampling import TransitionSampler
from ccac.algos.ccac.generator import (Generator, GeneratorConfig, GeneratorError,
                                       GeneratorTrainer, classifier_loss, cvae_loss, gaussian_kl,
                                       ood_labels)
from ccac.algos.ccac.generator_file import load_generator, save_generator
from ccac.algos.ccac.pretrain import checkpoint_path, log_paths, split_episodes, train_generator
from ccac.runtime import ResumeError

OBS_DIM, ACT_DIM = 7, 2  # BallRun
SMALL = GeneratorConfig(latent_dim=8, hidden_dim=32, batch_size=64)
SMALL_SETTINGS = ["latent_dim=8", "hidden_dim=32", "batch_size=64"]


@pytest.fixture(autouse=True)
def one_thread():
    """Nets this small gain nothing from a second thread, and lose much when the CPU is shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def kappa_in_state(data: dataset.Dataset) -> dataset.Dataset:
    """The same episodes with the cost-to-go written into the first state entry (scaled), so
    whether a pair is OOD for a budget can be read off the pair: a learnable classifier task."""
    observations = data.observations.copy()
    observations[:, 0] = data.kappa / 10.0
    return replace(data, observations=observations)


COSTS = [[1.0] * (k % 10) + [0.0] * (10 - k % 10) for k in range(40)]  # cost returns 0..9, x4


@pytest.fixture
def learnable_data(make_dataset):
    """40 ten-step episodes, cost returns 0..9 four times over, kappa readable from the state."""
    return kappa_in_state(make_dataset(COSTS))


@pytest.fixture
def data_file(tmp_path, learnable_data):
    path = tmp_path / "data.parquet"
    dataset.save(learnable_data, path)
    return path


def tiny_generator(seed: int = 0) -> Generator:
    torch.manual_seed(seed)
    return Generator(OBS_DIM, ACT_DIM, -torch.ones(OBS_DIM), 2 * torch.ones(OBS_DIM), SMALL)


def set_output(layer: nn.Linear, bias: torch.Tensor) -> None:
    """Make a linear output layer constant: zero weights, the given bias."""
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(bias)


# ---------------------------------------------------------------------------------------------
# networks


def test_sample_shapes_and_bounds():
    generator = tiny_generator()
    # Blow the decoder's output far out of range: every sample must still be clamped inside.
    with torch.no_grad():
        generator.cvae.decoder[-1].weight.mul_(1000.0)
    kappa = torch.linspace(0, 20, 300)
    s, a = generator.sample(kappa, torch.Generator().manual_seed(0))
    assert s.shape == (300, OBS_DIM) and a.shape == (300, ACT_DIM)
    assert torch.all(s >= -1.0) and torch.all(s <= 2.0)
    assert torch.all(a >= -1.0) and torch.all(a <= 1.0)
    assert torch.any(s == 2.0) and torch.any(s == -1.0)  # the clamp was needed
    assert torch.any(a == 1.0) and torch.any(a == -1.0)
    assert not s.requires_grad  # sampling builds no graph
    # Seeded: same generator state, same samples.
    s2, _ = generator.sample(kappa, torch.Generator().manual_seed(0))
    assert torch.equal(s, s2)


def test_decoder_clamp_passes_the_gradient_straight_through():
    """The reference clamps the decoded pair in place, so the gradient of the reconstruction
    loss reaches the decoder even where its output is outside the box: d loss / d output is
    that of the clamped value, as if the clamp were the identity. A plain clamp gives 0 there."""
    generator = tiny_generator()
    cvae = generator.cvae
    with torch.no_grad():
        cvae.decoder[-1].weight.zero_()
        # Raw outputs: state dims 5 (above the box's 2), action dims -4 (below -1).
        cvae.decoder[-1].bias.copy_(torch.tensor([5.0] * OBS_DIM + [-4.0] * ACT_DIM))
    z, kappa = torch.zeros(3, SMALL.latent_dim), torch.tensor([0.0, 1.0, 2.0])
    target = torch.zeros(3, OBS_DIM + ACT_DIM)
    sa = cvae.decode(z, kappa)
    # The value is the clamp's to the last bit.
    assert torch.equal(sa, torch.tensor([[2.0] * OBS_DIM + [-1.0] * ACT_DIM] * 3))
    ((sa - target) ** 2).sum().backward()
    # The bias sees every row's 2 (clamped - target): 3 rows x 2 x 2 = 12 for the states,
    # 3 x 2 x -1 = -6 for the actions; the plain clamp would give exactly 0.
    torch.testing.assert_close(cvae.decoder[-1].bias.grad,
                               torch.tensor([12.0] * OBS_DIM + [-6.0] * ACT_DIM))
    with torch.no_grad():  # sampling, without a graph, gives the same values
        assert torch.equal(cvae.decode(z, kappa), sa.detach())


def test_sample_clips_latent_and_uses_each_kappa():
    generator = tiny_generator()
    seen = {}

    def record(z, kappa):
        seen["z"], seen["kappa"] = z, kappa
        return torch.zeros(len(z), OBS_DIM + ACT_DIM)

    generator.cvae.decode = record
    kappa = torch.arange(1000.0)
    generator.sample(kappa)
    assert seen["z"].abs().max() <= 1.0 and seen["z"].abs().max() == 1.0
    assert seen["z"].shape == (1000, SMALL.latent_dim)
    assert torch.equal(seen["kappa"], kappa)


def test_ood_probability_shape_and_range():
    generator = tiny_generator()
    s, a = torch.randn(5, OBS_DIM), torch.rand(5, ACT_DIM)
    p = generator.ood_probability(s, a, torch.arange(5.0))
    assert p.shape == (5,) and torch.all((p > 0) & (p < 1))
    assert torch.equal(generator.is_ood(s, a, torch.arange(5.0)), p > 0.5)


# ---------------------------------------------------------------------------------------------
# losses by hand


def test_gaussian_kl_by_hand():
    mean = torch.tensor([0.0, 1.0, 0.0, -2.0])
    log_std = torch.tensor([0.0, 0.0, math.log(2.0), math.log(0.5)])
    expected = [0.0, 0.5, 0.5 * (4 - 1 - 2 * math.log(2)), 0.5 * (4 + 0.25 - 1 + 2 * math.log(2))]
    assert gaussian_kl(mean, log_std).tolist() == pytest.approx(expected, rel=1e-6)


def test_cvae_loss_by_hand():
    cvae = tiny_generator().cvae
    latent = SMALL.latent_dim
    # Encoder: mean 1 and log-std 0 on half the dims; mean 0 and log-std 20 (clamped to 15) on
    # the rest. Decoder: a constant output, partly outside the bounds (clamped).
    mean = torch.tensor([1.0] * (latent // 2) + [0.0] * (latent // 2))
    log_std = torch.tensor([0.0] * (latent // 2) + [20.0] * (latent // 2))
    set_output(cvae.encoder[-1], torch.cat([mean, log_std]))
    decoded = torch.tensor([0.5, 3.0, -4.0, 0.0, 1.0, 1.5, -0.5, 2.0, -0.25])
    set_output(cvae.decoder[-1], decoded)
    s, a = torch.randn(6, OBS_DIM), torch.rand(6, ACT_DIM) * 2 - 1
    loss, recon, kl = cvae_loss(cvae, s, a, torch.arange(6.0), beta=0.5)

    clamped = torch.tensor([0.5, 2.0, -1.0, 0.0, 1.0, 1.5, -0.5, 1.0, -0.25])
    expected_recon = ((clamped - torch.cat([s, a], 1)) ** 2).mean()
    kl_15 = 0.5 * (math.exp(30.0) - 1 - 30.0)
    expected_kl = (0.5 * (latent // 2) + kl_15 * (latent // 2)) / latent
    assert recon.item() == pytest.approx(expected_recon.item(), rel=1e-5)
    assert kl.item() == pytest.approx(expected_kl, rel=1e-5)
    assert loss.item() == pytest.approx(expected_recon.item() + 0.5 * expected_kl, rel=1e-5)


class RecordingClassifier(nn.Module):
    """Returns preset logits and records what it was asked about."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.preset = logits
        self.calls = []

    def logits(self, s, a, kappa_bar):
        self.calls.append((s, a, kappa_bar))
        return self.preset.clone().requires_grad_()


def test_classifier_labels_by_hand():
    cvae = tiny_generator().cvae
    s, a = torch.randn(4, OBS_DIM), torch.rand(4, ACT_DIM) * 2 - 1
    kappa = torch.tensor([0.0, 1.5, 2.0, 3.0])
    kappa_bar = torch.tensor([1.5])
    assert ood_labels(kappa, kappa_bar).tolist() == [0.0, 0.0, 1.0, 1.0]  # strictly above: OOD

    # Rows: the 4 pairs, then their 4 reconstructions with the same labels. Logits of +-1 on
    # the right side give BCE softplus(-1) on every row and accuracy 1.
    right = torch.tensor([-1.0, -1.0, 1.0, 1.0] * 2)
    fake = RecordingClassifier(right)
    loss, accuracy = classifier_loss(fake, cvae, s, a, kappa, kappa_bar,
                                     rng=torch.Generator().manual_seed(3))
    assert loss.item() == pytest.approx(math.log1p(math.exp(-1.0)), rel=1e-6)
    assert accuracy.item() == 1.0

    (seen_s, seen_a, seen_bar), = fake.calls
    recon, _, _ = cvae(s, a, kappa, torch.Generator().manual_seed(3))
    assert torch.equal(seen_s, torch.cat([s, recon[:, :OBS_DIM]]))
    assert torch.equal(seen_a, torch.cat([a, recon[:, OBS_DIM:]]))
    assert torch.equal(seen_bar, kappa_bar)  # one reference budget for every row
    assert not seen_s.requires_grad  # reconstructions are detached
    # Reconstructions handed in (the update step reuses its CVAE pass) are used as they are.
    reuse = RecordingClassifier(right)
    classifier_loss(reuse, None, s, a, kappa, kappa_bar, recon_sa=recon)
    assert torch.equal(reuse.calls[0][0], seen_s) and not reuse.calls[0][0].requires_grad

    # One reconstructed pair on the wrong side: accuracy 7/8, and that row costs softplus(1).
    wrong = right.clone()
    wrong[6] = -1.0
    loss, accuracy = classifier_loss(RecordingClassifier(wrong), cvae, s, a, kappa, kappa_bar)
    assert accuracy.item() == pytest.approx(7 / 8)
    expected = (7 * math.log1p(math.exp(-1.0)) + math.log1p(math.exp(1.0))) / 8
    assert loss.item() == pytest.approx(expected, rel=1e-6)


LARGE_COSTS = [[25.0 * (k % 3)] * 10 for k in range(30)]  # kappa up to 500, as on CarCircle


@pytest.mark.parametrize("kappa_input", ["normalised", "log"])
def test_kappa_input_rescales_what_the_networks_see_and_is_saved(tmp_path, make_dataset,
                                                                 kappa_input):
    """With kappa_input set, encoder, decoder and classifier see kappa / max (or log1p(kappa)
    / log1p(max)) of the training data, and the scale travels in the generator's file; raw kappa
    (the reference) keeps the weights of a file written before the setting existed."""
    data = make_dataset(LARGE_COSTS)
    kappa_max = float(data.kappa.max())
    assert kappa_max == 500.0
    torch.manual_seed(0)
    scaled = Generator.for_dataset(data, replace(SMALL, kappa_input=kappa_input))
    raw = Generator.for_dataset(data, SMALL)
    assert set(raw.state_dict()) == set(scaled.state_dict()) - {
        "cvae.kappa_scale.scale", "classifier.kappa_scale.scale"}
    raw.load_state_dict({k: v for k, v in scaled.state_dict().items() if "kappa_scale" not in k})

    kappa = torch.tensor([0.0, 3.0, 120.0, 500.0])
    seen = kappa / kappa_max if kappa_input == "normalised" else (torch.log1p(kappa)
                                                                 / math.log1p(kappa_max))
    s, a = torch.rand(4, OBS_DIM), torch.rand(4, ACT_DIM) * 2 - 1
    z = torch.randn(4, SMALL.latent_dim)
    for got, want in ((scaled.cvae.encode(s, a, kappa), raw.cvae.encode(s, a, seen)),
                      ((scaled.cvae.decode(z, kappa),), (raw.cvae.decode(z, seen),)),
                      ((scaled.classifier(s, a, kappa),), (raw.classifier(s, a, seen),))):
        for x, y in zip(got, want):
            torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
    # The labels compare raw budgets whatever the networks see.
    assert ood_labels(kappa, torch.tensor(100.0)).tolist() == [0.0, 0.0, 1.0, 1.0]

    path = tmp_path / "G.pt"
    save_generator(scaled, path)
    loaded = load_generator(path)
    assert loaded.config.kappa_input == kappa_input
    torch.testing.assert_close(loaded.classifier(s, a, kappa), scaled.classifier(s, a, kappa))


def test_kappa_input_must_be_known():
    with pytest.raises(ValueError, match="kappa_input must be one of raw, normalised, log"):
        GeneratorConfig(kappa_input="scaled")


def test_raw_budgets_of_hundreds_put_the_first_kl_at_the_log_std_clamp(make_dataset):
    """Why the training KL on CarCircle read ~1e6 while the held-out KL read ~3: a fresh
    encoder fed raw kappa of hundreds (CarCircle's data reach 250-500, BallRun's about 100)
    puts log-std near its clamp of 15, so the first batches' KL is of order exp(2 x 15) and
    dominates the mean logged over their interval. Budgets mapped into [0, 1] start near 1."""
    data = make_dataset(LARGE_COSTS)
    sampler = TransitionSampler(data, torch.device("cpu"), 0)
    batch = sampler.sample(256)
    first_kl = {}
    for kappa_input in ("raw", "normalised"):
        torch.manual_seed(0)
        config = GeneratorConfig(kappa_input=kappa_input, batch_size=256)  # the reference sizes
        generator = Generator.for_dataset(data, config)
        with torch.no_grad():
            mean, log_std = generator.cvae.encode(batch.obs, batch.act, batch.kappa)
        first_kl[kappa_input] = float(gaussian_kl(mean, log_std).mean())
        if kappa_input == "raw":
            assert float(log_std.max()) > 10.0
    assert first_kl["raw"] > 1e4
    assert first_kl["normalised"] < 1.0


def test_training_log_notes_raw_budgets_of_hundreds(tmp_path, make_dataset):
    path = tmp_path / "large.parquet"
    dataset.save(make_dataset(LARGE_COSTS), path)
    for kappa_input, noted in (("raw", True), ("normalised", False)):
        out = tmp_path / f"{kappa_input}.pt"
        train_generator(path, out, steps=1, progress=False,
                        overrides=SMALL_SETTINGS + [f"kappa_input={kappa_input}"])
        text = log_paths(out)[1].read_text()
        assert ("the data's kappa reaches 500 and the networks see it raw" in text) == noted


def test_trainer_step_changes_both_networks_and_keeps_optimizer_state(learnable_data):
    generator = Generator.for_dataset(learnable_data, SMALL)
    trainer = GeneratorTrainer(generator)
    before = {k: v.clone() for k, v in generator.state_dict().items()}
    batch = TransitionSampler(learnable_data, seed=0).sample(64)
    metrics = trainer.update(batch, torch.Generator().manual_seed(0))
    assert set(metrics) == {"cvae_loss", "recon_loss", "kl_loss", "classifier_loss",
                            "classifier_acc"}
    assert all(v.ndim == 0 and not v.requires_grad for v in metrics.values())
    after = generator.state_dict()
    for prefix in ("cvae.encoder", "cvae.decoder", "classifier"):
        assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith(prefix))
    assert torch.equal(before["cvae.sa_low"], after["cvae.sa_low"])  # bounds are not trained

    other = GeneratorTrainer(Generator.for_dataset(learnable_data, SMALL))
    other.load_state_dict(trainer.state_dict())
    assert other.cvae_optim.state_dict()["state"][0]["step"] == 1


def test_split_episodes_by_episode(learnable_data):
    train, held = split_episodes(learnable_data, 0.2, seed=1)
    assert (train.n_episodes, held.n_episodes) == (32, 8)
    assert len(train) + len(held) == len(learnable_data)
    again, _ = split_episodes(learnable_data, 0.2, seed=1)
    assert np.array_equal(train.observations, again.observations)
    assert split_episodes(learnable_data, 0.0, seed=1)[1] is None


# ---------------------------------------------------------------------------------------------
# the stage


def read_log(path):
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def train_small(data_file, out):
    train_generator(data_file, out, steps=300, seed=0, progress=False, log_every=100,
                    overrides=SMALL_SETTINGS + ["holdout_fraction=0.2", "hidden_dim=64"])
    return read_log(log_paths(out)[0])


def test_learns_reconstruction_and_ood(tmp_path, data_file, make_dataset):
    rows = train_small(data_file, tmp_path / "G.pt")
    assert [row["step"] for row in rows] == [100, 200, 300]
    first, last = rows[0], rows[-1]
    assert last["recon_loss"] < 0.7 * first["recon_loss"]
    assert last["holdout_recon_loss"] < first["holdout_recon_loss"]
    share = last["holdout_ood_share"]
    chance = max(share, 1 - share)
    assert last["holdout_classifier_acc"] > max(0.8, chance + 0.1), rows

    # Control: the same episodes with states that say nothing about kappa. The budget alone
    # predicts some labels, so what the test above measures is what the pair adds to it.
    blind = tmp_path / "blind.parquet"
    dataset.save(make_dataset(COSTS), blind)
    control = train_small(blind, tmp_path / "blind.pt")[-1]
    assert control["holdout_ood_share"] == share  # the same held-out pairs and budgets
    assert control["holdout_classifier_acc"] < last["holdout_classifier_acc"] - 0.2


def test_save_load_round_trip(tmp_path, data_file, learnable_data):
    out = tmp_path / "G.pt"
    trained = train_generator(data_file, out, steps=3, seed=0, progress=False,
                              overrides=SMALL_SETTINGS)
    loaded = load_generator(out, "cpu", data=learnable_data)
    assert loaded.task == "BallRun" and loaded.config == SMALL
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert torch.equal(loaded.state_min, torch.as_tensor(learnable_data.observations.min(0)))

    kappa = torch.linspace(0, 9, 50)
    s, a = trained.sample(kappa, torch.Generator().manual_seed(5))
    s2, a2 = loaded.sample(kappa, torch.Generator().manual_seed(5))
    assert torch.equal(s, s2) and torch.equal(a, a2)
    assert torch.equal(trained.ood_probability(s, a, kappa), loaded.ood_probability(s, a, kappa))

    trainable = load_generator(out, trainable=True)
    assert trainable.training and all(p.requires_grad for p in trainable.parameters())
    GeneratorTrainer(trainable)
    with pytest.raises(ValueError, match="frozen; load it with trainable=True"):
        GeneratorTrainer(loaded)

    saved = torch.load(out, weights_only=True)
    assert saved["data"] == str(data_file) and saved["steps"] == 3
    assert (saved["obs_dim"], saved["act_dim"]) == (OBS_DIM, ACT_DIM)


def test_cli_writes_generator_and_logs(tmp_path, data_file, capsys):
    out = tmp_path / "gen" / "G.pt"
    settings = [item for s in SMALL_SETTINGS for item in ("--set", s)]
    code = cli.main(["train-generator", "--data", str(data_file), "--steps", "4", "--seed", "1",
                     "--out", str(out), "--log-every", "2", "--device", "cpu", "--quiet",
                     *settings])
    assert code == 0
    csv_path, text_path = log_paths(out)
    assert out.exists() and csv_path.name == "G.train_log.csv" and text_path.name == "G.train.log"
    rows = read_log(csv_path)
    assert [row["step"] for row in rows] == [2, 4]
    assert {"recon_loss", "kl_loss", "classifier_acc", "holdout_classifier_acc"} <= set(rows[0])
    assert "wrote" in text_path.read_text()
    assert load_generator(out).config == SMALL
    assert not list(out.parent.glob(".*tmp*"))  # no temporary files left behind


def test_killed_run_resumes_from_its_checkpoint_to_the_unbroken_result(tmp_path, data_file,
                                                                        monkeypatch):
    kwargs = {"data_path": data_file, "steps": 12, "seed": 3, "overrides": SMALL_SETTINGS,
              "device": "cpu", "progress": False, "log_every": 4, "checkpoint_every": 5}
    whole = train_generator(out=tmp_path / "whole" / "G.pt", **kwargs)
    original, calls = GeneratorTrainer.update, {"n": 0}

    def dying(self, batch, rng=None):
        calls["n"] += 1
        if calls["n"] == 8:  # after the checkpoint at step 5
            raise KeyboardInterrupt
        return original(self, batch, rng)

    monkeypatch.setattr(GeneratorTrainer, "update", dying)
    out = tmp_path / "broken" / "G.pt"
    with pytest.raises(KeyboardInterrupt):
        train_generator(out=out, **kwargs)
    assert not out.exists() and checkpoint_path(out).exists()
    monkeypatch.setattr(GeneratorTrainer, "update", original)
    resumed = train_generator(out=out, **kwargs)
    for key, value in whole.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key
    # The log's rows too, but for their wall times.
    untimed = [{k: v for k, v in row.items() if k != "time_s"}
               for row in read_log(log_paths(out)[0])]
    assert untimed == [{k: v for k, v in row.items() if k != "time_s"}
                       for row in read_log(log_paths(tmp_path / "whole" / "G.pt")[0])]
    assert [row["step"] for row in untimed] == [4, 8, 12]
    assert "resumed from" in log_paths(out)[1].read_text()
    # A checkpoint of another run is refused, naming what differs.
    with pytest.raises(ResumeError, match="seed differ"):
        train_generator(out=out, **{**kwargs, "seed": 4})


# ---------------------------------------------------------------------------------------------
# bad input


def test_cli_errors(tmp_path, data_file, capsys):
    out = tmp_path / "G.pt"
    assert cli.main(["train-generator", "--data", str(tmp_path / "nope.parquet"), "--out",
                     str(out), "--steps", "2", "--quiet"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["train-generator", "--data", str(data_file), "--out", str(out),
                     "--steps", "2", "--quiet", "--set", "latent=3"]) == 2
    assert "unknown setting 'latent'" in capsys.readouterr().err
    assert cli.main(["train-generator", "--data", str(data_file), "--out", str(out),
                     "--steps", "2", "--quiet", "--set", "holdout_fraction=1.5"]) == 2
    assert "holdout_fraction" in capsys.readouterr().err
    assert not any(tmp_path.glob("G*"))  # nothing written before the inputs were checked


def test_load_errors(tmp_path, make_dataset):
    with pytest.raises(GeneratorError, match="no such file"):
        load_generator(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(GeneratorError, match="not a readable generator file"):
        load_generator(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"nets": {}}, foreign)
    with pytest.raises(GeneratorError, match="not a generator file"):
        load_generator(foreign)

    path = tmp_path / "G.pt"
    save_generator(Generator.for_dataset(make_dataset([[0.0] * 3]), SMALL), path)
    with pytest.raises(GeneratorError, match="trained for task BallRun, but the dataset is "
                       "CarCircle"):
        load_generator(path, data=make_dataset([[0.0] * 3], task="CarCircle"))
