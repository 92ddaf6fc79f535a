#!/usr/bin/env bash
# A virtual environment for FISOR's own code (github.com/ZhengYinan-AIR/FISOR, JAX on jaxrl5):
# `bash benchmarks/peer/setup_fisor.sh FISOR_CHECKOUT [DIR]` (default .peer/fisor), then
# `.peer/fisor/bin/python benchmarks/peer/fisor_smoke.py FISOR_CHECKOUT`. Its pins do not install
# on Python 3.11 (jax 0.4.9 has no jaxlib wheel for it; flax 0.5.3 imports jax.ShapedArray,
# gone from every jax that has one), so this takes the oldest jax/jaxlib pair the index has for
# 3.11 and the flax and optax of that time, all --no-deps; flax is told to return FrozenDicts,
# as 0.5 did (fisor_smoke.py sets it). Not part of .ci/run.
set -euo pipefail
cd "$(dirname "$0")/../.."
src=${1:?the path of a FISOR checkout}
venv=${2:-.peer/fisor}
python3.11 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
    jax==0.4.18 jaxlib==0.4.18 flax==0.7.5 optax==0.1.7 chex==0.1.82 ml_collections \
    absl-py numpy==1.26.4 scipy==1.11.4 opt_einsum ml_dtypes==0.2.0 toolz typing_extensions \
    msgpack PyYAML tqdm dm-tree rich orbax-checkpoint==0.4.1 tensorstore==0.1.45 nest_asyncio \
    'etils[epath]' importlib_resources zipp fsspec protobuf gymnasium==0.28.1 cloudpickle \
    farama-notifications jax-jumpy
"$venv/bin/python" -c "import jax, flax, optax; print('jax', jax.__version__, 'flax', flax.__version__)"
test -d "$src/jaxrl5" || { echo "no jaxrl5/ in $src" >&2; exit 1; }
