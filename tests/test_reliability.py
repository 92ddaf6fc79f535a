"""Hard failures, met as a user meets them: the ``ccac`` command refuses with one ``error:``
line naming the file (exit status 2) and leaves nothing behind.

A full disk is a write limit here (``RLIMIT_FSIZE`` with ``SIGXFSZ`` ignored): the kernel then
refuses writes past the limit with EFBIG, through the same C-level write calls (HDF5's, Arrow's,
Python's) that a full disk fails with ENOSPC, without root or a small filesystem.
``tests/faults/run.sh`` kills a running smoke grid and checks that it resumes.

The other failures of the same review are tested beside the code they concern:
  a truncated checkpoint is set aside      test_train.py::test_a_truncated_checkpoint_is_set_aside_...
  a truncated policy.pt names the file     test_train.py::test_a_truncated_policy_file_is_an_error_...
  checkpoints load with weights_only       test_train.py::test_resumed_run_equals_uninterrupted_run
  a corrupted Parquet page fails the load  test_dataset.py::test_a_corrupted_page_fails_the_load_...
  an unreachable --fraction is refused     test_filters.py::test_cli_refuses_a_fraction_the_grid_...
  DSRL's density mode                      test_filters.py::test_dsrl_density_mode_by_hand
  a bad --budgets list                     test_rollout.py (parametrised over "5,,7", "nan", ...)
  a bad override stops the workflow early  test_workflow.py::test_a_bad_override_fails_before_...
"""

from __future__ import annotations

import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ccac.data import dataset
from ccac.train import train

REPO = Path(__file__).resolve().parents[1]


