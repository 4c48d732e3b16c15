#!/usr/bin/env bash
# The peers on the same wall budget as ours (docs/RESULTS.md, "Time to a score"), one run at a
# time with both cores of this machine, each stopped at BUDGET seconds of its whole process:
#   SB3:  Stable-Baselines3 2.9.2 with rl-baselines3-zoo 2.9.2's PPO entry for the task
#         (scripts/sb3_zoo.py, SB3_WALL_S), on Gymnasium 1.4.0's v5 task: ours exactly;
#   SF:   Sample Factory 2.1.1's MuJoCo example (`sf_examples.mujoco.train_mujoco`, its own
#         MuJoCo defaults, `--num_workers=2 --device=cpu`, stopped at BUDGET by SIGINT), on the v4
#         task of the Gymnasium (< 1.0) it requires: Ant-v4 observes no contact forces and leaves
#         out their cost, an easier task than Ant-v5.
# Each run becomes a run dir in our shape (config.toml naming the task, metrics.csv with
# iteration, global_step, wall_s, episode_return_mean over the last 100 episodes, episodes, and
# summary.json as ours at a wall budget: the last row's steps, wall_s and return), so
# `orchestrator plot --x wall` draws them beside ours and `orchestrator results --thresholds`
# times them:
#   OUT/sb3/<Task>-s<seed>/   OUT/sample-factory/<Task>-s<seed>/
# The peers install from PyPI into venvs of their own (scripts/peers-venvs.sh has the pins;
# PEERS_VENV=DIR keeps and reuses them: DIR/sb3 and DIR/sf). Done runs (a metrics.csv and a
# done file) are skipped. PEERS="sb3" or PEERS="sf" runs one of them (default both).
#
#   scripts/peers-wall.sh TASK BUDGET_S [SEEDS] [OUT]
#   scripts/peers-wall.sh Ant 600 "1 2 3" runs/peers
set -euo pipefail
task=${1:?usage: peers-wall.sh TASK BUDGET_S [SEEDS] [OUT]}
budget=${2:?usage: peers-wall.sh TASK BUDGET_S [SEEDS] [OUT]}
seeds=${3:-"1 2 3"}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=${4:-"$root/runs/peers"}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
venvs=${PEERS_VENV:-"$work/venvs"}
peers=${PEERS:-"sb3 sf"}
for p in $peers; do
  case "$p" in sb3|sf) ;; *) echo "peers-wall: PEERS takes sb3 and sf, not '$p'" >&2; exit 2 ;; esac
done
wants() { [[ " $peers " == *" $1 "* ]]; }
# Sample Factory names its MuJoCo tasks itself.
case "$task" in
  Ant) sf_env=mujoco_ant ;; Humanoid) sf_env=mujoco_humanoid ;; Hopper) sf_env=mujoco_hopper ;;
  HalfCheetah) sf_env=mujoco_halfcheetah ;; Walker2d) sf_env=mujoco_walker ;;
  *) echo "peers-wall: no Sample Factory MuJoCo example for $task" >&2; exit 2 ;;
esac
source "$root/scripts/peers-venvs.sh"
if wants sf; then
  SF_VENV=${SF_VENV:-"$venvs/sf"} sf_venv "$work"
  sf=$venv/bin/python
fi
if wants sb3; then
  SB3_VENV=${SB3_VENV:-"$venvs/sb3"} sb3_venv "$work"
  sb3=$venv/bin/python
  zoo_ppo_yml "$work"
fi

summarize() { # DIR TASK SEED: summary.json from the run's metrics.csv, as ours at a wall budget
  python3 - "$@" <<'PY'
import csv, json, sys
dir, task, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
rows = list(csv.DictReader(open(f"{dir}/metrics.csv")))
if not rows:
    sys.exit(f"peers-wall: {dir}/metrics.csv has no rows")
last = rows[-1]
json.dump({"task": task, "seed": seed, "total_steps": int(last["global_step"]),
           "wall_s": float(last["wall_s"]), "final_episode_return_mean": float(last["episode_return_mean"]),
           "completed": False, "stopped": "wall_budget"}, open(f"{dir}/summary.json", "w"), indent=2)
PY
}

