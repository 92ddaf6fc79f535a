"""DSRL's HDF5 dataset files: read them into a ccac ``Dataset`` and write them back out.

A DSRL file holds one flat array per key, episodes back to back (docs/reference/data.md):

    observations, next_observations   (N, obs_dim)   float
    actions                           (N, act_dim)   float in [-1, 1]
    rewards, costs                    (N,)           float
    terminals, timeouts               (N,)           bool on disk, 0/1 floats in older files

An episode ends at every index where terminals OR timeouts is set. DSRL files carry no
cost-to-go labels; kappa is derived from the costs on import and simply not written on export.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import h5py
import numpy as np

from ccac.data.dataset import Dataset, DatasetError, episode_ends, validate
from ccac.io import write_bytes
from ccac.tasks import dsrl_filename, get_task

VECTOR_KEYS = ("observations", "next_observations", "actions")
FLOAT_KEYS = ("rewards", "costs")
FLAG_KEYS = ("terminals", "timeouts")
DSRL_KEYS = (*VECTOR_KEYS, *FLOAT_KEYS, *FLAG_KEYS)


def _fail(source: str, key: str, problem: str) -> DatasetError:
    return DatasetError(f"{source}: field '{key}': {problem}")


# ---------------------------------------------------------------------------------------------
# Reading


def _read_key(h5: h5py.File, key: str, source: str) -> np.ndarray:
    if key not in h5:
        raise _fail(source, key, "missing key")
    node = h5[key]
    if not isinstance(node, h5py.Dataset):
        raise _fail(source, key, "is a group, not an array")
    return np.asarray(node[()])


def _as_float32(values: np.ndarray, key: str, source: str) -> np.ndarray:
    if values.dtype.kind not in "fiu":
        raise _fail(source, key, f"dtype {values.dtype} is not numeric")
    converted = values.astype(np.float32)
    # Checked after the conversion so float64 values beyond float32's range count as inf too.
    bad = ~np.isfinite(converted)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise _fail(source, key, f"{int(bad.sum())} NaN/inf value(s), first at row {row}")
    return converted


def _as_flags(values: np.ndarray, key: str, source: str) -> np.ndarray:
    if values.dtype.kind == "b":
        return values.astype(bool)
    if values.dtype.kind not in "fiu":
        raise _fail(source, key, f"dtype {values.dtype} is neither bool nor numeric")
    # A plain astype(bool) would turn 0.5 or NaN into True and hide a corrupt file.
    not_binary = ~np.isin(values, (0, 1))
    if not_binary.any():
        row = int(np.argwhere(not_binary)[0][0])
        raise _fail(source, key, f"values other than 0/1, first at row {row} ({values[row]!r})")
    return values.astype(bool)


def _per_step(values: np.ndarray, key: str, source: str) -> np.ndarray:
    # Some D4RL-style writers store per-step scalars as (N, 1); DSRL's loader accepts both.
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.ndim != 1:
        raise _fail(source, key, f"has shape {values.shape}, expected (N,)")
    return values


def read_dsrl(path: str | os.PathLike, task_name: str) -> Dataset:
    """Read a DSRL ``.hdf5`` file as a validated ccac dataset of task ``task_name``.

    A trailing episode with neither a terminal nor a timeout flag (a collection cut short) is
    dropped with a warning; every other defect raises ``DatasetError`` naming the file and key.
    Raises ``UnknownTaskError`` for a task name that is not in the task table.
    """
    task = get_task(task_name)
    source = str(path)
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{source}: no such file")
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{source}: not a readable HDF5 file ({err})") from None
    with h5:
        raw = {key: _read_key(h5, key, source) for key in DSRL_KEYS}

    expected_width = {"observations": task.obs_dim, "next_observations": task.obs_dim,
                      "actions": task.act_dim}
    arrays: dict[str, np.ndarray] = {}
    for key, width in expected_width.items():
        values = raw[key]
        if values.ndim != 2 or values.shape[1] != width:
            raise _fail(source, key, f"has shape {values.shape}, task {task.name} expects "
                        f"(N, {width})")
        arrays[key] = values
    for key in (*FLOAT_KEYS, *FLAG_KEYS):
        arrays[key] = _per_step(raw[key], key, source)

    n = len(arrays["observations"])
    for key, values in arrays.items():
        if len(values) != n:
            raise _fail(source, key, f"has {len(values)} rows, 'observations' has {n}")

    for key in (*VECTOR_KEYS, *FLOAT_KEYS):
        arrays[key] = _as_float32(arrays[key], key, source)
    for key in FLAG_KEYS:
        arrays[key] = _as_flags(arrays[key], key, source)

    ends = episode_ends(arrays["terminals"], arrays["timeouts"])
    if len(ends) == 0:
        raise _fail(source, "terminals/timeouts",
                    f"no transition among {n} has either flag set, so no episode is complete")
    kept = int(ends[-1]) + 1
    dropped = n - kept
    if dropped:
        warnings.warn(f"{source}: dropped {dropped} transitions of a trailing episode that has "
                      "neither a terminal nor a timeout flag", UserWarning, stacklevel=2)
        arrays = {key: values[:kept] for key, values in arrays.items()}

    file_source: dict[str, object] = {"kind": "dsrl", "file": path.name}
    if dropped:
        file_source["dropped_transitions"] = dropped
    metadata = {"task": task.name, "obs_dim": task.obs_dim, "act_dim": task.act_dim,
                "source": file_source}
    data = Dataset.from_transitions(
        observations=arrays["observations"], next_observations=arrays["next_observations"],
        actions=arrays["actions"], rewards=arrays["rewards"], costs=arrays["costs"],
        terminals=arrays["terminals"], timeouts=arrays["timeouts"], metadata=metadata)
    validate(data, source)
    return data


# ---------------------------------------------------------------------------------------------
# Writing


def _wants_directory(out: str | os.PathLike) -> bool:
    text = os.fspath(out)
    return Path(out).is_dir() or text.endswith(("/", os.sep))


def dsrl_name_for(data: Dataset) -> str:
    """DSRL's file name for this dataset: ``<EnvId>-<Cmax>-<ntraj>.hdf5``.

    Cmax is the ceiling of the largest episode cost return. Costs are summed from float32
    values, so the return is rounded first: 2.0000001 must give 2, not 3.
    """
    _, cost_returns = data.episode_returns()
    cost_max = math.ceil(round(float(cost_returns.max()), 6)) if len(cost_returns) else 0
    return dsrl_filename(get_task(data.task).env_id, cost_max, data.n_episodes)


def dsrl_arrays(data: Dataset) -> dict[str, np.ndarray]:
    """``data``'s arrays under DSRL's keys and dtypes (float32 values, bool flags): what a DSRL
    file holds and what OSRL's scripts are given."""
    return {
        "observations": data.observations.astype(np.float32, copy=False),
        "next_observations": data.next_observations.astype(np.float32, copy=False),
        "actions": data.actions.astype(np.float32, copy=False),
        "rewards": data.rewards.astype(np.float32, copy=False),
        "costs": data.costs.astype(np.float32, copy=False),
        "terminals": data.terminals.astype(bool, copy=False),
        "timeouts": data.timeouts.astype(bool, copy=False),
    }


def write_dsrl(data: Dataset, out: str | os.PathLike) -> Path:
    """Write ``data`` as a DSRL ``.hdf5`` file; return the path written.

    ``out`` is the file to write, or a directory (existing, or named with a trailing slash) in
    which the file gets DSRL's name. The write is atomic: a failure leaves no file at the path.
    """
    validate(data)
    path = Path(out) / dsrl_name_for(data) if _wants_directory(out) else Path(out)
    arrays = dsrl_arrays(data)
    # Built in memory (HDF5's core driver) and written from Python: HDF5 writing to a full
    # disk itself crashes the process (ccac.io).
    with h5py.File(path.name, "w", driver="core", backing_store=False) as h5:
        for key, values in arrays.items():
            h5.create_dataset(key, data=values, compression="gzip")
        h5.flush()
        image = h5.id.get_file_image()
    write_bytes(path, image)
    return path
