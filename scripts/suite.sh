#!/usr/bin/env bash
# Runs the benchmark: tasks × seeds of one config with `orchestrator up --actors 2`, one run at a
# time (a 2-core machine runs one 2-actor run well), then evaluates each final model and writes
# the per-seed CSV (default OUT/results.csv), OUT/results.md (`orchestrator results`: mean,
# median, IQM, 95% bootstrap CIs, every seed that did not complete named) and OUT/returns.png.
# With policy_every > 0 in the config, each run's kept policies are evaluated into
# eval_curve.csv too (`results` then adds the best of the mean eval curve). Resumable: a run
# whose summary.json says completed is skipped, an interrupted one resumes from its checkpoint
# (its actors continue their episodes: an uninterrupted run's numbers after a SIGTERM or Ctrl-C;
# not after a SIGKILL, whose actors start new episodes; delete its folder to redo it from scratch).
# Seeds 101–110 are the report's
# (never used for tuning).
#
#   scripts/suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS] [CSV]
#   scripts/suite.sh configs/default.toml runs/suite/default    (every task: `actor tasks --names`)
#   scripts/suite.sh configs/paper.toml runs/suite/paper "Hopper Walker2d" "1 2 3" 1000000
#   ACTORS=8 scripts/suite.sh …                     (another actor count; the default is 2)
#   BIN_DIR=/tmp/build scripts/suite.sh …            (binaries from another folder than target/release)
#   SET="policy_every=15 task_params.include_cfrc_ext_in_observation=false" scripts/suite.sh …
#                                                   (config keys overridden, as `up --set`)
#   scripts/suite.sh configs/default.toml runs/suite/examples examples/tasks/cheetah_run.toml
#                                                   (a task file: its runs are OUT/<file's stem>-s<seed>)
#   ZOO=ppo.yml scripts/suite.sh configs/default.toml runs/suite/zoo "HalfCheetah Swimmer"
#                                                   (rl-zoo's recipe per task, `up --zoo`; its n_envs
#                                                   is the actor count unless ACTORS is set)
set -euo pipefail
config=${1:?usage: suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS] [CSV]}
out=${2:?usage: suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS] [CSV]}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bins=${BIN_DIR:-"$root/target/release"}
bin="$bins/orchestrator"
[ -x "$bin" ] || { echo "suite: build first (make build)" >&2; exit 1; }
# Default: every task of the task table.
tasks=${3:-$("$bins/actor" tasks --names | tr '\n' ' ')}
seeds=${4:-"101 102 103 104 105 106 107 108 109 110"}
steps=${5:-1000000}
csv=${6:-"$out/results.csv"}
[ -f "$config" ] || { echo "suite: no config file $config" >&2; exit 2; }
mkdir -p "$out"
# Split on whitespace only: an unquoted $SET would also glob-expand a value like policy_hidden=[64,64].
read -r -a pairs <<<"${SET:-}"
sets=()
for kv in "${pairs[@]}"; do sets+=(--set "$kv"); done
# --zoo FILE, and the actor count: the zoo entry's n_envs unless ACTORS says otherwise.
zoo=()
[ -n "${ZOO:-}" ] && zoo=(--zoo "$ZOO")
actors=(--actors "${ACTORS:-2}")
[ -n "${ZOO:-}" ] && [ -z "${ACTORS:-}" ] && actors=()
# A task file's runs (and its rows in results) are named by its file's stem.
label() { case "$1" in *.toml) basename "$1" .toml ;; *) echo "$1" ;; esac; }
labels=""
for task in $tasks; do labels="$labels $(label "$task")"; done
for task in $tasks; do
  for seed in $seeds; do
    dir="$out/$(label "$task")-s$seed"
    # Done: it completed, or ran to its wall budget (SET="max_wall_s=600").
    if [ -f "$dir/summary.json" ] && grep -q '"completed": true\|"stopped": "wall_budget"' "$dir/summary.json"; then
      continue
    fi
    if [ -f "$dir/checkpoint.bin" ] && [ -f "$dir/run.json" ]; then
      "$bin" up --resume "$dir" >"$dir.out" 2>&1 || true
    else
      rm -rf "$dir"
      name="suite-$(basename "$out")-$(label "$task")-s$seed"
      "$bin" up "${actors[@]}" "${zoo[@]}" --config "$config" --task "$task" --seed "$seed" --total-steps "$steps" \
        --run-dir "$dir" --name "$name" "${sets[@]}" >"$dir.out" 2>&1 || true
    fi
    if [ -f "$dir/model.safetensors" ]; then
      "$bin" eval --run "$dir" --episodes 10 | tail -n 1 >"$dir/eval.json" || true
    fi
    # A config with policy_every > 0 kept policies along the way: their evaluation curve.
    if [ -d "$dir/policies" ] && [ ! -f "$dir/eval_curve.csv" ]; then
      "$bin" eval --run "$dir" --curve --episodes 10 >"$dir/eval_curve.out" 2>&1 || true
    fi
    echo "suite: $task seed $seed done ($(grep -o '"final_episode_return_mean": [-0-9.e+]*' "$dir/summary.json" 2>/dev/null || echo 'no summary'))"
  done
done
"$bin" results "$out" --tasks "${labels# }" --seeds "$seeds" --csv "$csv" --md "$out/results.md"
dirs=()
for task in $tasks; do
  for d in "$out/$(label "$task")"-s*; do [ -f "$d/metrics.csv" ] && dirs+=("$d"); done
done
if [ "${#dirs[@]}" -gt 0 ]; then "$bin" plot "${dirs[@]}" --band ci --out "$out/returns.png" || true; fi
