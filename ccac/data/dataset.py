"""The project's dataset: one Parquet file per dataset, one row per transition.

Columns (fixed-size lists hold the vectors, so loading is a reshape, not an object detour):

    episode, step                      int32   episode id (0..E-1, contiguous rows) and step index
    observation, next_observation      float32[obs_dim]
    action                             float32[act_dim]
    reward, cost                       float32
    terminal, timeout                  bool    an episode ends where either is set
    kappa, next_kappa                  float32 cost-to-go before / after the step (docs/reference/data.md)

The file's schema metadata holds ``ccac`` = JSON with the task, the dimensions and provenance.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ccac.io import atomic_path
from ccac.tasks import UnknownTaskError, get_task

FORMAT_VERSION = 1
METADATA_KEY = b"ccac"
VECTOR_COLUMNS = ("observation", "next_observation", "action")
SCALAR_COLUMNS = {
    "episode": np.int32,
    "step": np.int32,
    "reward": np.float32,
    "cost": np.float32,
    "terminal": np.bool_,
    "timeout": np.bool_,
    "kappa": np.float32,
    "next_kappa": np.float32,
}


class DatasetError(ValueError):
    """A dataset file or array is malformed; the message names the file and the field."""


# ---------------------------------------------------------------------------------------------
# Kappa labels and episode structure


def episode_ends(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Indices of the last transition of every episode (where terminal OR timeout is set)."""
    return np.flatnonzero(np.logical_or(terminals, timeouts))


def episode_ids_from_ends(n: int, ends: np.ndarray) -> np.ndarray:
    """Episode id per transition, given the last index of every episode (the last must be n-1)."""
    ids = np.zeros(n, dtype=np.int32)
    if n:
        starts = ends[:-1] + 1
        ids[starts] = 1
        ids = np.cumsum(ids, dtype=np.int32)
    return ids


def step_indices(episode: np.ndarray) -> np.ndarray:
    """Step index within the episode for every transition (episodes in contiguous rows)."""
    n = len(episode)
    if n == 0:
        return np.zeros(0, dtype=np.int32)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, n])
    return (np.arange(n) - np.repeat(starts, lengths)).astype(np.int32)


