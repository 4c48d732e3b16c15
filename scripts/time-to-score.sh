#!/usr/bin/env bash
# Time to a score (docs/RESULTS.md): each task of configs/fast.toml (or CONFIG) on each seed, one
# run at a time with both cores, each ending at its wall budget (the config's max_wall_s); then
# per task the time each seed took to reach each of its score_thresholds (`orchestrator results
# --thresholds`: per seed, median with misses as never, IQM with its 95% CI, misses named) and
# the return against the wall clock (OUT/wall.png). Resumable as scripts/suite.sh is: done runs
# are skipped, interrupted ones resume.
#
#   scripts/time-to-score.sh [TASKS] [SEEDS] [OUT]
#   scripts/time-to-score.sh "Ant Hopper" "101 102 103 104 105 106 107 108 109 110" runs/fast
#   CONFIG=my.toml SET="target_kl=0.016" scripts/time-to-score.sh Ant "1 2" runs/tune-kl
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bins=${BIN_DIR:-"$root/target/release"}
config=${CONFIG:-"$root/configs/fast.toml"}
tasks=${1:-"Ant Humanoid HalfCheetah Walker2d Hopper"}
seeds=${2:-"101 102 103 104 105 106 107 108 109 110"}
out=${3:-"$root/runs/time-to-score"}
[ -x "$bins/orchestrator" ] || { echo "time-to-score: build first (make build)" >&2; exit 1; }
# The steps never end these runs: the wall budget does (the config's own total is kept).
steps=$("$bins/orchestrator" up --config "$config" --dry-run | sed -n 's/^total_timesteps = //p')
thresholds=""
for task in $tasks; do
  BIN_DIR="$bins" "$root/scripts/suite.sh" "$config" "$out" "$task" "$seeds" "$steps" "$out/results-$task.csv"
  # The task's score_thresholds, as its resolved config has them.
  values=$("$bins/orchestrator" up --config "$config" --task "$task" --dry-run |
    sed -n 's/^score_thresholds = \[\(.*\)\]$/\1/p' | tr -d ' ' | tr ',' ' ')
  for v in $values; do thresholds="$thresholds $task=$v"; done
done
[ -n "$thresholds" ] || { echo "time-to-score: no task of $config has score_thresholds" >&2; exit 2; }
"$bins/orchestrator" results "$out" --tasks "$tasks" --seeds "$seeds" --thresholds "${thresholds# }" \
  --md "$out/time-to-score.md"
dirs=()
for task in $tasks; do
  for d in "$out/$task"-s*; do [ -f "$d/metrics.csv" ] && dirs+=("$d"); done
done
"$bins/orchestrator" plot "${dirs[@]}" --x wall --band ci --out "$out/wall.png"
