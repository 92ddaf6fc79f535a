#!/usr/bin/env bash
# The smoke grid (config/smoke.yaml) under a real one-node Slurm on localhost, submitted with
# the cluster profile profiles/slurm: Debian's slurm-wlm and munge, started here as root.
#
#   bash tests/slurm/smoke-grid.sh [WORKDIR]      # outputs under WORKDIR/results/
#
# Not part of .ci/run: it needs root, and installing Slurm plus the grid's 60 jobs (43 of them
# Slurm jobs, each waiting for the executor's status checks) take about 8 minutes. The
# profile is used from a copy scaled to this machine (one thread per job, no GPU); the rest
# of it (keep-going, memory and runtime per rule) is as written.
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
# one thread per job, job states from squeue (no accounting database), no account.
profile="$work/profile"
mkdir -p "$profile"
python - "$repo/profiles/slurm/config.yaml" "$profile/config.yaml" <<'PY'
import sys

import yaml

profile = yaml.safe_load(open(sys.argv[1]))
for resources in profile["set-resources"].values():
    resources.pop("gpu", None)
profile["set-threads"] = {rule: 1 for rule in profile["set-threads"]}
profile.update({"slurm-status-command": "squeue", "slurm-no-account": True,
                "slurm-keep-successful-logs": True,
                "slurm-init-seconds-before-status-checks": 5})
yaml.safe_dump(profile, open(sys.argv[2], "w"))
PY
start=$(date +%s)
snakemake --snakefile "$repo/Snakefile" --directory "$work" all \
    --configfile "$repo/config/smoke.yaml" --profile "$profile" --jobs "$cpus"
echo "smoke grid under Slurm: $(( $(date +%s) - start )) s"

for path in tables/table1.csv tables/table1.md tables/table1.tex \
        figures/fig3-budget-alignment.png figures/fig7-dataset-scatter.png; do
    test -s "$work/results/$path" || { echo "missing: results/$path" >&2; exit 1; }
done
jobs=$(find "$work/.snakemake/slurm_logs" -name '*.log' | wc -l)
test "$jobs" -gt 0 || { echo "no Slurm job logs: nothing ran through Slurm" >&2; exit 1; }
echo "ok: $jobs Slurm jobs; outputs under $work/results"
