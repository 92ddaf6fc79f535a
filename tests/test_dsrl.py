"""DSRL HDF5 import and export, on small synthetic files shaped like DSRL's (BallRun: 7 / 2)."""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest

from ccac import cli
from ccac.data import dataset, dsrl
from ccac.data.dataset import DatasetError
from ccac.tasks import UnknownTaskError, get_task

OBS_DIM, ACT_DIM = 7, 2
# Three episodes: 4 steps ending in a timeout, 2 steps ending early in a terminal, 3 steps
# ending in a timeout. Per-step costs and their hand-computed cost-to-go labels:
COSTS = [0, 1, 1, 0, 1, 1, 0, 0, 1]
KAPPA = [2, 2, 1, 0, 2, 1, 1, 1, 1]
NEXT_KAPPA = [2, 1, 0, 0, 1, 0, 1, 1, 0]
TERMINALS = [0, 0, 0, 0, 0, 1, 0, 0, 0]
TIMEOUTS = [0, 0, 0, 1, 0, 0, 0, 0, 1]


def synthetic_arrays(float_dtype=np.float64, flag_dtype=bool, seed=0) -> dict[str, np.ndarray]:
    """The keys of a DSRL file for the three episodes above, in the requested dtypes."""
    rng = np.random.default_rng(seed)
    n = len(COSTS)
    observations = rng.normal(size=(n, OBS_DIM))
    return {
        "observations": observations.astype(float_dtype),
        "next_observations": (observations + 0.5).astype(float_dtype),
        "actions": rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(float_dtype),
        "rewards": np.linspace(0.0, 4.0, n).astype(float_dtype),
        "costs": np.array(COSTS, dtype=float_dtype),
        "terminals": np.array(TERMINALS).astype(flag_dtype),
        "timeouts": np.array(TIMEOUTS).astype(flag_dtype),
    }


def write_h5(path, arrays: dict[str, np.ndarray]):
    with h5py.File(path, "w") as h5:
        for key, values in arrays.items():
            h5.create_dataset(key, data=values)
    return path


def assert_same_transitions(a: dataset.Dataset, b: dataset.Dataset) -> None:
    for name in ("observations", "next_observations", "actions", "rewards", "costs",
                 "terminals", "timeouts", "episode", "step", "kappa", "next_kappa"):
        left, right = getattr(a, name), getattr(b, name)
        assert left.dtype == right.dtype, name
        np.testing.assert_array_equal(left, right, err_msg=name)


# ---------------------------------------------------------------------------------------------
# reading


