#!/usr/bin/env bash
# Regenerates tests/fixtures/gymnasium/*.json with the real Gymnasium 1.4.0 + MuJoCo 3.17.0,
# installed into a throwaway venv (deleted afterwards).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# Every built-in task (actor/tasks/*.toml), as the actor lists them.
mapfile -t tasks < <(cd "$here/../.." && cargo run --quiet -p actor -- tasks --names)
[ "${#tasks[@]}" -gt 0 ] || { echo "make_fixtures: actor tasks --names listed no task" >&2; exit 1; }
venv=$(mktemp -d)
trap 'rm -rf "$venv"' EXIT
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet "gymnasium[mujoco]==1.4.0" mujoco==3.17.0
"$venv/bin/python" "$here/make_fixtures.py" "$here/../fixtures/gymnasium" "${tasks[@]}"
