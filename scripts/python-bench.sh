#!/usr/bin/env bash
# The Python package's speed against Gymnasium's vector envs and EnvPool (docs/PERFORMANCE.md):
# builds the wheel, installs it with gymnasium[mujoco], mujoco and envpool (pinned) into a venv
# under target/, and prints one JSON line per task, number of envs and implementation, then a
# table. Minutes; not part of `make test`. Run on a quiet machine.
#
#   scripts/python-bench.sh [ARGS for python-bench.py]   (e.g. --tasks Hopper --envs 1 8)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
wheel=$(scripts/wheel.sh | tail -1)
venv=target/python-bench-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "gymnasium[mujoco]==1.4.0" mujoco==3.17.0 numpy==2.4.6
  "$venv/bin/pip" install --quiet envpool==1.2.5 || echo "python-bench: envpool did not install; measuring without it" >&2
fi
"$venv/bin/pip" install --quiet --force-reinstall --no-deps "$wheel"
grep -m1 'model name' /proc/cpuinfo >&2
echo "flags: $(grep -o -w -E 'avx512f|avx2|fma' /proc/cpuinfo | sort -u | tr '\n' ' ')" >&2
out=$(mktemp)
"$venv/bin/python" scripts/python-bench.py "$@" | tee "$out"
"$venv/bin/python" - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
impls = list(dict.fromkeys(r["impl"] for r in rows))
print("| task | envs | " + " | ".join(impls) + " |")
print("|---|---|" + "---|" * len(impls))
for task in dict.fromkeys(r["task"] for r in rows):
    for n in dict.fromkeys(r["num_envs"] for r in rows if r["task"] == task):
        got = {r["impl"]: r["steps_per_s"] for r in rows if r["task"] == task and r["num_envs"] == n}
        ours = got.get("ppo_iox")
        cells = [f"{got[i]:,.0f}" + (f" ({ours / got[i]:.1f}×)" if ours and i != "ppo_iox" else "")
                 if i in got else "—" for i in impls]
        print(f"| {task} | {n} | " + " | ".join(cells) + " |")
PY
