#!/usr/bin/env bash
# What only a GPU can show, in one prepared run (under 8 minutes on one GPU): each algorithm's
# update and act call on the device (FISOR's and TREBI's act is their planning per state), the
# CCAC recipe step against its naive and plain variants, K runs per process (stacked) against
# K apart for every algorithm with a stacked form, and a 20-episode rollout. On a
# machine without CUDA it measures the CPU instead, and says so in env.txt.
#
#   bash benchmarks/device.sh           # the full run
#   bash benchmarks/device.sh --dry     # about a minute on tiny work: checks the script itself
#
# Outputs go to $OUT (default results/device/): env.txt, algorithms.txt, ccac-recipe.txt,
# stacked.txt, stacked-compiled.txt, rollout.txt, each with the command that wrote it. The
# dataset is $DATA (default BallRun's results/data/BallRun/full.parquet); where it is missing a
# small one is collected first.
# stacked.txt has the CCAC recipe step (generator fine-tuned) at K = 1, 4, 16, 64 too.
set -euo pipefail
cd "$(dirname "$0")/.."

dry=0
if [ "${1:-}" = "--dry" ]; then dry=1; fi
out=${OUT:-results/device}
py=${PYTHON:-.venv/bin/python}
data=${DATA:-results/data/BallRun/full.parquet}
mkdir -p "$out"

if [ "$dry" = 1 ]; then
    steps=1; repeats=1; collect_steps=2000; episodes=2; ks=1,2
    stacked_steps=1; stacked_repeats=1
    algos=bc_safe,ccac,coptidice
else
    steps=20; repeats=3; collect_steps=50000; episodes=20; ks=1,4,16,64
    # K = 64 apart is 64 updates a step: fewer, shorter blocks keep the run under 8 minutes.
    stacked_steps=10; stacked_repeats=2
    algos=$($py -c "from ccac.algos.registry import ALGORITHMS; print(','.join(ALGORITHMS))")
fi
if [ ! -f "$data" ]; then
    data="$out/BallRun-small.parquet"
    [ -f "$data" ] || $py -m ccac collect --task BallRun --steps "$collect_steps" --seed 0 \
        --out "$data" --quiet > "$out/collect.log" 2>&1
fi

device=cpu
if $py -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    device=cuda
fi
{
    echo "device: $device (dry: $dry)"
    $py -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
    if [ "$device" = cuda ]; then
        $py -c "import torch; print(torch.cuda.get_device_name(0))"
        nvidia-smi || true
    fi
} > "$out/env.txt" 2>&1

run() {  # run FILE COMMAND...: the command's output, below the command itself, in FILE
    local file=$1; shift
    { echo "\$ $*"; "$@"; } > "$out/$file" 2>&1
}

run algorithms.txt $py benchmarks/algorithm_speed.py --data "$data" --device "$device" \
    --algos "$algos" --steps "$steps" --repeats "$repeats" --threads 1
cuda_flag=()
stacked_devices=()
if [ "$device" = cpu ]; then cuda_flag=(--no-cuda); else stacked_devices=(--no-cpu); fi
run ccac-recipe.txt $py benchmarks/update_speed.py --steps "$steps" --repeats "$repeats" \
    --threads 1 "${cuda_flag[@]}"
run stacked.txt $py benchmarks/stacked_speed.py --ks "$ks" --steps "$stacked_steps" \
    --repeats "$stacked_repeats" --threads 1 "${cuda_flag[@]}" "${stacked_devices[@]}"
# torch.compile of the stacked CCAC recipe step, with CUDA graphs (reduce-overhead) on a GPU;
# compiling takes minutes, so it has a time limit of its own and a dry run compiles BC-safe.
if [ "$dry" = 1 ]; then
    compile_args=(--algos bc_safe --ks 1 --compile default --set hidden_dim=16)
else
    compile_args=(--algos ccac --ks 16 --compile default,reduce-overhead)
fi
run stacked-compiled.txt timeout 300 $py benchmarks/stacked_speed.py "${compile_args[@]}" \
    --steps "$stacked_steps" --repeats "$stacked_repeats" --threads 1 "${cuda_flag[@]}" \
    "${stacked_devices[@]}" || echo "(stopped: exit $?)" >> "$out/stacked-compiled.txt"
run rollout.txt $py benchmarks/rollout_speed.py --tasks BallRun --episodes "$episodes" \
    --repeats 1
echo "wrote $out/{env,algorithms,ccac-recipe,stacked,stacked-compiled,rollout}.txt"