@pytest.mark.parametrize("float_dtype", [np.float64, np.float32])
@pytest.mark.parametrize("flag_dtype", [bool, np.float32, np.float64, np.uint8])
def test_read_variants(tmp_path, float_dtype, flag_dtype):
    arrays = synthetic_arrays(float_dtype, flag_dtype)
    path = write_h5(tmp_path / "SafetyBallRun-v0-2-3.hdf5", arrays)
    data = dsrl.read_dsrl(path, "BallRun")

    assert len(data) == 9 and data.n_episodes == 3
    np.testing.assert_array_equal(data.episode, [0, 0, 0, 0, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(data.step, [0, 1, 2, 3, 0, 1, 0, 1, 2])
    np.testing.assert_array_equal(data.kappa, KAPPA)
    np.testing.assert_array_equal(data.next_kappa, NEXT_KAPPA)
    np.testing.assert_array_equal(data.terminals, np.array(TERMINALS, dtype=bool))
    np.testing.assert_array_equal(data.timeouts, np.array(TIMEOUTS, dtype=bool))
    assert data.observations.dtype == np.float32 and data.observations.shape == (9, OBS_DIM)
    assert data.actions.dtype == np.float32 and data.actions.shape == (9, ACT_DIM)
    assert data.terminals.dtype == np.bool_ and data.timeouts.dtype == np.bool_
    np.testing.assert_array_equal(data.observations, arrays["observations"].astype(np.float32))
    np.testing.assert_array_equal(data.rewards, arrays["rewards"].astype(np.float32))
    assert data.metadata == {"task": "BallRun", "obs_dim": OBS_DIM, "act_dim": ACT_DIM,
                             "source": {"kind": "dsrl", "file": "SafetyBallRun-v0-2-3.hdf5"}}
    _, cost_returns = data.episode_returns()
    np.testing.assert_array_equal(cost_returns, [2, 2, 1])


def test_read_trailing_unfinished_episode_is_dropped(tmp_path):
    arrays = synthetic_arrays()
    extra = {key: values[:2] for key, values in arrays.items()}
    extra["terminals"] = np.zeros(2, dtype=bool)
    extra["timeouts"] = np.zeros(2, dtype=bool)
    padded = {key: np.concatenate([arrays[key], extra[key]]) for key in arrays}
    path = write_h5(tmp_path / "cut.hdf5", padded)
    with pytest.warns(UserWarning, match="dropped 2 transitions"):
        data = dsrl.read_dsrl(path, "BallRun")
    assert len(data) == 9 and data.n_episodes == 3
    np.testing.assert_array_equal(data.kappa, KAPPA)
    assert data.metadata["source"]["dropped_transitions"] == 2


def test_read_complete_file_does_not_warn(tmp_path):
    path = write_h5(tmp_path / "ok.hdf5", synthetic_arrays())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dsrl.read_dsrl(path, "BallRun")


def test_read_terminal_and_timeout_on_the_same_step_end_one_episode(tmp_path):
    arrays = synthetic_arrays()
    arrays["terminals"][3] = True  # step 3 already has a timeout
    data = dsrl.read_dsrl(write_h5(tmp_path / "both.hdf5", arrays), "BallRun")
    assert data.n_episodes == 3
    np.testing.assert_array_equal(data.kappa, KAPPA)


def test_read_accepts_column_vectors_for_per_step_keys(tmp_path):
    arrays = synthetic_arrays()
    arrays["rewards"] = arrays["rewards"][:, None]
    arrays["costs"] = arrays["costs"][:, None]
    data = dsrl.read_dsrl(write_h5(tmp_path / "col.hdf5", arrays), "BallRun")
    np.testing.assert_array_equal(data.kappa, KAPPA)


def test_read_ignores_extra_keys(tmp_path):
    arrays = synthetic_arrays()
    path = write_h5(tmp_path / "extra.hdf5", arrays)
    with h5py.File(path, "a") as h5:
        h5.create_dataset("infos/goal", data=np.zeros(9))
    assert len(dsrl.read_dsrl(path, "BallRun")) == 9


def _break(arrays: dict[str, np.ndarray], problem: str) -> str:
    """Corrupt ``arrays`` in place; return the key the error message must name."""
    if problem == "missing key":
        del arrays["costs"]
        return "costs"
    if problem == "wrong obs dim":
        arrays["observations"] = arrays["observations"][:, :6]
        return "observations"
    if problem == "wrong act dim":
        arrays["actions"] = np.zeros((9, 3))
        return "actions"
    if problem == "NaN":
        arrays["rewards"][5] = np.nan
        return "rewards"
    if problem == "inf":
        arrays["next_observations"][2, 1] = np.inf
        return "next_observations"
    if problem == "length mismatch":
        arrays["costs"] = arrays["costs"][:-1]
        return "costs"
    if problem == "non-binary flag":
        arrays["timeouts"] = arrays["timeouts"].astype(np.float64)
        arrays["timeouts"][1] = 0.5
        return "timeouts"
    if problem == "no episode ends":
        arrays["terminals"][:] = False
        arrays["timeouts"][:] = False
        return "terminals/timeouts"
    if problem == "action out of bounds":
        arrays["actions"][0, 0] = 1.5
        return "action"
    raise AssertionError(problem)


PROBLEMS = ["missing key", "wrong obs dim", "wrong act dim", "NaN", "inf", "length mismatch",
            "non-binary flag", "no episode ends", "action out of bounds"]


@pytest.mark.parametrize("problem", PROBLEMS)
def test_read_errors_name_file_and_field(tmp_path, problem):
    arrays = synthetic_arrays()
    key = _break(arrays, problem)
    path = write_h5(tmp_path / "bad.hdf5", arrays)
    with pytest.raises(DatasetError) as err:
        dsrl.read_dsrl(path, "BallRun")
    assert str(err.value).startswith(f"{path}: field '{key}'"), str(err.value)


def test_read_missing_key_message(tmp_path):
    arrays = synthetic_arrays()
    del arrays["costs"]
    path = write_h5(tmp_path / "x.hdf5", arrays)
    with pytest.raises(DatasetError, match=r"x\.hdf5: field 'costs': missing key"):
        dsrl.read_dsrl(path, "BallRun")


def test_read_not_hdf5_missing_file_and_unknown_task(tmp_path):
    text = tmp_path / "notes.hdf5"
    text.write_text("this is not HDF5")
    with pytest.raises(DatasetError, match="notes.hdf5: not a readable HDF5 file"):
        dsrl.read_dsrl(text, "BallRun")
    with pytest.raises(DatasetError, match="no such file"):
        dsrl.read_dsrl(tmp_path / "absent.hdf5", "BallRun")
    good = write_h5(tmp_path / "ok.hdf5", synthetic_arrays())
    with pytest.raises(UnknownTaskError, match="NoSuchTask"):
        dsrl.read_dsrl(good, "NoSuchTask")


def test_read_with_wrong_task_dimensions(tmp_path):
    # A BallRun file read as DroneRun (obs 17, act 4) is caught by the dimension check.
    path = write_h5(tmp_path / "ball.hdf5", synthetic_arrays())
    with pytest.raises(DatasetError, match="field 'observations'.*DroneRun"):
        dsrl.read_dsrl(path, "DroneRun")


# ---------------------------------------------------------------------------------------------
# writing


def test_round_trip_import_export_import(tmp_path):
    first = dsrl.read_dsrl(write_h5(tmp_path / "in.hdf5", synthetic_arrays()), "BallRun")
    parquet = tmp_path / "data.parquet"
    dataset.save(first, parquet)
    exported = dsrl.write_dsrl(dataset.load(parquet), tmp_path / "out.hdf5")
    assert exported == tmp_path / "out.hdf5"
    second = dsrl.read_dsrl(exported, "BallRun")
    assert_same_transitions(first, second)
    np.testing.assert_array_equal(second.kappa, KAPPA)
    assert second.metadata["source"] == {"kind": "dsrl", "file": "out.hdf5"}


def test_round_trip_keeps_early_termination(tmp_path, make_dataset):
    original = make_dataset([[0, 1, 1], [1], [0.5, 0.25]], terminated=[True, False, True])
    second = dsrl.read_dsrl(dsrl.write_dsrl(original, tmp_path / "x.hdf5"), "BallRun")
    assert_same_transitions(original, second)
    np.testing.assert_array_equal(second.terminals, [0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(second.timeouts, [0, 0, 0, 1, 0, 0])


def test_exported_file_layout(tmp_path, make_dataset):
    data = make_dataset([[0, 1], [1, 1, 0]], terminated=[True, False])
    path = dsrl.write_dsrl(data, tmp_path / "out.hdf5")
    with h5py.File(path, "r") as h5:
        assert set(h5.keys()) == {"observations", "next_observations", "actions", "rewards",
                                  "costs", "terminals", "timeouts"}
        for key in ("observations", "next_observations", "actions", "rewards", "costs"):
            assert h5[key].dtype == np.float32, key
        for key in ("terminals", "timeouts"):
            assert h5[key].dtype == np.bool_, key
        for key in h5.keys():
            assert h5[key].compression == "gzip", key
        assert h5["observations"].shape == (5, OBS_DIM)
        assert h5["actions"].shape == (5, ACT_DIM)
        assert h5["rewards"].shape == (5,)
        np.testing.assert_array_equal(h5["costs"][:], [0, 1, 1, 1, 0])
        np.testing.assert_array_equal(h5["terminals"][:], [0, 1, 0, 0, 0])
        np.testing.assert_array_equal(h5["timeouts"][:], [0, 0, 0, 0, 1])
    assert [p.name for p in tmp_path.iterdir()] == ["out.hdf5"]  # no temp file left


def test_directory_output_uses_dsrl_file_name(tmp_path, make_dataset):
    # Cost returns 1.75 and 2.25: Cmax = ceil(2.25) = 3, ntraj = 2.
    data = make_dataset([[0.5, 1.25], [2.25]])
    out_dir = tmp_path / "exports"
    out_dir.mkdir()
    path = dsrl.write_dsrl(data, out_dir)
    assert path == out_dir / "SafetyBallRun-v0-3-2.hdf5" and path.is_file()

    # A trailing slash names a directory even before it exists; integer returns are not bumped.
    data = make_dataset([[1, 1, 0], [0, 1], [1]])
    path = dsrl.write_dsrl(data, f"{tmp_path}/new/")
    assert path == tmp_path / "new" / "SafetyBallRun-v0-2-3.hdf5" and path.is_file()


def test_failed_export_leaves_no_file(tmp_path, make_dataset, monkeypatch):
    data = make_dataset([[0, 1], [1]])
    data.rewards[1] = np.nan
    with pytest.raises(DatasetError, match="field 'reward'"):
        dsrl.write_dsrl(data, tmp_path / "out.hdf5")
    assert list(tmp_path.iterdir()) == []

    def broken(self, *args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(h5py.Group, "create_dataset", broken)
    with pytest.raises(OSError, match="disk full"):
        dsrl.write_dsrl(make_dataset([[0, 1], [1]]), tmp_path / "out.hdf5")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# command line


def test_cli_import_and_export(tmp_path, capsys):
    source = write_h5(tmp_path / "in.hdf5", synthetic_arrays())
    parquet = tmp_path / "data.parquet"
    assert cli.main(["dataset", "import", str(source), str(parquet), "--task", "BallRun"]) == 0
    assert "3 episodes, 9 transitions" in capsys.readouterr().out
    np.testing.assert_array_equal(dataset.load(parquet).kappa, KAPPA)

    out_dir = tmp_path / "exports"
    out_dir.mkdir()
    assert cli.main(["dataset", "export", str(parquet), str(out_dir)]) == 0
    expected = out_dir / "SafetyBallRun-v0-2-3.hdf5"
    assert str(expected) in capsys.readouterr().out
    assert_same_transitions(dsrl.read_dsrl(source, "BallRun"),
                            dsrl.read_dsrl(expected, "BallRun"))


def test_cli_import_malformed_file(tmp_path, capsys):
    arrays = synthetic_arrays()
    del arrays["costs"]
    source = write_h5(tmp_path / "in.hdf5", arrays)
    parquet = tmp_path / "data.parquet"
    assert cli.main(["dataset", "import", str(source), str(parquet), "--task", "BallRun"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "field 'costs': missing key" in err
    assert not parquet.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.hdf5"]


def test_cli_import_unknown_task(tmp_path, capsys):
    source = write_h5(tmp_path / "in.hdf5", synthetic_arrays())
    parquet = tmp_path / "data.parquet"
    assert cli.main(["dataset", "import", str(source), str(parquet), "--task", "Nope"]) == 2
    assert "unknown task 'Nope'" in capsys.readouterr().err
    assert not parquet.exists()


@pytest.mark.parametrize("task", ["HopperVelocity", "HalfCheetahVelocity"])
def test_a_velocity_dataset_round_trips_under_its_dsrl_name(tmp_path, make_dataset, task):
    """A Velocity dataset is written under DSRL's name for it (env id, then its largest cost
    return and its trajectory count), with the robot's widths; export then import gives back
    every array."""
    original = make_dataset([[0, 1, 1], [1, 0]], task=task, terminated=[True, False])
    assert original.obs_dim == get_task(task).obs_dim
    exported = dsrl.write_dsrl(original, tmp_path)
    assert exported.name == f"{get_task(task).env_id}-2-2.hdf5"
    assert_same_transitions(original, dsrl.read_dsrl(exported, task))
    with pytest.raises(DatasetError, match="field 'observations'.*BallRun"):
        dsrl.read_dsrl(exported, "BallRun")
