#!/usr/bin/env bash
# Stable-Baselines3 2.9.2 itself with rl-baselines3-zoo 2.9.2's PPO entry on Gymnasium 1.4.0's v5
# task, seed by seed (scripts/sb3_zoo.py), the peer `up --zoo` is measured against: each seed's
# OUT/sb3-<task>-s<seed>.json has the last 100 training episodes' mean return, 10 deterministic
# evaluation episodes and the wall time. The peer installs from PyPI into a throwaway venv
# (SB3_VENV=DIR keeps and reuses one); the zoo file comes from its wheel, pinned by hash
# (tests/zoo/requirements.txt). One run at a time; torch on one thread, as rl-zoo's CPU runs.
# OUT/results.csv then holds every seed's row in the suite's per-seed format (task, seed, final,
# eval, wall_s, steps, status), so `orchestrator results EMPTY_DIR --merge OUT/results.csv`
# tabulates SB3 exactly as our runs are (mean, IQM, bootstrap CIs).
#
#   scripts/sb3-zoo.sh TASK OUT [SEEDS] [STEPS]
#   scripts/sb3-zoo.sh HalfCheetah runs/sb3 "1 2 3 4 5" 1000000
#   SB3_OBS_STATS=rollout scripts/sb3-zoo.sh …   (VecNormalize with our actors' timing: a diagnosis)
set -euo pipefail
task=${1:?usage: sb3-zoo.sh TASK OUT [SEEDS] [STEPS]}
out=${2:?usage: sb3-zoo.sh TASK OUT [SEEDS] [STEPS]}
seeds=${3:-"1 2 3 4 5"}
steps=${4:-1000000}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$out"
source "$root/scripts/peers-venvs.sh"
sb3_venv "$work"
zoo_ppo_yml "$work"
for seed in $seeds; do
  result="$out/sb3-$task-s$seed.json"
  [ -f "$result" ] && continue
  "$venv/bin/python" "$root/scripts/sb3_zoo.py" "$work/ppo.yml" "$task" "$seed" "$steps" "$result.tmp"
  mv "$result.tmp" "$result"
done
python3 - "$out" <<'PY'
import glob, json, sys
rows = [json.load(open(f)) for f in sorted(glob.glob(sys.argv[1] + "/sb3-*.json"))]
with open(sys.argv[1] + "/results.csv", "w") as f:
    f.write("task,seed,final,eval,wall_s,steps,status\n")
    for r in sorted(rows, key=lambda r: (r["task"], r["seed"])):
        task = r["task"].removesuffix("-v5")
        f.write(f'{task},{r["seed"]},{r["final_episode_return_mean"]:.3f},{r["eval_return_mean"]:.3f},'
                f'{r["wall_s"]:.1f},{r["steps"]},completed\n')
PY
