"""What every algorithm's update computes today, kept so a refactoring cannot change it unseen.

For CCAC as its authors run it (generator fine-tuned), `ccac_tuned` and every baseline: seeded
initial weights, one fixed dataset, three updates; the fixture holds each update's metrics and
a SHA-256 digest and the sum of every parameter and buffer afterwards
(`tests/data/characterisation.json`). CCAC's update was checked equal to its authors' code
(docs/findings/authors-code.md), so the fixture carries that check forward.

On the CPU that wrote the fixture (its model and feature flags are recorded) and its torch,
every digest and metric must match bit for bit. Elsewhere float32 kernels may sum in another
order, so only the first update's metrics are compared, to 1e-4. After a deliberate change, rewrite the fixture with
`CCAC_WRITE_CHARACTERISATION=1 .venv/bin/python -m pytest tests/test_characterisation.py` and
say why in the commit.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path

import numpy as np
import pytest
import torch

from ccac.algos.base import ALGORITHMS, get_algorithm
from ccac.config import apply_overrides
from ccac.algos.ccac.generator import Generator, GeneratorConfig
from ccac.runtime import seed_everything
from conftest import TINY_SETTINGS, build_dataset

FIXTURE = Path(__file__).parent / "data" / "characterisation.json"
UPDATES, BATCH = 3, 16
OBS_DIM, ACT_DIM, BUDGET = 7, 2, 5.0  # BallRun

# The tests' small sizes, every other setting at its default; CCAC's entries keep their OOD
# source: the reference recipe trains a generator beside the policy, `ccac_tuned` (the nine
# departures of config/experiments/compare.yaml) uses a frozen one.
CCAC_FAMILY = ("ccac", "ccac_variant", "ccac_tuned")
SMALL = {**TINY_SETTINGS, **{name: [s for s in TINY_SETTINGS[name]
                                    if not s.startswith(("ood_source=", "policy_ood="))]
                             for name in CCAC_FAMILY}}
ENTRIES = {name: (name, SMALL[name]) for name in ALGORITHMS}
# `ccac_variant` with every departure off computes what `ccac` does: it is held to ccac's entry.
FIXTURE_ENTRY = {"ccac_variant": "ccac"}
SMALL_GENERATOR = GeneratorConfig(latent_dim=4, hidden_dim=16, batch_size=BATCH)


def dataset():
    """Six 20-step episodes with cost returns 0, 2, ..., 10 (seeded observations)."""
    return build_dataset([[1.0] * (2 * k) + [0.0] * (20 - 2 * k) for k in range(6)])


def cpu_model() -> str:
    """The CPU's model name and a digest of its feature flags (which vector kernels run)."""
    model, flags = platform.processor() or platform.machine(), ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not flags:
                model = value.strip()
            elif key.strip() == "flags":
                flags = " ".join(sorted(value.split()))
                break
    except OSError:
        pass
    return f"{model}, flags {hashlib.sha256(flags.encode()).hexdigest()[:12]}"


def characterise(entry: str) -> dict:
    """The metrics of each of the entry's first updates and every state tensor after them, at
    one thread (a kernel may split its sums by thread)."""
    algo, settings = ENTRIES[entry]
    cls = get_algorithm(algo)
    config = apply_overrides(cls.Config(), [f"batch_size={BATCH}", *settings])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _characterise(cls, config)
    finally:
        torch.set_num_threads(threads)


def _characterise(cls, config) -> dict:
    seed_everything(0)
    agent = cls(config, OBS_DIM, ACT_DIM, BUDGET, "cpu")
    data = dataset()
    if getattr(config, "uses_generator", False):
        torch.manual_seed(1)
        agent.attach_generator(Generator.for_dataset(data, SMALL_GENERATOR), data)
    sampler = agent.make_sampler(agent.prepare_data(data), torch.device("cpu"), 0)
    updates = []
    for _ in range(UPDATES):
        metrics = agent.update(sampler.sample(BATCH))
        updates.append({key: float(value) for key, value in sorted(metrics.items())})
    tensors = {}
    for net, state in agent.state_dict(optimizers=False)["nets"].items():
        for key, value in state.items():
            value = value.detach().cpu().contiguous()
            tensors[f"{net}.{key}"] = {
                "sha256": hashlib.sha256(value.numpy().tobytes()).hexdigest(),
                "sum": float(value.double().sum()), "abs_sum": float(value.double().abs().sum())}
    return {"updates": updates, "tensors": tensors}


def write_fixture() -> None:
    record = {"cpu": cpu_model(), "torch": torch.__version__,
              "entries": {entry: characterise(entry) for entry in sorted(ENTRIES)
                          if entry not in FIXTURE_ENTRY}}
    FIXTURE.parent.mkdir(exist_ok=True)
    FIXTURE.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")


if os.environ.get("CCAC_WRITE_CHARACTERISATION"):
    write_fixture()


@pytest.fixture(scope="module")
def fixture() -> dict:
    return json.loads(FIXTURE.read_text())


def test_the_fixture_covers_every_entry(fixture):
    assert set(ENTRIES) == set(ALGORITHMS)
    assert set(fixture["entries"]) == set(ENTRIES) - set(FIXTURE_ENTRY)


@pytest.mark.parametrize("entry", sorted(ENTRIES))
def test_three_updates_compute_what_they_computed(entry, fixture):
    want, got = fixture["entries"][FIXTURE_ENTRY.get(entry, entry)], characterise(entry)
    assert set(got["tensors"]) == set(want["tensors"]), "the networks' parameters changed"
    assert [sorted(u) for u in got["updates"]] == [sorted(u) for u in want["updates"]]
    same_machine = (fixture["cpu"], fixture["torch"]) == (cpu_model(), torch.__version__)
    if same_machine:
        changed = [key for key, value in got["tensors"].items()
                   if value["sha256"] != want["tensors"][key]["sha256"]]
        assert changed == [], f"not bit-identical: {changed[:5]}"
        assert got["updates"] == want["updates"]
    else:
        # Another CPU's float32 kernels sum in another order; once Adam has stepped, a
        # near-zero gradient may step the other way (2 x the learning rate apart), so only the
        # first update's metrics, from the seeded weights, are compared, and closely.
        for key, value in want["updates"][0].items():
            assert np.isclose(got["updates"][0][key], value, rtol=1e-4, atol=1e-6), key
