#!/usr/bin/env bash
# Regenerates tests/fixtures/sb3/update.json with Stable-Baselines3 2.9.2's own PPO update
# (tests/sb3/sb3_update.py), SB3 and torch installed into a throwaway venv (deleted afterwards;
# SB3_VENV=DIR keeps and reuses one, as scripts/sb3-zoo.sh does). The zoo entries come from
# rl_zoo3 2.9.2's wheel, pinned by hash (tests/zoo/requirements.txt).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
source "$here/../../scripts/peers-venvs.sh"
sb3_venv "$work"
zoo_ppo_yml "$work"
"$venv/bin/python" "$here/sb3_update.py" "$work/ppo.yml" "$here/../fixtures/sb3"
