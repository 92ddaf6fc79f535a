"""The example outputs the README shows were made by the grid it says they show.

`docs/data/default-grid/` holds the tables and figures of `snakemake -j2 all` on the default
grid. Each records the digest of the grid that made it (ccac/provenance.py); once
`config/config.yaml` changes, these files describe another grid and this test fails until
they are made again (docs/findings/default-grid-run.md, "Making them again", says how).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from snakemake.utils import validate

from ccac.provenance import grid_digest, read_provenance

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "docs" / "data" / "default-grid"
OUTPUTS = sorted(p for p in EXAMPLE.iterdir()
                 if p.suffix in (".png", ".md", ".csv", ".tex")) if EXAMPLE.is_dir() else []


def workflow_digest(*grid_files: Path) -> str:
    """The digest the workflow computes for these grid files: merged in order, completed by
    the schema's defaults (as `snakemake --configfile ...` does), then hashed."""
    config: dict = {}
    for path in grid_files:
        config.update(yaml.safe_load(path.read_text()))
    validate(config, str(REPO / "workflow" / "schemas" / "config.schema.yaml"))
    return grid_digest(config)


def test_there_are_example_outputs():
    names = {p.name for p in OUTPUTS}
    assert {"table1.md", "table1.csv", "fig3-budget-alignment.png"} <= names


@pytest.mark.parametrize("output", OUTPUTS, ids=lambda p: p.name)
def test_each_example_output_was_made_by_the_default_grid(output):
    made = read_provenance(output)
    now = workflow_digest(REPO / "config" / "config.yaml")
    assert made.grid == now, (
        f"{output.relative_to(REPO)} was made by grid {made.grid}, but config/config.yaml is now "
        f"grid {now}: run the default grid again and copy its outputs "
        "(docs/findings/default-grid-run.md, \"Making them again\")")


def test_the_readme_says_when_they_were_made():
    made = read_provenance(EXAMPLE / "table1.md")
    readme = (REPO / "README.md").read_text()
    assert made.commit.removesuffix("-dirty")[:7] in readme and made.date[:10] in readme
