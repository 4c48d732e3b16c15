#!/usr/bin/env bash
# Stable-Baselines3 on the Python package (python/tests/test_sb3.py): builds the wheel, installs
# it with SB3 2.9.2 and torch (pinned; a large download) into a venv under target/, and runs the
# SB3 tests. Minutes; not part of `make test` (whose venv has no torch, so there they skip).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
wheel=$(scripts/wheel.sh | tail -1)
source scripts/peers-venvs.sh
SB3_VENV=${SB3_VENV:-target/python-sb3-venv} sb3_venv target "pytest==9.2.0"
"$venv/bin/pip" install --quiet --force-reinstall --no-deps "$wheel"
"$venv/bin/python" -m pytest -q -p no:cacheprovider -W ignore::UserWarning python/tests/test_sb3.py