def discounted_to_go(values: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """sum_{t' >= t} gamma^(t' - t) v_t' within each episode (float64), for every row."""
    values = np.asarray(values, dtype=np.float64)
    out = np.empty_like(values)
    running = 0.0
    for t in range(len(values) - 1, -1, -1):
        if t == len(values) - 1 or episode[t + 1] != episode[t]:
            running = 0.0
        running = values[t] + gamma * running
        out[t] = running
    return out


def kappa_labels(costs: np.ndarray, episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost-to-go before and after each step: kappa_t = sum_{t' >= t} c_t', next = kappa_t - c_t.

    Computed in float64 as a reverse cumulative sum within each episode, so the label of the
    first step is exactly the episode's cost return and the label after the last step is 0.
    """
    costs = np.asarray(costs, dtype=np.float64)
    n = len(costs)
    if n == 0:
        empty = np.zeros(0, dtype=np.float32)
        return empty, empty.copy()
    suffix = np.r_[np.cumsum(costs[::-1])[::-1], 0.0]  # sum over t' >= t, across episodes
    is_last = np.r_[episode[1:] != episode[:-1], True]
    # Remove what the later episodes contribute: the suffix sum just past this episode's end.
    later_episodes = suffix[np.flatnonzero(is_last) + 1]
    episode_index = np.cumsum(np.r_[False, is_last[:-1]])
    kappa = suffix[:-1] - later_episodes[episode_index]
    next_kappa = kappa - costs
    next_kappa[is_last] = 0.0
    return kappa.astype(np.float32), next_kappa.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The in-memory dataset


@dataclass
class Dataset:
    """Transitions of whole episodes, in contiguous rows, as numpy arrays."""

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    kappa: np.ndarray
    next_kappa: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_transitions(cls, observations, next_observations, actions, rewards, costs,
                         terminals, timeouts, metadata: dict[str, Any]) -> "Dataset":
        """Build a dataset from flat arrays of back-to-back episodes; derives ids and kappa."""
        terminals = np.asarray(terminals).astype(bool)
        timeouts = np.asarray(timeouts).astype(bool)
        n = len(terminals)
        ends = episode_ends(terminals, timeouts)
        if n and (len(ends) == 0 or ends[-1] != n - 1):
            raise DatasetError("the last episode has neither a terminal nor a timeout flag")
        episode = episode_ids_from_ends(n, ends)
        costs = np.asarray(costs, dtype=np.float32)
        kappa, next_kappa = kappa_labels(costs, episode)
        return cls(
            observations=np.asarray(observations, dtype=np.float32),
            next_observations=np.asarray(next_observations, dtype=np.float32),
            actions=np.asarray(actions, dtype=np.float32),
            rewards=np.asarray(rewards, dtype=np.float32),
            costs=costs,
            terminals=terminals,
            timeouts=timeouts,
            episode=episode,
            step=step_indices(episode),
            kappa=kappa,
            next_kappa=next_kappa,
            metadata=dict(metadata),
        )

    def same_transitions(self, other: "Dataset") -> bool:
        """Whether both hold the same transitions, row for row (metadata aside)."""
        return self is other or all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name))
            for f in fields(self) if f.name != "metadata")

    # -- sizes ----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def task(self) -> str:
        return self.metadata["task"]

    @property
    def n_episodes(self) -> int:
        return int(self.episode[-1]) + 1 if len(self) else 0

    @property
    def dones(self) -> np.ndarray:
        return np.logical_or(self.terminals, self.timeouts)

    # -- per-episode views ----------------------------------------------------------------------
    def episode_starts(self) -> np.ndarray:
        return np.flatnonzero(self.step == 0)

    def episode_returns(self) -> tuple[np.ndarray, np.ndarray]:
        """(reward return, cost return) of every episode, in episode-id order (float64)."""
        starts = self.episode_starts()
        rewards = np.add.reduceat(self.rewards.astype(np.float64), starts) if len(self) else np.zeros(0)
        costs = np.add.reduceat(self.costs.astype(np.float64), starts) if len(self) else np.zeros(0)
        return rewards, costs

    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.r_[self.episode_starts(), len(self)])

    def select_episodes(self, keep: np.ndarray, note: dict[str, Any] | None = None) -> "Dataset":
        """A new dataset holding the episodes where ``keep`` (one bool per episode) is true.

        Episode ids are renumbered 0..K-1; kappa labels are per episode, so they carry over.
        ``note`` is appended to the metadata's ``filters`` list (provenance of the selection).
        """
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_episodes,):
            raise ValueError(f"keep mask has shape {keep.shape}, expected ({self.n_episodes},)")
        rows = keep[self.episode]
        kept_ids = np.cumsum(keep) - 1
        metadata = json.loads(json.dumps(self.metadata))
        if note is not None:
            metadata.setdefault("filters", []).append(note)
        arrays = {name: getattr(self, name)[rows] for name in ARRAY_FIELDS}
        arrays["episode"] = kept_ids[arrays["episode"]].astype(np.int32)
        return Dataset(**arrays, metadata=metadata)

    def with_metadata(self, **updates: Any) -> "Dataset":
        return replace(self, metadata={**self.metadata, **updates})


# The per-transition arrays, in the dataclass's order (every field but metadata).
ARRAY_FIELDS = tuple(f.name for f in fields(Dataset) if f.name != "metadata")


def concatenate(parts: list[Dataset], names: list[str]) -> Dataset:
    """The episodes of several datasets of one task, back to back, in the order given.

    DSRL joined several online runs per task before its final grid filter (docs/reference/data.md); this is
    that join. ``names`` (one per part, usually its file) label the parts in errors and in the
    provenance, which keeps every part's own ``source`` and ``filters``. The parts share a task,
    hence its dimensions; ``save`` validates the result.
    """
    if not parts or len(parts) != len(names):
        raise ValueError(f"need one name per part, got {len(parts)} parts and {len(names)} names")
    first = parts[0]
    for part, name in zip(parts[1:], names[1:]):
        if part.task != first.task:
            raise _fail(name, "metadata.task", f"is {part.task!r}, but {names[0]} is {first.task!r}")
    offsets = np.cumsum([0] + [part.n_episodes for part in parts[:-1]])
    arrays = {name: np.concatenate([getattr(part, name) for part in parts])
              for name in ARRAY_FIELDS if name != "episode"}
    arrays["episode"] = np.concatenate([part.episode + offset
                                        for part, offset in zip(parts, offsets)]).astype(np.int32)
    provenance = [{"name": name, **{key: part.metadata[key] for key in ("source", "filters")
                                    if key in part.metadata}}
                  for part, name in zip(parts, names)]
    return Dataset(**arrays,
                   metadata={"task": first.task, "obs_dim": first.obs_dim,
                             "act_dim": first.act_dim,
                             "source": {"kind": "concatenation", "parts": provenance}})


# ---------------------------------------------------------------------------------------------
# Validation


def _fail(source: str, column: str, problem: str) -> DatasetError:
    return DatasetError(f"{source}: field '{column}': {problem}")


def validate(data: Dataset, source: str = "<dataset>") -> None:
    """Check shapes, dtypes, finiteness and episode structure; raise DatasetError naming the field."""
    n = len(data.rewards)
    meta = data.metadata
    for key in ("task", "obs_dim", "act_dim"):
        if key not in meta:
            raise _fail(source, f"metadata.{key}", "missing")
    try:
        task = get_task(meta["task"])
    except UnknownTaskError as err:
        raise _fail(source, "metadata.task", str(err)) from None
    expected_dims = {"observation": meta["obs_dim"], "next_observation": meta["obs_dim"],
                     "action": meta["act_dim"]}
    if meta["obs_dim"] != task.obs_dim or meta["act_dim"] != task.act_dim:
        raise _fail(source, "metadata.obs_dim/act_dim",
                    f"({meta['obs_dim']}, {meta['act_dim']}) do not match task {task.name} "
                    f"({task.obs_dim}, {task.act_dim})")
    arrays = {
        "observation": data.observations, "next_observation": data.next_observations,
        "action": data.actions, "reward": data.rewards, "cost": data.costs,
        "terminal": data.terminals, "timeout": data.timeouts, "episode": data.episode,
        "step": data.step, "kappa": data.kappa, "next_kappa": data.next_kappa,
    }
    for column, array in arrays.items():
        if len(array) != n:
            raise _fail(source, column, f"has {len(array)} rows, expected {n}")
        if column in expected_dims:
            if array.ndim != 2 or array.shape[1] != expected_dims[column]:
                raise _fail(source, column,
                            f"has shape {array.shape}, expected (N, {expected_dims[column]})")
        elif array.ndim != 1:
            raise _fail(source, column, f"has shape {array.shape}, expected (N,)")
        if array.dtype.kind == "f":
            bad = ~np.isfinite(array)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise _fail(source, column, f"{int(bad.sum())} NaN/inf value(s), first at row {row}")
    if n == 0:
        raise _fail(source, "episode", "the dataset holds no transitions")
    if np.any(np.abs(data.actions) > 1.0 + 1e-5):
        raise _fail(source, "action", "values outside the action bounds [-1, 1]")
    if np.any(data.costs < 0):
        raise _fail(source, "cost", "negative costs")
    ends = episode_ends(data.terminals, data.timeouts)
    if len(ends) == 0 or ends[-1] != n - 1:
        raise _fail(source, "terminal/timeout", "the last episode has neither flag set")
    if not np.array_equal(data.episode, episode_ids_from_ends(n, ends)):
        raise _fail(source, "episode",
                    "ids must be 0..E-1 in contiguous rows, changing right after each "
                    "terminal or timeout")
    if not np.array_equal(data.step, step_indices(data.episode)):
        raise _fail(source, "step", "must count 0, 1, ... within each episode")
    kappa, next_kappa = kappa_labels(data.costs, data.episode)
    tolerance = 1e-3 * np.maximum(1.0, np.abs(kappa))
    if np.any(np.abs(data.kappa - kappa) > tolerance):
        raise _fail(source, "kappa", "does not equal the cost-to-go of its episode")
    if np.any(np.abs(data.next_kappa - next_kappa) > tolerance):
        raise _fail(source, "next_kappa", "does not equal kappa minus the step's cost")


# ---------------------------------------------------------------------------------------------
# Files


def _vector_array(values: np.ndarray) -> pa.FixedSizeListArray:
    values = np.ascontiguousarray(values, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def to_table(data: Dataset) -> pa.Table:
    columns = {
        "episode": data.episode, "step": data.step,
        "observation": _vector_array(data.observations),
        "next_observation": _vector_array(data.next_observations),
        "action": _vector_array(data.actions),
        "reward": data.rewards, "cost": data.costs,
        "terminal": data.terminals, "timeout": data.timeouts,
        "kappa": data.kappa, "next_kappa": data.next_kappa,
    }
    arrays = {
        name: value if isinstance(value, pa.Array)
        else pa.array(np.asarray(value, dtype=SCALAR_COLUMNS[name]))
        for name, value in columns.items()
    }
    metadata = {**data.metadata, "format_version": FORMAT_VERSION,
                "obs_dim": data.obs_dim, "act_dim": data.act_dim}
    table = pa.table(arrays)
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(metadata).encode()})


def save(data: Dataset, path: str | os.PathLike) -> None:
    """Validate, then write atomically (a failed write leaves no file at ``path``)."""
    validate(data, str(path))
    table = to_table(data)
    with atomic_path(path, ".parquet") as tmp:
        # Page checksums: a flipped byte in a page fails the read instead of changing values.
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)


def load(path: str | os.PathLike, validate_data: bool = True) -> Dataset:
    source = str(path)
    if not Path(path).is_file():
        raise DatasetError(f"{source}: no such file")
    try:
        table = pq.read_table(path, page_checksum_verification=True)
    except (pa.ArrowInvalid, OSError) as err:
        raise DatasetError(f"{source}: not a readable Parquet file ({err})") from None
    raw_meta = (table.schema.metadata or {}).get(METADATA_KEY)
    if raw_meta is None:
        raise _fail(source, "metadata.ccac", "missing (not a ccac dataset)")
    try:
        metadata = json.loads(raw_meta)
    except json.JSONDecodeError as err:
        raise _fail(source, "metadata.ccac", f"not valid JSON ({err})") from None
    if not isinstance(metadata, dict):
        raise _fail(source, "metadata.ccac", "is not a JSON object")
    for key in ("task", "obs_dim", "act_dim"):
        if key not in metadata:
            raise _fail(source, f"metadata.{key}", "missing")
    missing = [c for c in (*SCALAR_COLUMNS, *VECTOR_COLUMNS) if c not in table.column_names]
    if missing:
        raise _fail(source, missing[0], "missing column")
    dims = {"observation": metadata["obs_dim"], "next_observation": metadata["obs_dim"],
            "action": metadata["act_dim"]}
    arrays: dict[str, np.ndarray] = {}
    for column, dim in dims.items():
        chunked = table.column(column).combine_chunks()
        if not pa.types.is_fixed_size_list(chunked.type):
            raise _fail(source, column, f"type {chunked.type} is not a fixed-size list")
        if chunked.type.list_size != dim:
            raise _fail(source, column,
                        f"vectors have {chunked.type.list_size} entries, metadata says {dim}")
        if chunked.null_count:
            raise _fail(source, column, "null values")
        if not pa.types.is_floating(chunked.type.value_type):
            raise _fail(source, column, f"values of type {chunked.type.value_type} are not floats")
        # A copy, so loaded arrays are writable (arrow buffers are read-only).
        arrays[column] = np.array(chunked.flatten().to_numpy(zero_copy_only=False),
                                  dtype=np.float32).reshape(-1, dim)
    for column, dtype in SCALAR_COLUMNS.items():
        chunked = table.column(column).combine_chunks()
        if chunked.null_count:
            raise _fail(source, column, "null values")
        expected_kind = {np.bool_: pa.types.is_boolean, np.int32: pa.types.is_integer,
                         np.float32: pa.types.is_floating}[dtype]
        if not expected_kind(chunked.type):
            raise _fail(source, column, f"type {chunked.type} is not {np.dtype(dtype).name}")
        arrays[column] = np.array(chunked.to_numpy(zero_copy_only=False), dtype=dtype)
    data = Dataset(
        observations=arrays["observation"], next_observations=arrays["next_observation"],
        actions=arrays["action"], rewards=arrays["reward"], costs=arrays["cost"],
        terminals=arrays["terminal"], timeouts=arrays["timeout"], episode=arrays["episode"],
        step=arrays["step"], kappa=arrays["kappa"], next_kappa=arrays["next_kappa"],
        metadata=metadata,
    )
    if validate_data:
        validate(data, source)
    return data
