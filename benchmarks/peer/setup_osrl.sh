#!/usr/bin/env bash
# Build a virtual environment for OSRL's code beside ours: `bash benchmarks/peer/setup_osrl.sh [DIR]`
# (default .peer/osrl). OSRL's package (osrl-lib 0.1.0, the code of its v0.1.0 tag) pins
# torch~=1.13 and dsrl pulls safety-gymnasium, whose pygame has no wheel for Python 3.11, so
# both go in with --no-deps on top of this project's own pinned packages (torch 2.13 among
# them); dsrl then only warns that safety_gymnasium is missing. OApackage (its Pareto
# frontiers, for CDT's relabelling) has a Python 3.11 wheel. Not part of .ci/run.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=${1:-.peer/osrl}
python3.11 -m venv "$venv"
grep -v -e '^-e' -e '^#' environment.txt > "$venv/requirements.txt"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$venv/requirements.txt"
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
    osrl-lib==0.1.0 dsrl==0.1.0 pyrallis==0.3.1 oapackage==2.7.21
"$venv/bin/python" -c "import osrl, dsrl, oapackage; print('osrl', osrl.__file__)"
