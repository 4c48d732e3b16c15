#!/usr/bin/env bash
# A real one-node Slurm cluster for the tests (Debian's slurm-wlm and munge), every file in DIR:
#   tests/slurm/cluster.sh start DIR   writes DIR/slurm.conf, starts munged (unless one runs),
#                                      slurmctld and slurmd; returns when the node is idle
#   tests/slurm/cluster.sh stop DIR    stops the daemons that start started
# Clients find the cluster with SLURM_CONF=DIR/slurm.conf. Needs root.
set -euo pipefail
cmd=${1:?usage: cluster.sh start|stop DIR}
dir=${2:?usage: cluster.sh start|stop DIR}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
export SLURM_CONF="$dir/slurm.conf"

stop_pid() { [ -f "$1" ] && kill "$(cat "$1")" 2>/dev/null || true; }
# munged answers (a process alone may be exiting, or a zombie).
munge_up() { munge -n </dev/null >/dev/null 2>&1; }

case "$cmd" in
stop)
  # The jobs first, as Slurm ends them (SIGTERM, KillWait, SIGKILL), so no step outlives the
  # cluster.
  if [ -f "$dir/ctld.pid" ] && kill -0 "$(cat "$dir/ctld.pid")" 2>/dev/null; then
    scancel --user="$(id -un)" 2>/dev/null || true
    for _ in $(seq 400); do
      [ -z "$(squeue -h -o %i 2>/dev/null)" ] && break
      sleep 0.1
    done
  fi
  stop_pid "$dir/d.pid"
  stop_pid "$dir/ctld.pid"
  if [ -f "$dir/munged.started" ]; then
    pid=$(cat "$dir/munged.started")
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    rm -f "$dir/munged.started"
  fi
  for _ in $(seq 50); do
    pgrep -f "slurm(ctl)?d.*$dir" >/dev/null || break
    sleep 0.1
  done
  pkill -KILL -f "slurm(ctl)?d.*$dir" 2>/dev/null || true
  exit 0
  ;;
start) ;;
*) echo "cluster.sh: unknown command $cmd" >&2; exit 2 ;;
esac

for b in slurmctld slurmd munged munge sbatch; do
  command -v "$b" >/dev/null || { echo "cluster.sh: $b not found: apt-get install slurm-wlm munge" >&2; exit 2; }
done
host=$(hostname -s)
mkdir -p "$dir/state" "$dir/spool" "$dir/log"
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])' 2>/dev/null || echo $((20000 + RANDOM % 20000)); }
cat >"$SLURM_CONF" <<CONF
ClusterName=ppotest
SlurmctldHost=$host(127.0.0.1)
AuthType=auth/munge
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/ctld.pid
SlurmdPidFile=$dir/d.pid
SlurmctldLogFile=$dir/log/ctld.log
SlurmdLogFile=$dir/log/d.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
SlurmUser=root
KillWait=30
NodeName=$host NodeAddr=127.0.0.1 CPUs=$(nproc) RealMemory=4000 State=UNKNOWN
PartitionName=main Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
JobAcctGatherType=jobacct_gather/none
CONF

if ! munge_up; then
  mkdir -p /run/munge /var/log/munge /var/lib/munge /etc/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
  if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    chown munge:munge /etc/munge/munge.key 2>/dev/null || true
    chmod 400 /etc/munge/munge.key
  fi
  runuser -u munge -- munged --force 2>/dev/null || munged --force
  for _ in $(seq 100); do munge_up && break; sleep 0.1; done
  munge_up || { echo "cluster.sh: munged did not start" >&2; exit 1; }
  cat /run/munge/munged.pid >"$dir/munged.started"
fi
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 600); do
  state=$(sinfo -h -o %t 2>/dev/null || true)
  case "$state" in idle*) echo "cluster.sh: node $host idle (SLURM_CONF=$SLURM_CONF)"; exit 0 ;; esac
  sleep 0.2
done
echo "cluster.sh: the node did not come up; $dir/log has the daemons' logs" >&2
tail -20 "$dir/log/ctld.log" "$dir/log/d.log" >&2 || true
exit 1
