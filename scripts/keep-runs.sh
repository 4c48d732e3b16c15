#!/usr/bin/env bash
# Keeps a suite's runs small enough to commit (docs/results/runs/), so that a result reported
# from them can be tabulated and drawn again without the runs, and a suite that spans sessions
# (Humanoid's 30-minute runs) can be reported as one. Per run dir of SUITE with a summary.json:
# config.toml, summary.json and eval.json as they are, and metrics.csv reduced to about ROWS
# rows (default 200: evenly spaced, the last, and the row of each threshold crossing that
# summary.json recorded, so `orchestrator results DEST --thresholds` gives the same crossings)
# and to the columns below (other than the return, rounded to 6 significant digits).
#
#   scripts/keep-runs.sh SUITE DEST [ROWS]
#   scripts/keep-runs.sh runs/time-to-score docs/results/runs/time-to-score
set -euo pipefail
suite=${1:?usage: keep-runs.sh SUITE DEST [ROWS]}
dest=${2:?usage: keep-runs.sh SUITE DEST [ROWS]}
rows=${3:-200}
[ -d "$suite" ] || { echo "keep-runs: no suite directory $suite" >&2; exit 2; }
python3 - "$suite" "$dest" "$rows" <<'PY'
import csv, json, os, shutil, sys
suite, dest, rows = sys.argv[1], sys.argv[2], int(sys.argv[3])
columns = ["iteration", "global_step", "wall_s", "episode_return_mean", "episode_length_mean",
           "episodes", "approx_kl", "clip_frac", "value_loss", "entropy", "lr", "std",
           "steps_per_s", "eval_global_step", "eval_return_mean"]
exact = {"iteration", "global_step", "episodes", "episode_return_mean", "eval_global_step",
         "eval_return_mean"}
kept = 0
for name in sorted(os.listdir(suite)):
    src = os.path.join(suite, name)
    if not os.path.isfile(os.path.join(src, "summary.json")):
        continue
    summary = json.load(open(os.path.join(src, "summary.json")))
    crossings = {t["training"]["step"] for t in summary.get("thresholds", []) if t.get("training")}
    with open(os.path.join(src, "metrics.csv"), newline="") as f:
        table = list(csv.DictReader(f))
    if not table:
        sys.exit(f"keep-runs: {src}/metrics.csv has no rows")
    have = [c for c in columns if c in table[0]]
    every = max(1, len(table) // rows)
    out = os.path.join(dest, name)
    os.makedirs(out, exist_ok=True)
    for file in ("config.toml", "summary.json", "eval.json"):
        if os.path.isfile(os.path.join(src, file)):
            shutil.copyfile(os.path.join(src, file), os.path.join(out, file))
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(have)
        for i, row in enumerate(table):
            if i % every and i != len(table) - 1 and int(row["global_step"]) not in crossings:
                continue
            w.writerow([row[c] if c in exact or row[c] == "" else f"{float(row[c]):.6g}" for c in have])
    kept += 1
if not kept:
    sys.exit(f"keep-runs: no run dir with a summary.json in {suite}")
print(f"keep-runs: {kept} runs of {suite} in {dest}")
PY
