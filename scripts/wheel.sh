#!/usr/bin/env bash
# The Python package as a wheel (what `make wheel` runs): ppo_iox and its Rust core, abi3 for
# CPython 3.9 or newer on Linux x86-64 with glibc 2.35+ (as the release), with libmujoco.so inside it beside the extension (a
# relative rpath, as mujoco's own wheel has it) and Gymnasium's model files of the built-in tasks.
# Built by maturin from a venv under target/ (scripts/wheel-requirements.txt).
#
#   scripts/wheel.sh [OUT_DIR]      (default dist/; prints the wheel's path last)
#   PROFILE=dev scripts/wheel.sh    (the debug build's profile, as make test uses)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=$(realpath -m "${1:-$root/dist}")
profile=${PROFILE:-release}
cd "$root"
[ -f third_party/mujoco/lib/libmujoco.so ] || { echo "wheel: run scripts/setup.sh first (make setup)" >&2; exit 1; }
venv=target/wheel-venv
stamp=$venv/.requirements
if ! cmp -s scripts/wheel-requirements.txt "$stamp" 2>/dev/null; then
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r scripts/wheel-requirements.txt \
    || { echo "wheel: could not install maturin from PyPI; check that the package registry is reachable" >&2; exit 1; }
  cp scripts/wheel-requirements.txt "$stamp"
fi
assets=python/python/ppo_iox/assets
rm -rf "$assets" && mkdir -p "$assets" && cp third_party/assets/*.xml "$assets/"
mkdir -p "$out"
rm -f "$out"/ppo_iox-*.whl
# maturin repairs its copy of the extension in place (the NEEDED name of libmujoco rewritten to
# the bundled one's) and would take that copy again when cargo has nothing new to build.
rm -rf target/maturin
# maturin finds libmujoco.so through the extension's rpath (build/binaries.rs) and copies it
# into the wheel (ppo_iox.libs/), rewriting the rpath to $ORIGIN/…; patchelf does the rewrite.
PATH="$root/$venv/bin:$PATH" "$venv/bin/maturin" build --quiet --profile "$profile" \
  -m python/Cargo.toml --out "$out" --compatibility manylinux_2_35 --auditwheel repair >&2
ls "$out"/ppo_iox-*.whl
