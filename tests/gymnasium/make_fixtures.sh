#!/usr/bin/env bash
# Regenerates tests/fixtures/gymnasium/*.json with the real Gymnasium 1.4.0 + MuJoCo 3.17.0,
# installed into a throwaway venv (deleted afterwards).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$(mktemp -d)
trap 'rm -rf "$venv"' EXIT
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet "gymnasium[mujoco]==1.4.0" mujoco==3.17.0
"$venv/bin/python" "$here/make_fixtures.py" "$here/../fixtures/gymnasium"
