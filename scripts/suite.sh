#!/usr/bin/env bash
# Runs the benchmark: tasks × seeds of one config with `orchestrator up --actors 2`, one run at a
# time (a 2-core machine runs one 2-actor run well), then evaluates each final model and writes
# OUT/results.md and OUT/returns.png. Resumable: a run whose summary.json says completed is skipped.
#
#   scripts/suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS]
#   scripts/suite.sh configs/default.toml runs/suite/default
#   scripts/suite.sh configs/paper.toml runs/suite/paper "Hopper Walker2d" "1 2 3" 1000000
set -euo pipefail
config=${1:?usage: suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS]}
out=${2:?usage: suite.sh CONFIG OUT [TASKS] [SEEDS] [TOTAL_STEPS]}
tasks=${3:-"HalfCheetah Hopper InvertedDoublePendulum InvertedPendulum Reacher Swimmer Walker2d"}
seeds=${4:-"1 2 3"}
steps=${5:-1000000}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin="$root/target/release/orchestrator"
[ -x "$bin" ] || { echo "suite: build first (make build)" >&2; exit 1; }
[ -f "$config" ] || { echo "suite: no config file $config" >&2; exit 2; }
mkdir -p "$out"
for task in $tasks; do
  for seed in $seeds; do
    dir="$out/$task-s$seed"
    if [ -f "$dir/summary.json" ] && grep -q '"completed": true' "$dir/summary.json"; then
      continue
    fi
    if [ -f "$dir/checkpoint.bin" ] && [ -f "$dir/run.json" ]; then
      "$bin" up --resume "$dir" >"$dir.out" 2>&1 || true
    else
      rm -rf "$dir"
      name="suite-$(basename "$out")-$task-s$seed"
      "$bin" up --actors 2 --config "$config" --task "$task" --seed "$seed" --total-steps "$steps" \
        --run-dir "$dir" --name "$name" >"$dir.out" 2>&1 || true
    fi
    if [ -f "$dir/model.safetensors" ]; then
      "$bin" eval --run "$dir" --episodes 10 | tail -n 1 >"$dir/eval.json" || true
    fi
    echo "suite: $task seed $seed done ($(grep -o '"final_episode_return_mean": [-0-9.e+]*' "$dir/summary.json" 2>/dev/null || echo 'no summary'))"
  done
done
python3 - "$out" "$config" $tasks <<'PY'
import json, pathlib, statistics, sys
out, config, tasks = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
rows = ["| task | seeds | final episode_return_mean (last 100) | deterministic eval (10 episodes) | wall s per run |",
        "|---|---|---|---|---|"]
def ms(xs):
    if not xs: return "—"
    return f"{statistics.mean(xs):.1f} ± {statistics.pstdev(xs):.1f}"
for task in tasks:
    rets, evals, walls = [], [], []
    for d in sorted(out.glob(f"{task}-s*")):
        if not d.is_dir(): continue
        try:
            s = json.loads((d / "summary.json").read_text())
        except Exception:
            continue
        if not s.get("completed"): continue
        rets.append(s["final_episode_return_mean"]); walls.append(s["wall_s"])
        try: evals.append(json.loads((d / "eval.json").read_text())["return_mean"])
        except Exception: pass
    rows.append(f"| {task} | {len(rets)} | {ms(rets)} | {ms(evals)} | {statistics.mean(walls):.0f} |" if walls else f"| {task} | 0 | — | — | — |")
(out / "results.md").write_text(f"Config: `{config}`\n\n" + "\n".join(rows) + "\n")
print((out / "results.md").read_text())
PY
dirs=()
for task in $tasks; do
  for d in "$out/$task"-s*; do [ -f "$d/metrics.csv" ] && dirs+=("$d"); done
done
if [ "${#dirs[@]}" -gt 0 ]; then "$bin" plot "${dirs[@]}" --out "$out/returns.png" || true; fi
