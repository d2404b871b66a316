#!/usr/bin/env bash
# Installs and starts a single-node Slurm (Debian's slurm-wlm + munge) on this machine, so that
# tests/sweep_slurm.rs can submit a real sweep. Idempotent: a node that is already up is left alone.
# Needs root and apt. The node's CPUs and memory are read from the machine.
set -euo pipefail

if command -v sinfo >/dev/null 2>&1 && sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    echo "slurm-setup: slurm already running: $(sinfo -h -o '%N %T %c')"
    exit 0
fi

if ! command -v slurmctld >/dev/null 2>&1 || ! command -v munged >/dev/null 2>&1; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    apt-get install -y -q slurm-wlm munge
fi

# Whether the daemon whose pid file is $1 is alive (no pgrep: slim images lack procps).
running() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

host=$(hostname -s)
# The node's real layout (sockets, cores, threads) as slurmd sees it, so slurmd does not refuse it;
# leave 1 GiB of memory to the OS (RealMemory is in MiB).
hw=$(slurmd -C | head -n1)
cpus=$(sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' <<<"$hw")
mem_mib=$(( $(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$hw") - 1024 ))
layout=$(grep -o 'Boards=[0-9]* SocketsPerBoard=[0-9]* CoresPerSocket=[0-9]* ThreadsPerCore=[0-9]*' <<<"$hw")

# munge: one key shared by controller and daemon (same host).
mkdir -p /etc/munge /var/log/munge /var/lib/munge /run/munge
if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
chown -R munge:munge /etc/munge /var/log/munge /var/lib/munge /run/munge
chmod 0700 /etc/munge /var/log/munge /var/lib/munge
chmod 0755 /run/munge
chmod 0400 /etc/munge/munge.key
if ! running /run/munge/munged.pid; then
    runuser -u munge -- /usr/sbin/munged
fi

conf_dir=/etc/slurm
mkdir -p "$conf_dir" /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
chown slurm:slurm /var/spool/slurmctld /var/log/slurm 2>/dev/null || true
cat > "$conf_dir/slurm.conf" <<CONF
# Single-node cluster for tempo's tests (written by .ci/slurm-setup.sh).
ClusterName=tempo
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
# Without a default, a job that does not ask for memory gets the whole node.
DefMemPerCPU=1024
InactiveLimit=0
KillWait=5
MinJobAge=300
SlurmctldTimeout=30
SlurmdTimeout=30
Waittime=0
NodeName=$host CPUs=$cpus $layout RealMemory=$mem_mib State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
# No cgroup.conf: proctrack/linuxproc and task/none need no cgroups (containers often lack them).
rm -f "$conf_dir/cgroup.conf"

if ! running /run/slurmctld.pid; then
    /usr/sbin/slurmctld
fi
if ! running /run/slurmd.pid; then
    /usr/sbin/slurmd
fi

for _ in $(seq 1 60); do
    state=$(sinfo -h -o '%T' 2>/dev/null | head -n1 || true)
    case "$state" in
        idle|mixed|allocated)
            echo "slurm-setup: node $host is $state ($cpus CPUs, $mem_mib MiB)"
            exit 0 ;;
        down*|drain*)
            scontrol update NodeName="$host" State=RESUME 2>/dev/null || true ;;
    esac
    sleep 1
done
echo "slurm-setup: node $host did not come up; last state: ${state:-none}" >&2
tail -n 20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true
exit 1