def ccac(*args, write_limit: int | None = None, timeout: float = 300):
    """``python -m ccac ARGS`` in a subprocess; with ``write_limit``, no file it writes may grow
    past that many bytes (a disk that fills up)."""

    def limit_writes():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of being killed
        resource.setrlimit(resource.RLIMIT_FSIZE, (write_limit, write_limit))

    return subprocess.run([sys.executable, "-m", "ccac", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout,
                          preexec_fn=limit_writes if write_limit is not None else None)


def files_under(folder: Path) -> list[str]:
    """Every file below ``folder``, hidden temporary files included."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


@pytest.fixture
def big_data_file(tmp_path, make_dataset):
    """40 episodes of 100 steps: about 150 kB as Parquet, more as HDF5."""
    costs = [[float(k % 3 == 0)] * 100 for k in range(40)]
    path = tmp_path / "in" / "data.parquet"
    path.parent.mkdir()
    dataset.save(make_dataset(costs), path)
    return path


# ---------------------------------------------------------------------------------------------
# A full disk


def test_export_to_a_full_disk_is_an_error_and_leaves_no_file(tmp_path, big_data_file):
    # h5py 3 segfaulted here (exit 139), leaving a hidden temporary file at every try.
    out = tmp_path / "out"
    out.mkdir()
    for _ in range(2):
        result = ccac("dataset", "export", big_data_file, out / "data.hdf5", write_limit=20_000)
        assert result.returncode == 2, result.stderr
        assert result.stderr.strip() == (f"error: {out / 'data.hdf5'}: could not write "
                                         f"(File too large); nothing written there")
        assert files_under(out) == []
    # With room to write, the same command works.
    assert ccac("dataset", "export", big_data_file, out / "data.hdf5").returncode == 0
    assert files_under(out) == ["data.hdf5"]


def test_filter_to_a_full_disk_is_an_error_and_leaves_no_file(tmp_path, big_data_file):
    out = tmp_path / "out"
    result = ccac("dataset", "filter", big_data_file, out / "half.parquet", "--fraction", "0.5",
                  "--closest", write_limit=20_000)
    assert result.returncode == 2, result.stderr
    assert f"error: {out / 'half.parquet'}: could not write (File too large)" in result.stderr
    assert "Traceback" not in result.stderr
    assert files_under(out) == []


def test_train_on_a_full_disk_is_an_error_and_leaves_no_run_folder(tmp_path, data_file):
    # config.json and the logs fit under the limit; policy.pt (~80 kB) does not.
    run = tmp_path / "run"
    result = ccac("train", "--algo", "bc_safe", "--data", data_file, "--out", run, "--steps", 5,
                  "--set", "batch_size=16", "--quiet", write_limit=20_000)
    assert result.returncode == 2, result.stderr
    assert f"error: {run / 'policy.pt'}: could not write (File too large)" in result.stderr
    assert f"note: {run}: the unfinished run's files removed" in result.stderr
    assert not run.exists()


# ---------------------------------------------------------------------------------------------
# A failed or stopped training run


class Interrupt(Exception):
    pass


def fail_at_step(monkeypatch, failing_step: int):
    """Make the algorithm's update raise at ``failing_step``."""
    from ccac.algos.bc_safe import BCSafe

    update, count = BCSafe.update, {"n": 0}

    def failing_update(self, batch):
        count["n"] += 1
        if count["n"] == failing_step:
            raise Interrupt("disk gone")
        return update(self, batch)

    monkeypatch.setattr(BCSafe, "update", failing_update)


TRAIN = dict(algo="bc_safe", seed=0, overrides=["batch_size=16", "hidden_dim=16"],
             device="cpu", progress=False, log_every=2)


def test_a_failed_run_without_checkpoint_leaves_no_run_folder(tmp_path, data_file, monkeypatch,
                                                              capsys):
    fail_at_step(monkeypatch, 5)
    with pytest.raises(Interrupt):
        train(data_path=data_file, out_dir=tmp_path / "run", steps=10, **TRAIN)
    assert not (tmp_path / "run").exists()
    assert "the unfinished run's files removed" in capsys.readouterr().err


def test_a_failed_run_keeps_its_checkpoint_and_the_rerun_resumes(tmp_path, data_file,
                                                                 monkeypatch, capsys):
    run = tmp_path / "run"
    fail_at_step(monkeypatch, 5)
    with pytest.raises(Interrupt):
        train(data_path=data_file, out_dir=run, steps=10, checkpoint_every=4, **TRAIN)
    assert "checkpoint.pt kept; the same command resumes from it" in capsys.readouterr().err
    assert not (run / "policy.pt").exists() and (run / "checkpoint.pt").exists()
    monkeypatch.undo()
    train(data_path=data_file, out_dir=run, steps=10, checkpoint_every=4, **TRAIN)
    assert "resumed from" in (run / "train.log").read_text() and (run / "policy.pt").exists()


def test_a_failure_before_the_run_starts_keeps_an_earlier_finished_run(tmp_path, data_file):
    run = tmp_path / "run"
    train(data_path=data_file, out_dir=run, steps=4, **TRAIN)
    before = {name: (run / name).read_bytes() for name in files_under(run)}
    with pytest.raises(ValueError, match="does not use a generator"):
        train(data_path=data_file, out_dir=run, steps=4, generator=str(data_file), **TRAIN)
    assert {name: (run / name).read_bytes() for name in files_under(run)} == before


def test_a_new_run_into_a_finished_folder_removes_the_old_policy_first(tmp_path, data_file,
                                                                       monkeypatch):
    # Otherwise the folder would hold the old policy.pt beside the new run's config.json.
    run = tmp_path / "run"
    train(data_path=data_file, out_dir=run, steps=4, **TRAIN)
    fail_at_step(monkeypatch, 2)
    with pytest.raises(Interrupt):
        train(data_path=data_file, out_dir=run, steps=4, **TRAIN)
    assert files_under(run) == []


def _wait_for(path: Path, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.05)


@pytest.mark.parametrize("checkpoint", [False, True])
def test_sigterm_stops_training_cleanly(tmp_path, data_file, checkpoint):
    """SIGTERM (Snakemake, SLURM, `kill`) unwinds like Ctrl-C: exit 143, and the run folder is
    cleared, or keeps its checkpoint for the rerun to resume."""
    run = tmp_path / "run"
    command = [sys.executable, "-m", "ccac", "train", "--algo", "bc_safe", "--data",
               str(data_file), "--out", str(run), "--steps", "1000000", "--set",
               "batch_size=16", "--set", "hidden_dim=16", "--quiet", "--log-every", "50"]
    if checkpoint:
        command += ["--checkpoint-every", "50"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    try:
        _wait_for(run / ("checkpoint.pt" if checkpoint else "train_log.csv"), 120)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 143, err
    assert "Traceback" not in err
    if checkpoint:
        assert "checkpoint.pt kept" in err
        assert {"checkpoint.pt", "config.json", "train.log"} <= set(files_under(run))
        assert "policy.pt" not in files_under(run)
    else:
        assert "the unfinished run's files removed" in err and not run.exists()
    assert not [name for name in files_under(tmp_path) if ".tmp" in name]


class RunsCode:
    def __reduce__(self):
        return (os.system, ("touch ran-code",))


def test_a_weights_file_holding_code_is_refused_and_not_run(tmp_path, monkeypatch):
    import torch

    from ccac.io import load_checkpoint, load_weights

    monkeypatch.chdir(tmp_path)
    path = tmp_path / "checkpoint.pt"
    torch.save({"step": 3, "payload": RunsCode()}, path)
    with pytest.raises(ValueError, match="holds Python objects besides tensors and plain "
                                         "values; refused, since loading them could run code"):
        load_weights(path)
    assert load_checkpoint(path) is None  # set aside like a damaged one: the run starts over
    assert (tmp_path / "checkpoint.pt.broken").exists()
    assert not (tmp_path / "ran-code").exists()


# ---------------------------------------------------------------------------------------------
# A clone explains itself


def _tracked_files() -> list[Path]:
    listed = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    return [REPO / name for name in listed.stdout.splitlines() if (REPO / name).is_file()]


def test_nothing_points_outside_the_repository():
    pattern = re.compile(r"\.\./shared|SPEC\.md")
    offenders = []
    for path in _tracked_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # images
        offenders += [f"{path.relative_to(REPO)}:{number}"
                      for number, line in enumerate(text.splitlines(), 1)
                      if pattern.search(line) and path.name != Path(__file__).name]
    assert offenders == []


DOCUMENTS = ["README.md", "config/README.md",
             *sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").rglob("*.md"))]


@pytest.mark.parametrize("document", DOCUMENTS)
def test_documented_commands_use_the_virtual_environment(document):
    """A fresh clone has no `snakemake` or `ccac` on its PATH: the documents' commands call the
    ones the README's set-up command installs in .venv."""
    text = (REPO / document).read_text()
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    bare = [line for block in blocks for line in block.splitlines()
            if re.match(r"\s*(snakemake|ccac|pytest|python)(\s|$)", line)]
    assert bare == []


EXAMPLE_OUTPUTS = REPO / "docs" / "data"
WRITTEN_AT = REPO / "results" / "tables"  # where the workflow writes the tables copied there
YAML_FILES = sorted(str(p.relative_to(REPO)) for folder in ("config", "workflow")
                    for p in (REPO / folder).rglob("*.yaml"))


def _relative_links(text: str) -> list[str]:
    """Markdown link targets and bare repository paths a comment names (``docs/x.md``)."""
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    return [link for link in links if not link.startswith(("http://", "https://"))]


@pytest.mark.parametrize("document", DOCUMENTS)
def test_every_relative_link_of_a_document_resolves(document):
    """Documents moved between folders keep their links: each relative link names a file or
    folder that exists. A table copied from the workflow's outputs into docs/data/ keeps the
    links it was written with, relative to results/tables/."""
    path = REPO / document
    base = WRITTEN_AT if EXAMPLE_OUTPUTS in path.parents else path.parent
    # normpath: results/tables/ need not exist for its ../../docs/... to name a document
    missing = [link for link in _relative_links(path.read_text())
               if not Path(os.path.normpath(base / link)).exists()]
    assert missing == []


@pytest.mark.parametrize("grid_file", YAML_FILES)
def test_every_path_a_yaml_comment_names_resolves(grid_file):
    """Grid files and the workflow's YAML point to documents in their comments (``see
    docs/reference/tasks.md``): each such path, and its section (``#heading``), exists."""
    path = REPO / grid_file
    comments = "\n".join(line.split("#", 1)[1] for line in path.read_text().splitlines()
                         if "#" in line)
    missing = []
    for target, section in re.findall(r"((?:\.\./)*(?:docs|config|workflow|benchmarks)/"
                                      r"[\w./-]*\w)(?:#([\w-]+))?", comments):
        file = REPO / target
        if not file.exists():
            missing.append(target)
        elif section and section not in _anchors(file):
            missing.append(f"{target}#{section}")
    assert missing == []


def _anchors(document: Path) -> set[str]:
    """GitHub's anchors of a Markdown document's headings."""
    headings = re.findall(r"^#+\s+(.*)$", document.read_text(), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h).strip().lower().replace(" ", "-") for h in headings}
