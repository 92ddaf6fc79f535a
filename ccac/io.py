"""Writing outputs atomically (a stage that fails leaves no file behind, not even half of one),
and reading our weight files back."""

from __future__ import annotations

import csv
import io
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp creates 0600; outputs are for sharing
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path, Path(path).suffix) as tmp:
        tmp.write_text(text)


def write_csv(path: str | os.PathLike, rows: list[dict]) -> None:
    """Rows of dicts as CSV; a key that first appears in a later row still gets a column."""
    columns: list[str] = []
    for row in rows:
        columns += [key for key in row if key not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    write_text(path, buffer.getvalue())


def load_weights(path: str | os.PathLike) -> dict:
    """``torch.load`` of one of our weight files, tensors and plain values only
    (``weights_only``); an unreadable, truncated or foreign file is a ValueError naming it."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises several types for a damaged zip or pickle
        first_line = (str(err).strip().splitlines() or ["no detail"])[0]
        raise ValueError(f"{path}: not a readable weights file ({type(err).__name__}: "
                         f"{first_line})") from None


def load_checkpoint(path: str | os.PathLike) -> dict | None:
    """The checkpoint at ``path``; None when there is none, or after setting an unreadable one
    aside (renamed ``<name>.broken``, ``.broken1``, ..., never deleted), so the run starts from
    scratch and the damaged file stays for inspection. Says which on stderr."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return load_weights(path)
    except ValueError as err:
        aside, number = path.with_name(path.name + ".broken"), 0
        while aside.exists():
            number += 1
            aside = path.with_name(f"{path.name}.broken{number}")
        path.rename(aside)
        print(f"warning: {err}; set aside as {aside.name}, starting from scratch",
              file=sys.stderr)
        return None
