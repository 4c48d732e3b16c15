#!/usr/bin/env bash
# End-to-end env-steps/s on Hopper against Stable-Baselines3 and Sample Factory, measured in one
# run on this machine, one program at a time (each gets both cores):
#   ours:  `orchestrator up --actors 2 --task Hopper` (configs/default.toml), 1M steps, synchronous
#          (max_policy_lag = 0) and pipelined (max_policy_lag = 1, pipelined = true), both
#          deterministic;
#   SB3:   PPO("MlpPolicy") with its defaults (the same 2048-step rollouts, 10 epochs, batch 64)
#          on one Hopper-v4 env, SB3_STEPS steps;
#   SF:    `sf_examples.mujoco.train_mujoco --env=mujoco_hopper --num_workers=2 --device=cpu`
#          (its own MuJoCo defaults), SF_STEPS steps; its closing "FPS" figure.
# The peers install from PyPI into throwaway venvs (scripts/peers-venvs.sh; PEERS_VENV=DIR keeps
# and reuses them, DIR/sb3 and DIR/sf). Both run Hopper-v4, the same model and frame skip as our
# v5 (SF's Gymnasium 0.29 has no v5). The last line is JSON.
#
#   scripts/peers.sh                  # after `make build`
#   SB3_STEPS=50000 SF_STEPS=300000 scripts/peers.sh
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin="$root/target/release/orchestrator"
[ -x "$bin" ] || { echo "peers: build first (make build)" >&2; exit 1; }
sb3_steps=${SB3_STEPS:-100000}
sf_steps=${SF_STEPS:-500000}
work=$(mktemp -d)
venvs=${PEERS_VENV:-"$work/venvs"}
trap 'rm -rf "$work"' EXIT
# Two venvs, as their pins differ (scripts/peers-venvs.sh).
source "$root/scripts/peers-venvs.sh"
SB3_VENV=${SB3_VENV:-"$venvs/sb3"} sb3_venv "$work"
py="$venv/bin/python"
SF_VENV=${SF_VENV:-"$venvs/sf"} sf_venv "$work"
sf="$venv/bin/python"

ours() { # MODE SETTINGS...: one 1M-step run; prints steps/s
  local mode=$1; shift
  "$bin" up --actors 2 --task Hopper --total-steps 1000000 --run-dir "$work/ours-$mode" \
    --name "peers-$$-$mode" "$@" >"$work/ours-$mode.log" 2>&1
  "$py" -c 'import json,sys; s=json.load(open(sys.argv[1])); print(s["total_steps"]/s["wall_s"], s["wall_s"])' \
    "$work/ours-$mode/summary.json"
}
read -r sync_sps sync_wall < <(ours sync)
read -r pipe_sps pipe_wall < <(ours pipelined --set max_policy_lag=1 --set pipelined=true)

sb3_sps=$("$py" - "$sb3_steps" <<'PY'
import sys, time
import gymnasium as gym
from stable_baselines3 import PPO
steps = int(sys.argv[1])
model = PPO("MlpPolicy", gym.make("Hopper-v4"), device="cpu", verbose=0, seed=1)
start = time.time()
model.learn(steps)
print(steps / (time.time() - start))
PY
)

"$sf" -m sf_examples.mujoco.train_mujoco --env=mujoco_hopper --num_workers=2 --device=cpu \
  --train_for_env_steps="$sf_steps" --experiment=peers --train_dir="$work/sf" >"$work/sf.log" 2>&1
sf_sps=$(grep -o 'FPS: [0-9.]*' "$work/sf.log" | tail -n 1 | cut -d' ' -f2)
[ -n "$sf_sps" ] || { echo "peers: Sample Factory printed no FPS; its log:" >&2; tail -n 30 "$work/sf.log" >&2; exit 1; }

version() { "$1" -c 'import importlib.metadata as m, sys; print(", ".join(f"{p} {m.version(p)}" for p in sys.argv[1:]))' "${@:2}"; }
versions="$(version "$py" stable-baselines3 torch gymnasium mujoco); $(version "$sf" sample-factory torch gymnasium mujoco)"
"$py" - "$sync_sps" "$sync_wall" "$pipe_sps" "$pipe_wall" "$sb3_sps" "$sf_sps" "$versions" <<'PY'
import json, sys
sync, sync_wall, pipe, pipe_wall, sb3, sf = map(float, sys.argv[1:7])
print(f"Hopper env-steps/s on this machine, one program at a time ({sys.argv[7]}):")
print(f"  ours, synchronous:  {sync:8.0f}  ({sync_wall:.1f} s per 1M)  {sync / sb3:5.1f}x SB3  {sync / sf:4.2f}x SF")
print(f"  ours, pipelined:    {pipe:8.0f}  ({pipe_wall:.1f} s per 1M)  {pipe / sb3:5.1f}x SB3  {pipe / sf:4.2f}x SF")
print(f"  Stable-Baselines3:  {sb3:8.0f}")
print(f"  Sample Factory:     {sf:8.0f}")
print(json.dumps({"ours_sync_steps_per_s": sync, "ours_sync_wall_s": sync_wall,
                  "ours_pipelined_steps_per_s": pipe, "ours_pipelined_wall_s": pipe_wall,
                  "sb3_steps_per_s": sb3, "sf_steps_per_s": sf,
                  "sync_vs_sb3": sync / sb3, "sync_vs_sf": sync / sf,
                  "pipelined_vs_sb3": pipe / sb3, "pipelined_vs_sf": pipe / sf,
                  "versions": sys.argv[7]}))
PY
