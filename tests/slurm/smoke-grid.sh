#!/usr/bin/env bash
# The smoke grid (config/smoke.yaml) under a real one-node Slurm on localhost, submitted with
# the cluster profile profiles/slurm: Debian's slurm-wlm and munge, started here as root.
#
#   bash tests/slurm/smoke-grid.sh [WORKDIR]      # outputs under WORKDIR/results/
#
# Not part of .ci/run: it needs root, and installing Slurm plus the grid's jobs (each waiting
# for the executor's status checks) take about 40 minutes. The profile is used from a copy
# scaled to this machine (the training rules at 2 threads); the rest of it (retries,
# keep-going, memory per rule, the rules' own runtimes) is as written. It checks that each
# train job was submitted with its threads as --cpus-per-task, and that a job killed at its
# time limit is retried and resumes from its checkpoint, and that a job longer than the
# partition's limit (cluster.max_runtime) runs as a chain of attempts to the unbroken result.
set -euo pipefail

repo=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$(mktemp -d -t ccac-slurm-XXXXXX)}
venv=${VENV:-$repo/.venv}
export PATH="$venv/bin:$PATH"

if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
    apt-get install -y --no-install-recommends slurm-wlm munge
fi

# --- munge: the authentication Slurm's daemons and clients share -----------------------------
if [ ! -s /etc/munge/munge.key ]; then
    mungekey --create --keyfile /etc/munge/munge.key 2> /dev/null \
        || dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
    chown munge:munge /etc/munge/munge.key
    chmod 400 /etc/munge/munge.key
fi
mkdir -p /run/munge && chown munge:munge /run/munge
pgrep -x munged > /dev/null || runuser -u munge -- /usr/sbin/munged

# --- one node, this machine, all of its cores --------------------------------------------------
node=$(hostname -s)
cpus=$(nproc)
memory=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=ccac-local
SlurmctldHost=$node
AuthType=auth/munge
SlurmUser=root
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
MpiDefault=none
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$memory State=UNKNOWN
PartitionName=local Nodes=$node Default=YES MaxTime=INFINITE State=UP
CONF
pgrep -x slurmctld > /dev/null || slurmctld
pgrep -x slurmd > /dev/null || slurmd
for _ in $(seq 60); do
    sinfo -h -o %t 2> /dev/null | grep -q -E '^(idle|mix|alloc)' && break
    sleep 1
done
sinfo

# --- the smoke grid through Slurm ----------------------------------------------------------------
# The cluster profile as written, scaled to this machine: no GPU (Slurm here has none to give),
# the training rules at 2 threads and groups of as many rollouts as the node has cores, job
# states from squeue (no accounting database), no account.
profile="$work/profile"
mkdir -p "$profile"
python - "$repo/profiles/slurm/config.yaml" "$profile/config.yaml" "$cpus" <<'PY'
import sys

import yaml

profile = yaml.safe_load(open(sys.argv[1]))
cpus = int(sys.argv[3])
threads = min(2, cpus)
profile["set-threads"] = {rule: threads for rule in profile["set-threads"]}
# A group of rollouts asks for one core per rollout: as many as the node has, not 16, or
# Slurm holds the group pending forever.
profile["group-components"] = [f"rollouts={cpus}"]
profile.update({"slurm-status-command": "squeue", "slurm-no-account": True,
                "slurm-keep-successful-logs": True,
                "slurm-init-seconds-before-status-checks": 5})
yaml.safe_dump(profile, open(sys.argv[2], "w"))
PY
threads=$(python -c "import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))['set-threads']['train'])" \
    "$profile/config.yaml")
start=$(date +%s)
# --verbose: the executor logs each sbatch call, which the checks below read.
snakemake --snakefile "$repo/Snakefile" --directory "$work" all \
    --configfile "$repo/config/smoke.yaml" --profile "$profile" --jobs "$cpus" --verbose \
    > "$work/smoke.log" 2>&1 || { tail -50 "$work/smoke.log"; exit 1; }
echo "smoke grid under Slurm: $(( $(date +%s) - start )) s"

for path in tables/table1.csv tables/table1.md tables/table1.tex \
        figures/fig3-budget-alignment.png figures/fig7-dataset-scatter.png; do
    test -s "$work/results/$path" || { echo "missing: results/$path" >&2; exit 1; }
done
jobs=$(find "$work/.snakemake/slurm_logs" -name '*.log' | wc -l)
test "$jobs" -gt 0 || { echo "no Slurm job logs: nothing ran through Slurm" >&2; exit 1; }
echo "ok: $jobs Slurm jobs; outputs under $work/results"

# Each training job asked Slurm for its threads as CPUs, and no GPU (train.device is cpu here).
train_calls=$(grep "sbatch call:" "$work/smoke.log" | grep -c "rule_train_wildcards" || true)
test "$train_calls" -gt 0 || { echo "no sbatch call of a train job in the log" >&2; exit 1; }
if grep "sbatch call:" "$work/smoke.log" | grep "rule_train_wildcards" \
        | grep -v -q -- "--cpus-per-task=$threads"; then
    echo "a train job was not submitted with --cpus-per-task=$threads:" >&2
    grep "sbatch call:" "$work/smoke.log" | grep "rule_train_wildcards" | head -3 >&2
    exit 1
fi
! grep "sbatch call:" "$work/smoke.log" | grep -q -- "--gpus" \
    || { echo "a job of a CPU grid asked for a GPU" >&2; exit 1; }
