"""What made a table or a figure: the project's commit, a digest of the grid, the date.

Every output of the report stage carries a :class:`Provenance`, so a copied file still says
which code and which grid produced it:

    PNG     a ``ccac-provenance`` text chunk            (:func:`read_provenance` reads it)
    PDF     the document's ``Keywords``
    .md     a last line: ``Made by ccac at commit ... from grid ... on ...``
    .tex    a last line, a LaTeX comment saying the same
    .csv    a file beside it, ``<name>.csv.provenance.json`` (a CSV has no place for it)

The grid digest is the first 12 hex digits of the SHA-256 of the grid's settings as canonical
JSON (keys sorted), taken after the workflow's schema has filled in its defaults: two grids
with the same settings have the same digest whatever their files' layout or comments. The
workflow computes it once from its ``config``; ``tests/test_example_outputs.py`` computes it
from ``config/config.yaml`` the same way. This module imports neither torch nor Snakemake.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import re
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping

from ccac.io import write_text

PNG_KEY = "ccac-provenance"
PDF_PREFIX = "ccac-provenance "
SIDECAR_SUFFIX = ".provenance.json"
UNKNOWN = "unknown"
_SOURCE = Path(__file__).resolve().parent.parent
_LINE = re.compile(r"Made by ccac at commit `([^`]+)` from grid `([^`]+)` on (\S+?)\.?$")


def grid_digest(config: Mapping) -> str:
    """12 hex digits that name the grid's settings (canonical JSON of ``config``)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


def source_commit(source: Path = _SOURCE) -> str:
    """The commit of the checkout the package runs from, ``-dirty`` when tracked files differ
    from it; ``unknown`` outside a git checkout (an installed wheel, no git)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(source), *args], capture_output=True,
                              text=True, check=True, timeout=10).stdout.strip()
    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return UNKNOWN
    return f"{commit}-dirty" if dirty else commit


@dataclass(frozen=True)
class Provenance:
    commit: str
    grid: str
    date: str  # UTC, ISO 8601, to the second

    @classmethod
    def now(cls, grid: str | None = None) -> "Provenance":
        date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
        return cls(commit=source_commit(), grid=grid or UNKNOWN,
                   date=date.isoformat().replace("+00:00", "Z"))

    def line(self) -> str:
        return f"Made by ccac at commit `{self.commit}` from grid `{self.grid}` on {self.date}."

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    def png_metadata(self) -> dict[str, str]:
        return {PNG_KEY: self.to_json()}

    def pdf_metadata(self) -> dict[str, str]:
        return {"Keywords": PDF_PREFIX + self.to_json()}

    def markdown(self, text: str) -> str:
        """``text`` with the provenance line appended as its last paragraph."""
        return text.rstrip("\n") + "\n\n" + self.line() + "\n"

    def latex(self, text: str) -> str:
        return text.rstrip("\n") + "\n% " + self.line() + "\n"

    def write_sidecar(self, path: str | Path) -> Path:
        sidecar = sidecar_path(path)
        write_text(sidecar, self.to_json() + "\n")
        return sidecar


def sidecar_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def read_provenance(path: str | Path) -> Provenance:
    """The provenance a report output carries; ValueError naming the file if it has none."""
    path = Path(path)
    suffix = path.suffix.lower()
    found: str | None = None
    if suffix == ".png":
        from PIL import Image

        with Image.open(path) as image:
            found = image.text.get(PNG_KEY)
    elif suffix in (".md", ".tex"):
        for line in reversed(path.read_text(encoding="utf-8").splitlines()):
            match = _LINE.search(line)
            if match:
                return Provenance(*match.groups())
    elif suffix == ".csv":
        if sidecar_path(path).is_file():
            found = sidecar_path(path).read_text(encoding="utf-8")
    elif suffix == ".pdf":
        match = re.search(rb"ccac-provenance (\{[^}]*\})", path.read_bytes().replace(b"\\", b""))
        found = match.group(1).decode() if match else None
    if found is None:
        raise ValueError(f"{path}: records no provenance (commit, grid, date)")
    try:
        return Provenance(**json.loads(found))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: unreadable provenance {found!r}: {error}") from None
