#!/bin/bash
# One run of a suite (tasks × seeds) per array task, each on one node's CPUs; a requeued or
# preempted task, started again with the same command, resumes from its checkpoint. Submit it
# with deploy/slurm/submit-suite.sh, which sizes the array and tabulates the suite after it
# (`orchestrator results`: per seed, and per task mean, median, IQM and 95% bootstrap CIs).
#
#   PPO_TASKS="Hopper Walker2d" PPO_SEEDS="101 102 103" PPO_SUITE=runs/suite \
#     sbatch --array=0-5 deploy/slurm/suite.sbatch --config configs/default.toml
#
# Arguments go to `orchestrator up`. Settings (environment, exported by sbatch):
#   PPO_TASKS, PPO_SEEDS  the suite's tasks and seeds (array index = task index × seeds + seed index)
#   PPO_SUITE             the suite's folder, holding <task>-s<seed>/ run dirs (shared)
#   PPO_BIN               folder of orchestrator, actor, learner [the one of `orchestrator` on PATH]
#   PPO_ACTORS            actors per run [the node's CPUs of this task, at least 1]
#SBATCH --job-name=ppo-suite
#SBATCH --ntasks=1
#SBATCH --requeue
#SBATCH --open-mode=append
set -euo pipefail

die() { echo "suite.sbatch: $*" >&2; exit 2; }
[ -n "${SLURM_ARRAY_TASK_ID:-}" ] || die "submit me as an array (sbatch --array=…, or deploy/slurm/submit-suite.sh)"
bin=${PPO_BIN:-$(dirname "$(command -v orchestrator || echo /nonexistent/orchestrator)")}
[ -x "$bin/orchestrator" ] || die "no orchestrator in ${PPO_BIN:-PATH}; set PPO_BIN to the release's bin/"
read -r -a tasks <<<"${PPO_TASKS:?set PPO_TASKS}"
read -r -a seeds <<<"${PPO_SEEDS:?set PPO_SEEDS}"
suite=${PPO_SUITE:?set PPO_SUITE}
i=$SLURM_ARRAY_TASK_ID
[ "$i" -lt $((${#tasks[@]} * ${#seeds[@]})) ] || die "array index $i is past ${#tasks[@]} tasks × ${#seeds[@]} seeds"
task=${tasks[$((i / ${#seeds[@]}))]}
seed=${seeds[$((i % ${#seeds[@]}))]}
# A task file's runs are named by its stem, as scripts/suite.sh and `orchestrator results` do.
case "$task" in *.toml) label=$(basename "$task" .toml) ;; *) label=$task ;; esac
cpus=${SLURM_CPUS_ON_NODE:-1}
dir="$suite/$label-s$seed"
mkdir -p "$suite"
echo "suite.sbatch: $task seed $seed (array task $i, restart ${SLURM_RESTART_COUNT:-0}) in $dir"
code=0
srun "$bin/orchestrator" up --actors "${PPO_ACTORS:-$cpus}" --task "$task" --seed "$seed" \
  --run-dir "$dir" --name "suite-$SLURM_ARRAY_JOB_ID-$label-s$seed" "$@" || code=$?
if [ "$code" -eq 0 ] && [ ! -f "$dir/eval.json" ]; then
  "$bin/orchestrator" eval --run "$dir" --episodes 10 | tail -n 1 >"$dir/eval.json.tmp" && mv "$dir/eval.json.tmp" "$dir/eval.json"
fi
exit "$code"