echo "ok: $train_calls train jobs submitted with --cpus-per-task=$threads and no GPU"

# --- a job killed at its time limit is retried and resumes ---------------------------------------
# One longer BC-safe run that checkpoints every 2000 steps, under a cost table that gives every
# job a 1-minute limit per attempt (CCAC_COSTS): Slurm stops the first attempt at its limit, the
# profile's retries submit it again with 2 minutes, and that attempt resumes from the checkpoint.
cat > "$work/retry-grid.yaml" <<'YAML'
methods:
  bc_safe_long:
    algo: bc_safe
    tasks: [BallRun]
    filters: [full]
    steps: 30000
    eval_every: null
    overrides: {}
train:
  checkpoint_every: 2000
YAML
python - "$repo/workflow/costs.yaml" "$work/retry-costs.yaml" <<'PY'
import sys

import yaml

costs = yaml.safe_load(open(sys.argv[1]))
costs.update(margin=0.0, start_minutes=1)
yaml.safe_dump(costs, open(sys.argv[2], "w"))
PY
run="results/runs/BallRun/bc_safe_long/full-p1.0/seed0"
start=$(date +%s)
CCAC_COSTS="$work/retry-costs.yaml" snakemake --snakefile "$repo/Snakefile" --directory "$work" \
    "$run/policy.pt" --configfile "$repo/config/smoke.yaml" "$work/retry-grid.yaml" \
    --profile "$profile" --jobs 1 --verbose > "$work/retry.log" 2>&1 \
    || { tail -50 "$work/retry.log"; exit 1; }
echo "retried run under Slurm: $(( $(date +%s) - start )) s"
grep "sbatch call:" "$work/retry.log" | grep "rule_train_wildcards" | grep -o -- " -t [0-9]*" \
    | tr '\n' ' ' | tee "$work/retry-limits.txt"; echo
grep -q -- "-t 1" "$work/retry-limits.txt" && grep -q -- "-t 2" "$work/retry-limits.txt" \
    || { echo "expected a 1-minute attempt and a 2-minute retry" >&2; exit 1; }
grep -q "resumed from .*checkpoint.pt at step" "$work/$run/train.log" \
    || { echo "the retry did not resume from the checkpoint" >&2; exit 1; }
test -s "$work/$run/policy.pt" || { echo "the retried run did not finish" >&2; exit 1; }
grep "resumed from" "$work/$run/train.log"
echo "ok: killed at its 1-minute limit, retried with 2 minutes, resumed, finished"

# --- a job longer than the partition's limit runs as a chain of attempts -------------------------
# A BC-safe run of 60000 steps (about 5 minutes here) under `cluster.max_runtime: 1` with the
# real cost table: every attempt asks for 1 minute (Slurm stops a job up to about half a
# minute past its limit), the rule's retries cover the chain, and each attempt resumes from
# the last checkpoint. The finished policy equals an unbroken run's.
cat > "$work/chain-grid.yaml" <<'YAML'
methods:
  bc_safe_chain:
    algo: bc_safe
    tasks: [BallRun]
    filters: [full]
    steps: 60000
    eval_every: null
    overrides: {}
train:
  checkpoint_every: 2000
cluster:
  max_runtime: 1
YAML
run="results/runs/BallRun/bc_safe_chain/full-p1.0/seed0"
start=$(date +%s)
snakemake --snakefile "$repo/Snakefile" --directory "$work" "$run/policy.pt" \
    --configfile "$repo/config/smoke.yaml" "$work/chain-grid.yaml" \
    --profile "$profile" --jobs 1 --verbose > "$work/chain.log" 2>&1 \
    || { tail -50 "$work/chain.log"; exit 1; }
echo "chained run under Slurm: $(( $(date +%s) - start )) s"
attempts=$(grep "sbatch call:" "$work/chain.log" | grep -c "rule_train_wildcards" || true)
! grep "sbatch call:" "$work/chain.log" | grep "rule_train_wildcards" | grep -v -q -- "-t 1 " \
    || { echo "an attempt asked for more than the 1-minute limit" >&2; exit 1; }
resumes=$(grep -c "resumed from .*checkpoint.pt at step" "$work/$run/train.log" || true)
test "$attempts" -ge 3 && test "$resumes" -ge 2 \
    || { echo "expected a chain of 3+ attempts, each resuming ($attempts, $resumes)" >&2; exit 1; }
# The unbroken run on this machine: the job's algorithm, data, steps, seed and budget.
(cd "$work" && OMP_NUM_THREADS=$threads ccac train --algo bc_safe \
    --data results/data/BallRun/full.parquet --out "$work/unbroken" --steps 60000 --seed 0 \
    --budget 5 --device cpu --quiet)
python - "$work/$run/policy.pt" "$work/unbroken/policy.pt" <<'PY'
import sys

import torch

chained, unbroken = (torch.load(path, weights_only=True)["nets"] for path in sys.argv[1:])
assert chained.keys() == unbroken.keys()
for net in chained:
    for name, value in chained[net].items():
        assert torch.equal(value, unbroken[net][name]), f"{net}.{name} differs"
print("ok: the chained run's policy equals the unbroken run's, tensor for tensor")
PY
ls -la "$work/$run"
echo "ok: $attempts attempts of at most 1 minute, $resumes resumes, finished as if unbroken"
