"""The Parquet dataset: kappa labels, episode structure, selection, save/load and validation."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ccac.data import dataset
from ccac.data.dataset import Dataset, DatasetError, kappa_labels

# Three episodes: a normal one, an early-terminated two-step one and a single step.
COSTS = [[1.0, 0.0, 2.0], [1.0, 1.0], [3.0]]
REWARDS = [[1.0, 2.0, 3.0], [0.5, 0.5], [10.0]]


@pytest.fixture
def three_episodes(make_dataset) -> Dataset:
    return make_dataset(COSTS, rewards=REWARDS, terminated=[False, True, False])


# ---------------------------------------------------------------------------------------------
# kappa labels and episode structure


def test_kappa_labels_hand_computed():
    costs = np.array([1, 0, 2, 1, 1, 3], dtype=np.float32)
    episode = np.array([0, 0, 0, 1, 1, 2])
    kappa, next_kappa = kappa_labels(costs, episode)
    # Episode 0: 3, 2, 2 before the steps, 2, 2, 0 after; episode 1: 2, 1 / 1, 0; episode 2: 3 / 0.
    np.testing.assert_array_equal(kappa, [3, 2, 2, 2, 1, 3])
    np.testing.assert_array_equal(next_kappa, [2, 2, 0, 1, 0, 0])
    assert kappa.dtype == np.float32 and next_kappa.dtype == np.float32


def test_kappa_labels_fractional_costs_and_single_episode():
    kappa, next_kappa = kappa_labels(np.array([0.5, 0.25, 0.0, 1.0]), np.zeros(4, dtype=int))
    np.testing.assert_allclose(kappa, [1.75, 1.25, 1.0, 1.0])
    np.testing.assert_allclose(next_kappa, [1.25, 1.0, 1.0, 0.0])


def test_kappa_labels_empty():
    kappa, next_kappa = kappa_labels(np.zeros(0), np.zeros(0, dtype=int))
    assert kappa.shape == (0,) and next_kappa.shape == (0,)


def test_episode_ids_and_steps_from_flags():
    terminals = np.array([0, 0, 1, 0, 0, 0], dtype=bool)
    timeouts = np.array([0, 0, 0, 0, 1, 1], dtype=bool)
    ends = dataset.episode_ends(terminals, timeouts)
    np.testing.assert_array_equal(ends, [2, 4, 5])
    ids = dataset.episode_ids_from_ends(6, ends)
    np.testing.assert_array_equal(ids, [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(dataset.step_indices(ids), [0, 1, 2, 0, 1, 0])


def test_from_transitions_derives_structure(three_episodes):
    data = three_episodes
    assert len(data) == 6 and data.n_episodes == 3
    np.testing.assert_array_equal(data.episode, [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(data.step, [0, 1, 2, 0, 1, 0])
    np.testing.assert_array_equal(data.terminals, [0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(data.timeouts, [0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(data.kappa, [3, 2, 2, 2, 1, 3])
    np.testing.assert_array_equal(data.next_kappa, [2, 2, 0, 1, 0, 0])
    assert data.observations.shape == (6, 7) and data.actions.shape == (6, 2)
    assert data.observations.dtype == np.float32 and data.terminals.dtype == np.bool_
    assert data.episode.dtype == np.int32 and data.step.dtype == np.int32
    assert (data.obs_dim, data.act_dim, data.task) == (7, 2, "BallRun")
    np.testing.assert_array_equal(data.dones, [0, 0, 1, 0, 1, 1])
    dataset.validate(data)


def test_from_transitions_rejects_unfinished_last_episode():
    with pytest.raises(DatasetError, match="neither a terminal nor a timeout"):
        Dataset.from_transitions(
            np.zeros((2, 7)), np.zeros((2, 7)), np.zeros((2, 2)), np.zeros(2), np.zeros(2),
            terminals=[True, False], timeouts=[False, False],
            metadata={"task": "BallRun", "obs_dim": 7, "act_dim": 2})


def test_episode_returns_and_lengths(three_episodes):
    rewards, costs = three_episodes.episode_returns()
    np.testing.assert_allclose(rewards, [6.0, 1.0, 10.0])
    np.testing.assert_allclose(costs, [3.0, 2.0, 3.0])
    assert rewards.dtype == np.float64
    np.testing.assert_array_equal(three_episodes.episode_lengths(), [3, 2, 1])
    np.testing.assert_array_equal(three_episodes.episode_starts(), [0, 3, 5])


def test_select_episodes_renumbers_and_keeps_kappa(three_episodes):
    data = three_episodes
    note = {"kind": "test", "kept": 2}
    picked = data.select_episodes(np.array([True, False, True]), note=note)
    assert picked.n_episodes == 2 and len(picked) == 4
    np.testing.assert_array_equal(picked.episode, [0, 0, 0, 1])
    np.testing.assert_array_equal(picked.step, [0, 1, 2, 0])
    np.testing.assert_array_equal(picked.kappa, [3, 2, 2, 3])
    np.testing.assert_array_equal(picked.next_kappa, [2, 2, 0, 0])
    np.testing.assert_array_equal(picked.observations, data.observations[[0, 1, 2, 5]])
    assert picked.episode.dtype == np.int32
    assert picked.metadata["filters"] == [note]
    assert "filters" not in data.metadata  # the source dataset's metadata is untouched
    dataset.validate(picked)

    only_middle = data.select_episodes(np.array([False, True, False]))
    np.testing.assert_array_equal(only_middle.episode, [0, 0])
    np.testing.assert_array_equal(only_middle.kappa, [2, 1])
    assert "filters" not in only_middle.metadata

    with pytest.raises(ValueError, match="shape"):
        data.select_episodes(np.array([True, False]))


def test_concatenate_joins_episodes_back_to_back(three_episodes, make_dataset):
    first = three_episodes.with_metadata(source={"kind": "collect", "seed": 0})
    second = make_dataset([[0.0, 4.0], [1.0]], seed=1).with_metadata(
        source={"kind": "collect", "seed": 1}, filters=[{"filter": "test"}])
    joined = dataset.concatenate([first, second], ["run0.parquet", "run1.parquet"])
    dataset.validate(joined)
    assert joined.n_episodes == 5 and len(joined) == 9
    np.testing.assert_array_equal(joined.episode, [0, 0, 0, 1, 1, 2, 3, 3, 4])
    np.testing.assert_array_equal(joined.step, [0, 1, 2, 0, 1, 0, 0, 1, 0])
    # Each episode keeps its own cost-to-go: the second part's first episode starts at 4.
    np.testing.assert_array_equal(joined.kappa, [3, 2, 2, 2, 1, 3, 4, 4, 1])
    np.testing.assert_array_equal(joined.actions[6:], second.actions)
    np.testing.assert_array_equal(joined.episode_returns()[1], [3, 2, 3, 4, 1])
    assert joined.episode.dtype == np.int32
    assert joined.metadata["source"] == {"kind": "concatenation", "parts": [
        {"name": "run0.parquet", "source": {"kind": "collect", "seed": 0}},
        {"name": "run1.parquet", "source": {"kind": "collect", "seed": 1},
         "filters": [{"filter": "test"}]}]}
    assert "filters" not in joined.metadata


def test_concatenate_rejects_parts_that_do_not_match(three_episodes, make_dataset):
    circle = make_dataset([[1.0]], task="BallCircle")
    with pytest.raises(DatasetError, match=r"b.parquet: field 'metadata.task': is 'BallCircle', "
                                           r"but a.parquet is 'BallRun'"):
        dataset.concatenate([three_episodes, circle], ["a.parquet", "b.parquet"])
    car = make_dataset([[1.0]], task="CarRun")
    with pytest.raises(DatasetError, match="c.parquet: field 'metadata.task'"):
        dataset.concatenate([three_episodes, car], ["a.parquet", "c.parquet"])
    with pytest.raises(ValueError, match="one name per part"):
        dataset.concatenate([three_episodes], ["a.parquet", "b.parquet"])


# ---------------------------------------------------------------------------------------------
# save / load


ARRAY_FIELDS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals",
                "timeouts", "episode", "step", "kappa", "next_kappa")


def test_save_load_round_trip(three_episodes, tmp_path):
    path = tmp_path / "data.parquet"
    original = three_episodes.with_metadata(source={"kind": "test"})
    dataset.save(original, path)
    loaded = dataset.load(path)
    for name in ARRAY_FIELDS:
        before, after = getattr(original, name), getattr(loaded, name)
        assert after.dtype == before.dtype, name
        assert after.shape == before.shape, name
        np.testing.assert_array_equal(after, before, err_msg=name)
    assert loaded.observations.shape == (6, 7) and loaded.observations.dtype == np.float32
    assert loaded.actions.shape == (6, 2)
    assert loaded.metadata["task"] == "BallRun"
    assert (loaded.metadata["obs_dim"], loaded.metadata["act_dim"]) == (7, 2)
    assert loaded.metadata["source"] == {"kind": "test"}
    assert loaded.metadata["format_version"] == dataset.FORMAT_VERSION
    assert [p.name for p in tmp_path.iterdir()] == ["data.parquet"]  # no temp file left


def test_a_corrupted_page_fails_the_load_instead_of_changing_values(make_dataset, tmp_path):
    """40 random 64-byte corruptions of the column data (between the magic bytes and the
    footer): each load either fails with a DatasetError or, where the bytes hit nothing
    read, gives back the same arrays. Without page checksums some loaded changed values."""
    original = make_dataset([[0.5] * 40 for _ in range(30)], seed=3)
    path = tmp_path / "data.parquet"
    dataset.save(original, path)
    raw = path.read_bytes()
    footer_length = int.from_bytes(raw[-8:-4], "little")
    data_end = len(raw) - 8 - footer_length
    rng = np.random.default_rng(0)
    caught = 0
    for trial in range(40):
        start = int(rng.integers(4, data_end - 64))
        corrupted = bytearray(raw)
        corrupted[start:start + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        bad = tmp_path / f"bad{trial}.parquet"
        bad.write_bytes(bytes(corrupted))
        try:
            loaded = dataset.load(bad)
        except DatasetError as err:
            assert str(bad) in str(err)
            caught += 1
            continue
        for name in ARRAY_FIELDS:
            np.testing.assert_array_equal(getattr(loaded, name), getattr(original, name))
    assert caught >= 35


def _write_table(data: Dataset, path, table_edit=None, metadata_edit=None) -> None:
    """Write ``data`` as Parquet bypassing save()'s validation, optionally corrupting it."""
    table = dataset.to_table(data)
    if table_edit is not None:
        table = table_edit(table)
    if metadata_edit is not None:
        metadata = json.loads(table.schema.metadata[dataset.METADATA_KEY])
        metadata_edit(metadata)
        table = table.replace_schema_metadata(
            {dataset.METADATA_KEY: json.dumps(metadata).encode()})
    pq.write_table(table, path)


