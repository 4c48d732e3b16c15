#!/usr/bin/env bash
# Re-records tests/fixtures/dm_control/ with dm_control's own suite tasks, dm-control 1.0.50 and
# mujoco 3.17.0 installed into a throwaway venv (deleted afterwards).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$(mktemp -d)
trap 'rm -rf "$venv"' EXIT
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet dm-control==1.0.50 mujoco==3.17.0
MUJOCO_GL=disable "$venv/bin/python" "$here/record_rewards.py" "$here/../fixtures/dm_control"
