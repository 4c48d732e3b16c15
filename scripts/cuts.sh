#!/usr/bin/env bash
# Cut after cut, repeated: the schedules of tests/tests/remote.rs's
# cut_after_cut_the_remote_actor_is_back_within_two_leases_of_the_last_heal (a short cut, a
# gap, a long cut; a long cut, a heal within a lease, a long cut; short, long, long) over mutual
# TLS, with lease_s 2 and 5, REPS times each; prints each rejoin time after the last heal and,
# per schedule and lease, the median and the largest. Root (network namespaces). Not part of
# `make test` (which runs lease_s 2 once): about 1 + 2 minutes per repetition.
#
#   scripts/cuts.sh [REPS] [OUT]     # default 5 repetitions, output in target/cuts-<stamp>.txt
set -euo pipefail
reps=${1:-5}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=${2:-$root/target/cuts-$(date +%s).txt}
cd "$root"
cargo build --workspace --bins --quiet
: >"$out"
for rep in $(seq "$reps"); do
  for lease in 2 5; do
    CUTS_ONLY=all CUTS_LEASE_S=$lease cargo test --quiet -p integration-tests --test remote cut_after_cut -- \
      --nocapture 2>&1 | grep -E 'back .* after the last heal' | tee -a "$out" || true
  done
done
python3 - "$out" <<'PY'
import re, statistics, sys
rows = {}
for line in open(sys.argv[1]):
    m = re.match(r"(?:.*?: )?([\w-]+): lease_s (\d+), cuts .*: back ([\d.]+)(ms|s) after", line)
    if m:
        t = float(m[3]) / (1000 if m[4] == "ms" else 1)
        rows.setdefault((m[1], int(m[2])), []).append(t)
print("schedule          lease_s  runs  median_s  max_s  target_s  all")
bad = 0
for (name, lease), ts in sorted(rows.items()):
    ok = max(ts) < 2 * lease
    bad += not ok
    print(f"{name:17} {lease:7} {len(ts):5} {statistics.median(ts):9.2f} {max(ts):6.2f} {2*lease:9}"
          f"  {' '.join(f'{t:.2f}' for t in ts)}{'' if ok else '  MISSED'}")
sys.exit(1 if bad or not rows else 0)
PY