def _set_column(table: pa.Table, name: str, values: np.ndarray) -> pa.Table:
    index = table.column_names.index(name)
    return table.set_column(index, name, pa.array(values))


def test_load_missing_column(three_episodes, tmp_path):
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path, table_edit=lambda t: t.drop_columns(["cost"]))
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'cost'" in str(err.value)
    assert "missing column" in str(err.value)


def test_load_nan_in_column(three_episodes, tmp_path):
    rewards = three_episodes.rewards.copy()
    rewards[4] = np.nan
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path, table_edit=lambda t: _set_column(t, "reward", rewards))
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'reward'" in str(err.value)
    assert "first at row 4" in str(err.value)


def test_load_vector_width_disagrees_with_metadata(three_episodes, tmp_path):
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path, metadata_edit=lambda m: m.update(obs_dim=8))
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'observation'" in str(err.value)


def test_load_vector_width_disagrees_with_task(three_episodes, tmp_path):
    # Consistent file, but BallRun observations have 7 entries, not 6.
    narrow = Dataset(**{name: getattr(three_episodes, name) for name in ARRAY_FIELDS},
                     metadata=dict(three_episodes.metadata))
    narrow.observations = narrow.observations[:, :6]
    narrow.next_observations = narrow.next_observations[:, :6]
    path = tmp_path / "bad.parquet"
    _write_table(narrow, path)
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'metadata.obs_dim/act_dim'" in str(err.value)


