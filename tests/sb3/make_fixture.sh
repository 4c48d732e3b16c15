#!/usr/bin/env bash
# Regenerates tests/fixtures/sb3/update.json with Stable-Baselines3 2.9.2's own PPO update
# (tests/sb3/sb3_update.py), SB3 and torch installed into a throwaway venv (deleted afterwards;
# SB3_VENV=DIR keeps and reuses one, as scripts/sb3-zoo.sh does). The zoo entries come from
# rl_zoo3 2.9.2's wheel, pinned by hash (tests/zoo/requirements.txt).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
venv=${SB3_VENV:-"$work/venv"}
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "stable-baselines3==2.9.2" "torch==2.16.0" "numpy==2.4.6" \
    "gymnasium[mujoco]==1.4.0" "mujoco==3.17.0" "PyYAML==6.0.5"
fi
python3 -m pip download --quiet --no-deps --require-hashes -r "$here/../zoo/requirements.txt" -d "$work"
python3 -c 'import sys, zipfile, glob; z = zipfile.ZipFile(glob.glob(sys.argv[1] + "/rl_zoo3-2.9.2-*.whl")[0]); open(sys.argv[1] + "/ppo.yml", "wb").write(z.read("rl_zoo3/hyperparams/ppo.yml"))' "$work"
"$venv/bin/python" "$here/sb3_update.py" "$work/ppo.yml" "$here/../fixtures/sb3"
