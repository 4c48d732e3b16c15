#!/usr/bin/env bash
# Regenerates tests/fixtures/ppo/update.json with the numpy reference of one PPO update,
# numpy installed into a throwaway venv (deleted afterwards).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$(mktemp -d)
trap 'rm -rf "$venv"' EXIT
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet numpy==2.2.6
"$venv/bin/python" "$here/ppo_update.py" "$here/../fixtures/ppo"