def test_validate_wrong_vector_dimension(three_episodes):
    three_episodes.actions = three_episodes.actions[:, :1]
    with pytest.raises(DatasetError) as err:
        dataset.validate(three_episodes, "mem.parquet")
    assert "mem.parquet: field 'action'" in str(err.value)


def test_load_unknown_task(three_episodes, tmp_path):
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path, metadata_edit=lambda m: m.update(task="NoSuchTask"))
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'metadata.task'" in str(err.value)
    assert "NoSuchTask" in str(err.value)


def test_load_kappa_disagreeing_with_costs(three_episodes, tmp_path):
    kappa = three_episodes.kappa.copy()
    kappa[1] += 1.0
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path, table_edit=lambda t: _set_column(t, "kappa", kappa))
    with pytest.raises(DatasetError) as err:
        dataset.load(path)
    assert str(path) in str(err.value) and "field 'kappa'" in str(err.value)


def test_load_next_kappa_disagreeing_with_costs(three_episodes, tmp_path):
    next_kappa = three_episodes.next_kappa.copy()
    next_kappa[5] = 1.0  # after the last step the cost-to-go must be 0
    path = tmp_path / "bad.parquet"
    _write_table(three_episodes, path,
                 table_edit=lambda t: _set_column(t, "next_kappa", next_kappa))
    with pytest.raises(DatasetError, match="field 'next_kappa'"):
        dataset.load(path)


