#!/bin/bash
# PPO across a Slurm allocation: the job's first node runs the learner and its own actors
# (`orchestrator up --listen`), every other node joins with actors (`orchestrator join`), over
# mutual TLS with credentials made before the run. The run dir and credentials live on a
# shared directory, so a requeued or preempted job, started again by Slurm with the same
# command, resumes from its checkpoint (`up` finds the run dir holding this run).
#
#   sbatch --nodes=4 --cpus-per-task=8 deploy/slurm/ppo.sbatch --task Humanoid --seed 1
#   sbatch deploy/slurm/ppo.sbatch --task Hopper --total-steps 1000000    (one node)
#
# Arguments go to `orchestrator up` (--task, --seed, --config, --set, --remote-actors, …).
# Settings (environment, exported by sbatch):
#   PPO_BIN            folder of orchestrator, actor, learner [the one of `orchestrator` on PATH]
#   PPO_SHARED         shared folder for the run dir and credentials [$SLURM_SUBMIT_DIR/runs/ppo-<job id>]
#   PPO_PORT           the learner's listening port [7447]
#   PPO_LOCAL_ACTORS   actors on the learner's node [its CPUs less one, at least 1]
#   PPO_NODE_ACTORS    actors on each other node [its CPUs]
#   PPO_LISTEN_HOST    address the learner listens on [0.0.0.0]
#   PPO_CONNECT_HOST   address the others connect to [the first node's host name]
#   PPO_HOST_WRAPPER   for trying this on one machine only: a command that runs its arguments
#                      as another host would (private /dev/shm and /tmp); then a one-node job
#                      runs one join step on its node through it
#
# Stopping: Slurm sends SIGTERM before SIGKILL (scancel, the time limit, preemption, requeue);
# `up` writes the checkpoint and model within 15 s and exits 1 (resumable), inside Slurm's
# default KillWait of 30 s. Exit codes are `orchestrator up`'s (docs/USAGE.md).
#SBATCH --job-name=ppo
#SBATCH --ntasks-per-node=1
#SBATCH --requeue
#SBATCH --open-mode=append
set -euo pipefail

die() { echo "ppo.sbatch: $*" >&2; exit 2; }
[ -n "${SLURM_JOB_ID:-}" ] || die "run me with sbatch (no SLURM_JOB_ID)"
bin=${PPO_BIN:-$(dirname "$(command -v orchestrator || echo /nonexistent/orchestrator)")}
[ -x "$bin/orchestrator" ] || die "no orchestrator in ${PPO_BIN:-PATH}; set PPO_BIN to the release's bin/"
shared=${PPO_SHARED:-${SLURM_SUBMIT_DIR:-$PWD}/runs/ppo-$SLURM_JOB_ID}
port=${PPO_PORT:-7447}
cpus=${SLURM_CPUS_ON_NODE:-2}
local_actors=${PPO_LOCAL_ACTORS:-$((cpus > 1 ? cpus - 1 : 1))}
node_actors=${PPO_NODE_ACTORS:-$cpus}
run="ppo-$SLURM_JOB_ID"
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
connect=${PPO_CONNECT_HOST:-${nodes[0]}}
listen=${PPO_LISTEN_HOST:-0.0.0.0}

mkdir -p "$shared"
# Made once, before the run: a requeued job finds them and its joined hosts keep theirs.
if [ ! -f "$shared/credentials/credentials.toml" ]; then
  "$bin/orchestrator" credentials --out "$shared/credentials" --run "$run"
fi
echo "ppo.sbatch: job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}) on ${nodes[*]}; run dir $shared/run"

# The learner's node first; the others join once it listens. The steps start together, so a
# join that finds no run yet (exit 2) tries again, every 2 s for a minute at most.
srun --overlap --nodes=1 --ntasks=1 --relative=0 \
  "$bin/orchestrator" up --listen "tls/$listen:$port" --credentials "$shared/credentials" \
  --run-dir "$shared/run" --actors "$local_actors" "$@" &
up=$!
joins=()
retry='for _ in $(seq 30); do "$@"; rc=$?; [ "$rc" -eq 2 ] || exit "$rc"; sleep 2; done; exit "$rc"'
join=(bash -c "$retry" join "$bin/orchestrator" join --connect "tls/$connect:$port"
  --credentials "$shared/credentials/credentials.toml" --actors "$node_actors" --patience 120)
if [ "${#nodes[@]}" -gt 1 ]; then
  srun --overlap --nodes=$((${#nodes[@]} - 1)) --ntasks-per-node=1 --relative=1 \
    "${join[@]}" &
  joins+=($!)
elif [ -n "${PPO_HOST_WRAPPER:-}" ]; then
  read -r -a wrapper <<<"$PPO_HOST_WRAPPER"
  srun --overlap --nodes=1 --ntasks=1 "${wrapper[@]}" "${join[@]}" --host "${nodes[0]}-b" &
  joins+=($!)
fi
code=0
wait "$up" || code=$?
# The joins end by themselves when the run does; one that has not within 30 s is stopped.
for j in "${joins[@]}"; do
  for _ in $(seq 30); do kill -0 "$j" 2>/dev/null || break; sleep 1; done
  kill -TERM "$j" 2>/dev/null || true
  wait "$j" 2>/dev/null || true
done
echo "ppo.sbatch: up exited $code"
exit "$code"
