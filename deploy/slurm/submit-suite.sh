#!/usr/bin/env bash
# Submits a suite to Slurm: one array task per (task, seed) running deploy/slurm/suite.sbatch,
# then a job that waits for all of them and tabulates the suite with `orchestrator results`
# into SUITE/results.csv and SUITE/results.md (a seed that did not complete is named there).
#
#   deploy/slurm/submit-suite.sh SUITE "TASKS" "SEEDS" [sbatch options --] [up arguments]
#   deploy/slurm/submit-suite.sh runs/suite "Hopper Walker2d" "101 102 103" --cpus-per-task=4 -- \
#     --config configs/default.toml
# PPO_BIN names the release's bin/ [the folder of `orchestrator` on PATH]. Prints both job ids.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
suite=${1:?usage: submit-suite.sh SUITE "TASKS" "SEEDS" [sbatch options --] [up arguments]}
tasks=${2:?usage: submit-suite.sh SUITE "TASKS" "SEEDS" …}
seeds=${3:?usage: submit-suite.sh SUITE "TASKS" "SEEDS" …}
shift 3
opts=()
if printf '%s\n' "$@" | grep -qx -- --; then
  while [ "$1" != "--" ]; do opts+=("$1"); shift; done
  shift
fi
read -r -a t <<<"$tasks"
read -r -a s <<<"$seeds"
n=$((${#t[@]} * ${#s[@]}))
[ "$n" -gt 0 ] || { echo "submit-suite.sh: no tasks or seeds" >&2; exit 2; }
bin=${PPO_BIN:-$(dirname "$(command -v orchestrator || echo /nonexistent/orchestrator)")}
[ -x "$bin/orchestrator" ] || { echo "submit-suite.sh: no orchestrator in ${PPO_BIN:-PATH}; set PPO_BIN" >&2; exit 2; }
mkdir -p "$suite"
suite=$(cd "$suite" && pwd)
export PPO_TASKS="$tasks" PPO_SEEDS="$seeds" PPO_SUITE="$suite" PPO_BIN="$bin"
array=$(sbatch --parsable --array="0-$((n - 1))" --output="$suite/slurm-%A_%a.out" "${opts[@]}" \
  "$here/suite.sbatch" "$@")
labels=$(for x in "${t[@]}"; do case "$x" in *.toml) basename "$x" .toml ;; *) echo "$x" ;; esac; done | tr '\n' ' ')
results=$(sbatch --parsable --dependency="afterany:$array" --job-name=ppo-suite-results \
  --output="$suite/slurm-results-%j.out" \
  --wrap "'$bin/orchestrator' results '$suite' --tasks '${labels% }' --seeds '$seeds' --csv '$suite/results.csv' --md '$suite/results.md'")
echo "submit-suite.sh: array job $array ($n runs), results job $results; tables in $suite/results.md"