def test_load_not_parquet_and_missing(tmp_path):
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(DatasetError, match="not a readable Parquet file"):
        dataset.load(junk)
    with pytest.raises(DatasetError, match="no such file"):
        dataset.load(tmp_path / "absent.parquet")


def test_failed_save_leaves_nothing(three_episodes, tmp_path):
    three_episodes.costs[0] = np.nan
    path = tmp_path / "out.parquet"
    with pytest.raises(DatasetError, match="field 'cost'"):
        dataset.save(three_episodes, path)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_temp_file_and_keeps_old_file(three_episodes, tmp_path,
                                                              monkeypatch):
    path = tmp_path / "out.parquet"
    dataset.save(three_episodes, path)
    before = path.read_bytes()

    def broken_write(table, where, **kwargs):
        with open(where, "wb") as handle:
            handle.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(dataset.pq, "write_table", broken_write)
    with pytest.raises(OSError, match="disk full"):
        dataset.save(three_episodes.with_metadata(note="second"), path)
    assert [p.name for p in tmp_path.iterdir()] == ["out.parquet"]
    assert path.read_bytes() == before


def test_cli_merge_joins_and_thins_on_the_grid(tmp_path, make_trajectories, capsys):
    from ccac import cli

    # Six trajectories in two cells of the 60 x 50 grid (cost 0..10, reward 0..100): four at
    # (0, 0) and two at (10, 100); a cap of 1 per cell keeps one of each.
    first, second = tmp_path / "run0.parquet", tmp_path / "run1.parquet"
    dataset.save(make_trajectories([0, 0, 100], [0, 0, 10]), first)
    dataset.save(make_trajectories([0, 0, 100], [0, 0, 10]), second)
    out = tmp_path / "full.parquet"
    assert cli.main(["dataset", "merge", str(first), str(second), "--out", str(out)]) == 0
    assert "6 episodes" in capsys.readouterr().out
    merged = dataset.load(out)
    assert [part["name"] for part in merged.metadata["source"]["parts"]] == [
        "run0.parquet", "run1.parquet"]

    thinned = tmp_path / "thin.parquet"
    assert cli.main(["dataset", "merge", str(first), str(second), "--out", str(thinned),
                     "--max-per-cell", "1"]) == 0
    rewards, costs = dataset.load(thinned).episode_returns()
    assert sorted(zip(costs, rewards)) == [(0, 0), (10, 100)]
    assert dataset.load(thinned).metadata["filters"][0]["max_per_cell"] == 1

    # A part of another task: an error naming it, and no output.
    other = tmp_path / "circle.parquet"
    dataset.save(make_trajectories([1, 2], [0, 1], task="BallCircle"), other)
    bad = tmp_path / "bad.parquet"
    assert cli.main(["dataset", "merge", str(first), str(other), "--out", str(bad)]) == 2
    assert "circle.parquet: field 'metadata.task'" in capsys.readouterr().err
    assert not bad.exists()
    assert cli.main(["dataset", "merge", str(first), str(first), "--out", str(bad)]) == 2
    assert "more than once" in capsys.readouterr().err