for seed in $seeds; do
  dir="$out/sb3/$task-s$seed"
  if wants sb3 && [ ! -f "$dir/done" ]; then
    rm -rf "$dir"
    SB3_WALL_S=$budget SB3_RUN_DIR=$dir "$sb3" "$root/scripts/sb3_zoo.py" "$work/ppo.yml" "$task" "$seed" \
      1000000000000 "$work/sb3.json" >"$work/sb3.log" 2>&1 || { tail -n 20 "$work/sb3.log" >&2; exit 1; }
    mv "$work/sb3.json" "$dir/sb3.json"
    summarize "$dir" "$task" "$seed" && touch "$dir/done"
  fi
  if wants sb3; then echo "peers-wall: SB3 $task seed $seed: $(tail -n 1 "$dir/metrics.csv")"; fi

  dir="$out/sample-factory/$task-s$seed"
  if wants sf && [ ! -f "$dir/done" ]; then
    rm -rf "$dir" && mkdir -p "$dir"
    began=$(date +%s.%N)
    # SF 2.1.1's --train_for_seconds never ends a run (Runner.total_train_seconds stays 0), so
    # the budget is timeout's: SIGINT ends its event loop, which saves and stops its workers.
    rc=0
    timeout --signal=INT --kill-after=60 "$budget" "$sf" -m sf_examples.mujoco.train_mujoco \
      --env="$sf_env" --num_workers=2 --device=cpu --seed="$seed" --experiment="$task-s$seed" \
      --train_dir="$work/sf" >"$dir/sf.log" 2>&1 || rc=$?
    [ "$rc" = 0 ] || [ "$rc" = 124 ] || { tail -n 20 "$dir/sf.log" >&2; exit 1; }
    # Its log's report lines ("[time][pid] Fps is … Total num frames: N." then "Avg episode
    # reward: [(0, 'R')]", R over its last 100 episodes), timed from this process's start.
    "$sf" - "$dir" "$began" "$task" "$seed" <<'PY'
import datetime, re, sys
dir, began, task, seed = sys.argv[1], float(sys.argv[2]), sys.argv[3], sys.argv[4]
stamp = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]")
frames, rows = None, []
for line in open(f"{dir}/sf.log", errors="replace"):
    line = re.sub(r"\x1b\[[0-9;]*m", "", line)
    m = stamp.match(line)
    if not m:
        continue
    t = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() - began
    if (f := re.search(r"Total num frames: (\d+)", line)):
        frames = int(f.group(1))
    elif (r := re.search(r"Avg episode reward: \[\(0, '([-0-9.naninf]+)'\)\]", line)) and frames is not None:
        rows.append((frames, t, float(r.group(1))))
if not rows:
    sys.exit(f"peers-wall: Sample Factory's log {dir}/sf.log has no reward lines")
with open(f"{dir}/config.toml", "w") as f:
    f.write(f'task = "{task}"\nseed = {seed}\n')
# SF logs no episode count: its mean is over its last ≤ 100 episodes (stats_avg), written as 100
# so results --thresholds takes every row; a crossing in SF's first 100 episodes would count early.
with open(f"{dir}/metrics.csv", "w") as f:
    f.write("iteration,global_step,wall_s,episode_return_mean,episodes\n")
    for i, (frames, t, r) in enumerate(rows, 1):
        f.write(f"{i},{frames},{t:.3f},{r},100\n")
PY
    summarize "$dir" "$task" "$seed" && touch "$dir/done"
  fi
  if wants sf; then echo "peers-wall: Sample Factory $task seed $seed: $(tail -n 1 "$dir/metrics.csv")"; fi
done
