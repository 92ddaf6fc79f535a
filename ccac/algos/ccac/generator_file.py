"""The generator file (``G.pt``): written by the pre-training stage, read by the policy stage.

It holds the weights, the config, the dimensions, the task, the data path and the state
bounds, so ``load_generator`` rebuilds the generator from the file alone; a reader without the
classes finds the bounds as plain lists. Written atomically (``ccac.io.save_torch``).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import torch

from ccac.algos.ccac.config import GeneratorConfig
from ccac.algos.ccac.generator import Generator, GeneratorError
from ccac.data.dataset import Dataset
from ccac.io import load_weights, save_torch

FORMAT = "ccac-generator"
FORMAT_VERSION = 1


def save_generator(generator: Generator, path: str | Path, data_path: str | Path | None = None,
                   seed: int | None = None, steps: int | None = None,
                   final: dict | None = None) -> None:
    """Write the generator atomically; ``load_generator`` rebuilds it from this file alone."""
    state = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "config": asdict(generator.config),
        "task": generator.task, "obs_dim": generator.obs_dim, "act_dim": generator.act_dim,
        # Also in the state dict's buffers; here as plain lists for a reader without the class.
        "state_min": generator.state_min.cpu().tolist(),
        "state_max": generator.state_max.cpu().tolist(),
        "data": None if data_path is None else str(data_path),
        "data_resolved": None if data_path is None else str(Path(data_path).resolve()),
        "seed": seed, "steps": steps, "final_metrics": final or {}, "torch": str(torch.__version__),
        "weights": {key: value.cpu() for key, value in generator.state_dict().items()},
    }
    save_torch(state, path)


def read_generator_file(path: str | Path) -> dict:
    """The saved dict of a generator file, checked to be one (GeneratorError otherwise)."""
    source = str(path)
    if not Path(path).is_file():
        raise GeneratorError(f"{source}: no such file (train it with `ccac train-generator`)")
    try:
        state = load_weights(path, kind="generator")
    except ValueError as err:
        raise GeneratorError(str(err)) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise GeneratorError(f"{source}: not a generator file (written by `ccac "
                             "train-generator`)")
    if state.get("format_version") != FORMAT_VERSION:
        raise GeneratorError(f"{source}: generator format version {state.get('format_version')}"
                             f", this code reads {FORMAT_VERSION}")
    return state


def check_matches(generator: Generator, data: Dataset, source: str = "<generator>") -> None:
    """Raise GeneratorError unless the generator was trained for the dataset's task and dims."""
    if generator.task is not None and generator.task != data.task:
        raise GeneratorError(f"{source}: trained for task {generator.task}, but the dataset is "
                             f"{data.task}")
    if (generator.obs_dim, generator.act_dim) != (data.obs_dim, data.act_dim):
        raise GeneratorError(
            f"{source}: built for obs/act dims ({generator.obs_dim}, {generator.act_dim}), but "
            f"the dataset has ({data.obs_dim}, {data.act_dim})")


def load_generator(path: str | Path, device: str | torch.device = "cpu",
                   trainable: bool = False, data: Dataset | None = None) -> Generator:
    """Rebuild a saved generator on ``device``.

    Frozen by default (eval mode, no gradients), as the paper uses it; ``trainable=True`` for
    the fine-tune option. With ``data``, check it fits that dataset's task and dimensions.
    """
    state = read_generator_file(path)
    known = {f.name for f in fields(GeneratorConfig)}
    unknown = sorted(set(state["config"]) - known)
    if unknown:
        raise GeneratorError(f"{path}: unknown config settings {', '.join(unknown)}")
    try:
        config = GeneratorConfig(**state["config"])
        generator = Generator(state["obs_dim"], state["act_dim"], torch.tensor(state["state_min"]),
                              torch.tensor(state["state_max"]), config, task=state["task"])
        generator.load_state_dict(state["weights"])
    except (KeyError, RuntimeError, ValueError) as err:
        raise GeneratorError(f"{path}: malformed generator file ({err})") from None
    if data is not None:
        check_matches(generator, data, str(path))
    generator.to(device)
    return generator if trainable else generator.freeze()
