#!/usr/bin/env bash
# What only a GPU can show, in one prepared run (under 10 minutes on one GPU), the GPU's figures
# first: torch.compile of the stacked CCAC recipe step with CUDA graphs (reduce-overhead), under
# a time limit of its own; the whole stacked training loop at K = 16; the default-mode compile;
# each algorithm's update and act call on the device (FISOR's and TREBI's act is their planning
# per state); the CCAC recipe step against its naive and plain variants, with a TF32 row; K runs
# per process (stacked) against K apart; a rollout with each diagnostic planner acting on the
# device. Then the CPU: the rollout loop, and the recipe step at 1 and 2 threads. On a machine
# without CUDA the device figures are the CPU's, and env.txt says so.
#
#   bash benchmarks/device.sh           # the full run
#   bash benchmarks/device.sh --dry     # a few minutes on tiny work: checks the script itself
#
# Each benchmark runs under its own time limit and fails alone: its report ends with a FAILED
# line saying why, the others still run, and the script lists the failures and exits non-zero
# at the end. Outputs go to $OUT (default results/device/), one report per benchmark, each
# starting with the command that wrote it (the list at the end, and summary.txt). The dataset
# is $DATA (default BallRun's results/data/BallRun/full.parquet); where it is missing a small
# one is collected first. $ALGOS names the algorithms of algorithms.txt (default: all).
set -uo pipefail
cd "$(dirname "$0")/.."

dry=0
if [ "${1:-}" = "--dry" ]; then dry=1; fi
out=${OUT:-results/device}
py=${PYTHON:-.venv/bin/python}
data=${DATA:-results/data/BallRun/full.parquet}
mkdir -p "$out"

if [ "$dry" = 1 ]; then
    steps=1; repeats=1; collect_steps=2000; episodes=2; ks=1,2
    stacked_steps=1; stacked_repeats=1; limit=240; compile_limit=240
    algos=${ALGOS:-bc_safe,ccac,coptidice}
    compile_graphs=(--algos bc_safe --ks 1 --compile reduce-overhead --set hidden_dim=16)
    compile_default=(--algos bc_safe --ks 1 --compile default --set hidden_dim=16)
    loop=(--algo bc_safe --k 2 --steps 6 --log-every 2)
    planners=(fisor)
    planner_settings=(--set hidden_dim=16 --set blocks=1 --set critic_batch=16 --set samples=4)
else
    steps=20; repeats=3; collect_steps=50000; episodes=20; ks=1,4,16,64
    # K = 64 apart is 64 updates a step: fewer, shorter blocks keep the run short.
    stacked_steps=10; stacked_repeats=2; limit=300; compile_limit=200
    algos=${ALGOS:-$($py -c "from ccac.algos.registry import ALGORITHMS; print(','.join(ALGORITHMS))")}
    compile_graphs=(--algos ccac --ks 16 --compile reduce-overhead)
    compile_default=(--algos ccac --ks 16 --compile default)
    loop=(--algo ccac --k 16 --steps 60 --log-every 20)
    planners=(fisor trebi)
    planner_settings=()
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

written=()
failed=()
run() {  # run FILE LIMIT COMMAND...: the command, then its output, in FILE; a failure noted
    local file=$1 limit=$2
    shift 2
    written+=("$file")
    { echo "\$ $*"; timeout "$limit" "$@"; } > "$out/$file" 2>&1
    local code=$?
    if [ "$code" -ne 0 ]; then
        local why="exit $code"
        if [ "$code" -eq 124 ]; then why="stopped at its time limit of $limit s"; fi
        echo "FAILED: $why" >> "$out/$file"
        failed+=("$file ($why)")
    fi
}

cuda_flag=()
gpu_only=()
if [ "$device" = cpu ]; then cuda_flag=(--no-cuda); else gpu_only=(--no-cpu); fi

# --- the device ----------------------------------------------------------------------------------
run compile-graphs.txt "$compile_limit" $py benchmarks/stacked_speed.py "${compile_graphs[@]}" \
    --steps "$stacked_steps" --repeats "$stacked_repeats" --threads 1 "${cuda_flag[@]}" \
    "${gpu_only[@]}"
run stacked-loop.txt "$limit" $py benchmarks/stacked_loop.py "${loop[@]}" --device "$device" \
    --data "$data"
run compile-default.txt "$compile_limit" $py benchmarks/stacked_speed.py \
    "${compile_default[@]}" --steps "$stacked_steps" --repeats "$stacked_repeats" --threads 1 \
    "${cuda_flag[@]}" "${gpu_only[@]}"
run algorithms.txt "$limit" $py benchmarks/algorithm_speed.py --data "$data" \
    --device "$device" --algos "$algos" --steps "$steps" --repeats "$repeats" --threads 1
run ccac-recipe.txt "$limit" $py benchmarks/update_speed.py --steps "$steps" \
    --repeats "$repeats" --threads 1 --tf32 "${cuda_flag[@]}" "${gpu_only[@]}"
run stacked.txt "$limit" $py benchmarks/stacked_speed.py --ks "$ks" --steps "$stacked_steps" \
    --repeats "$stacked_repeats" --threads 1 "${cuda_flag[@]}" "${gpu_only[@]}"
for planner in "${planners[@]}"; do
    run "rollout-$planner.txt" "$limit" $py benchmarks/rollout_speed.py --tasks BallRun \
        --episodes 2 --budgets 1 --repeats 1 --algo "$planner" --device "$device" \
        --data "$data" "${planner_settings[@]}"
done

# --- the CPU ------------------------------------------------------------------------------------
run rollout.txt "$limit" $py benchmarks/rollout_speed.py --tasks BallRun \
    --episodes "$episodes" --repeats 1
if [ "$device" = cuda ]; then
    run ccac-recipe-cpu.txt "$limit" $py benchmarks/update_speed.py --steps "$steps" \
        --repeats "$repeats" --threads 1,2 --no-cuda
fi

{
    echo "wrote ${written[*]} in $out"
    if [ "${#failed[@]}" -gt 0 ]; then
        printf 'FAILED: %s\n' "${failed[@]}"
    fi
} | tee "$out/summary.txt"
[ "${#failed[@]}" -eq 0 ]
