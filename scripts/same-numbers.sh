#!/usr/bin/env bash
# Checks that two builds learn identically: the same runs with each build's binaries, then
# metrics.csv compared with the wall-clock columns left out: those whose names end in `_s`
# (orchestrator::run::metrics::WALL_CLOCK_COLUMNS, which a unit test holds to that rule). A change that is not meant to change
# learning must pass this (CONTRIBUTING.md).
#
#   scripts/same-numbers.sh OLD_BIN_DIR NEW_BIN_DIR [STEPS]
#
# OLD_BIN_DIR and NEW_BIN_DIR each hold orchestrator, learner and actor (e.g. a copy of an older
# target/release and target/release). STEPS defaults to 100000. Runs go to $OUT (default a temp
# dir, removed unless KEEP=1). ZOO=ppo.yml (rl-zoo's file) adds rl-zoo's HalfCheetah and Swimmer
# recipes through `up --zoo` (joint clipping, 256-wide ReLU networks, four actors in lockstep).
# Exit 0 when every case is identical, 1 otherwise.
set -euo pipefail
old=${1:?usage: same-numbers.sh OLD_BIN_DIR NEW_BIN_DIR [STEPS]}
new=${2:?usage: same-numbers.sh OLD_BIN_DIR NEW_BIN_DIR [STEPS]}
steps=${3:-100000}
out=${OUT:-$(mktemp -d -t same-numbers-XXXXXX)}
mkdir -p "$out"
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$out"' EXIT

# name | task | actors | extra --set pairs
cases=(
  "hopper-2-sync|Hopper|2|max_policy_lag=0"
  "hopper-3-sync|Hopper|3|max_policy_lag=0"
  "hopper-2-pipelined|Hopper|2|max_policy_lag=1 pipelined=true"
  "hopper-3-pipelined|Hopper|3|max_policy_lag=1 pipelined=true"
  "ant-2-sync|Ant|2|max_policy_lag=0"
  "ant-2-pipelined|Ant|2|max_policy_lag=1 pipelined=true"
  "humanoid-2-sync|Humanoid|2|max_policy_lag=0"
  "humanoid-2-pipelined|Humanoid|2|max_policy_lag=1 pipelined=true"
)
# An actor count of "zoo": the entry's n_envs, through --zoo.
[ -n "${ZOO:-}" ] && cases+=("halfcheetah-zoo|HalfCheetah|zoo|" "swimmer-zoo|Swimmer|zoo|")

strip() {
  python3 - "$1" <<'PY'
import csv, sys
rows = list(csv.reader(open(sys.argv[1])))
keep = [i for i, c in enumerate(rows[0]) if not c.endswith("_s")]
for r in rows:
    print(",".join(r[i] for i in keep))
PY
}

fail=0
for c in "${cases[@]}"; do
  IFS='|' read -r name task actors sets <<<"$c"
  pairs=()
  [ -n "$sets" ] && read -r -a pairs <<<"$sets"
  args=(up --task "$task" --total-steps "$steps" --seed 1)
  if [ "$actors" = zoo ]; then args+=(--zoo "$ZOO"); else args+=(--actors "$actors"); fi
  for p in "${pairs[@]+"${pairs[@]}"}"; do args+=(--set "$p"); done
  for build in old new; do
    bin=$old; [ "$build" = new ] && bin=$new
    RUST_LOG=warn "$bin/orchestrator" "${args[@]}" --name "same-$name-$build-$$" \
      --run-dir "$out/$name-$build" >"$out/$name-$build.log" 2>&1 \
      || { echo "$name: the $build build's run failed; see $out/$name-$build.log"; fail=1; continue 2; }
  done
  rows=$(($(wc -l <"$out/$name-new/metrics.csv") - 1))
  if diff <(strip "$out/$name-old/metrics.csv") <(strip "$out/$name-new/metrics.csv") >/dev/null; then
    echo "$name: identical ($rows iterations)"
  else
    echo "$name: DIFFERENT (diff $out/$name-old/metrics.csv $out/$name-new/metrics.csv)"
    fail=1
  fi
done
exit $fail
