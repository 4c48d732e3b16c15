#!/usr/bin/env bash
# Soaks of the distributed runtime (minutes each; not part of `make test`).
#
#   scripts/soak.sh chaos  [OUT] [TOTAL_STEPS]   # 4 actors on Hopper; SIGKILLs actors every 6-10 s
#                                                #   and the learner twice; then the same run
#                                                #   without faults on seeds 1-3 (the faulted run
#                                                #   must be within 2 std of them). Default 4M steps
#                                                #   (~3.5 min per run, ~13 min in all).
#   scripts/soak.sh hang   [OUT] [TOTAL_STEPS]   # 4 actors, lease_s = 3; SIGSTOPs a random actor
#                                                #   every 6-10 s for 1-6 s (shorter and longer
#                                                #   than the lease) and the learner once for 6 s;
#                                                #   then the chaos soak's checks. Default 2M steps.
#   scripts/soak.sh memory [OUT] [TOTAL_STEPS]   # 2 actors, 10M steps; RSS of every process
#                                                #   sampled every 10 s, start vs end.
#   scripts/soak.sh hosts  [OUT] [TOTAL_STEPS]   # root: 2 local actors and two joined hosts of
#                                                #   one remote actor each, behind a link of their
#                                                #   own (network namespaces and a switch, as
#                                                #   tests/tests/remote.rs), lease_s = 3; every
#                                                #   6-10 s one of: a short cut (1 s), a long cut
#                                                #   (6-12 s), a flapping link (5 flips of 1-2 s),
#                                                #   SIGKILL of a join (started again), SIGSTOP of
#                                                #   a join for 1-6 s, SIGKILL or SIGSTOP (1-6 s)
#                                                #   of a remote actor; then the chaos soak's
#                                                #   checks and the figures (cuts, evictions,
#                                                #   rejoins, time lost against time cut). 3M steps.
#
# Each prints its figures and ends with PASS or FAIL (exit 1). Build first: make build.
set -euo pipefail
mode=${1:?usage: soak.sh chaos|hang|memory|hosts [OUT] [TOTAL_STEPS]}
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin="$root/target/release/orchestrator"
[ -x "$bin" ] || { echo "soak: build first (make build)" >&2; exit 1; }
stamp=$(date +%s)

iox_files() { { find /tmp/iceoryx2 -type f -o -type s 2>/dev/null; ls /dev/shm 2>/dev/null | grep '^iox2_' | grep -v global_mgmt; } | sort || true; }

check_run() { # DIR -> prints figures; fails on a broken invariant
  python3 - "$1" <<'PY'
import csv, glob, json, re, sys
d = sys.argv[1]
s = json.load(open(f"{d}/summary.json"))
cfg = open(f"{d}/config.toml").read()
key = lambda k: int(re.search(rf"^{k} = (\d+)", cfg, re.M).group(1))
rollout, total, chunk = key("rollout_len"), key("total_timesteps"), key("chunk_len")
actors = json.load(open(f"{d}/run.json"))["actors"]
rows = list(csv.DictReader(open(f"{d}/metrics.csv")))
steps = [int(r["global_step"]) for r in rows]
its = [int(r["iteration"]) for r in rows]
sizes = [b - a for a, b in zip([0] + steps, steps)]
gaps = sum(b - a - 1 for a, b in zip(its, its[1:]))
logs = "".join(open(f).read() for f in glob.glob(f"{d}/logs/learner*.log"))
bad = []
if not s["completed"]: bad.append("not completed")
if s["iterations"] != total // rollout: bad.append(f"{s['iterations']} iterations, want {total // rollout}")
if any(b <= a for a, b in zip(steps, steps[1:])): bad.append("global_step not strictly rising")
if any(b <= a for a, b in zip(its, its[1:])): bad.append("an iteration has two rows")
# A row after a gap covers the missing iterations too; each iteration trains on exactly one
# rollout, whatever the faults.
per = [n / (b - a) for n, a, b in zip(sizes, [0] + its, its)]
if any(p != rollout for p in per):
    bad.append(f"iteration sizes other than {rollout}: {sorted(set(per))}")
if "duplicate chunk" in logs: bad.append("the learner saw a duplicate chunk")
print(json.dumps({"dir": d, "final_return": round(s["final_episode_return_mean"], 1),
                  "wall_s": round(s["wall_s"], 1), "iterations": s["iterations"],
                  "global_step": steps[-1], "steps_beyond_rollouts": steps[-1] - rollout * its[-1],
                  "rows_missing": gaps, "actor_restarts": s["actor_restarts"],
                  "learner_restarts": s["learner_restarts"], "iterations_redone": s["iterations_redone"],
                  "chunks_stale": s["chunks_stale"], "chunks_invalid": s["chunks_invalid"],
                  "evictions": s["evictions"], "actors_given_up": s["actors_given_up"]}))
if bad:
    print("FAIL: " + "; ".join(bad)); sys.exit(1)
PY
}

# faulted_done PID OUT START BEFORE WHAT: waits for the faulted run, then checks its exit status,
# that it left no iceoryx2 file (against the list BEFORE it started) and its metrics.
faulted_done() {
  local run=$1 out=$2 start=$3 before=$4 what=$5 status=0 fail=0 after leftover
  wait "$run" || status=$?
  sleep 2
  after=$(iox_files)
  leftover=$(comm -13 <(echo "$before") <(echo "$after") | grep -c . || true)
  echo "soak: faulted run exited $status after $(( $(date +%s) - start ))s: $what; $leftover new iceoryx2 files left"
  [ "$status" -eq 0 ] || fail=1
  [ "$leftover" -eq 0 ] || { echo "FAIL: iceoryx2 files left behind:"; comm -13 <(echo "$before") <(echo "$after"); fail=1; }
  check_run "$out/faults" || fail=1
  return "$fail"
}

# against_clean OUT TOTAL: the faulted run OUT/faults against the same run without faults on
# seeds 1-3: faults make a run another sample of the same training (as another seed is), and
# Hopper's final return varies a lot from seed to seed.
against_clean() {
  local out=$1 total=$2 fail=0
  for seed in 1 2 3; do
    "$bin" up --actors 4 --task Hopper --seed "$seed" --total-steps "$total" \
      --name "clean-$stamp-s$seed" --run-dir "$out/clean-s$seed" >"$out/clean-s$seed.out" 2>&1 || fail=1
    check_run "$out/clean-s$seed" || fail=1
  done
  python3 - "$out" <<'PY' || fail=1
import json, statistics, sys
out = sys.argv[1]
f = json.load(open(f"{out}/faults/summary.json"))
clean = [json.load(open(f"{out}/clean-s{s}/summary.json")) for s in (1, 2, 3)]
rf = f["final_episode_return_mean"]
rc = [c["final_episode_return_mean"] for c in clean]
mean, std = statistics.mean(rc), statistics.stdev(rc)
# Within noise: at most two standard deviations of the clean seeds from their mean (the std
# floored at 10% of the mean, so three close seeds don't make the band vanish).
band = 2 * max(std, 0.1 * abs(mean))
ok = abs(rf - mean) <= band
print(f"soak: final return with faults {rf:.1f} (seed 1); without faults, seeds 1-3: "
    f"{', '.join(f'{r:.1f}' for r in rc)} (mean {mean:.1f}, sample std {std:.1f}); "
    f"{(rf - mean) / max(std, 1e-9):+.2f} std from their mean; "
    f"wall {f['wall_s']:.0f}s against {clean[0]['wall_s']:.0f}s for seed 1 without faults: "
    f"{'within noise' if ok else 'OUTSIDE NOISE'} (|faulted - mean| <= {band:.0f})")
sys.exit(0 if ok else 1)
PY
  return "$fail"
}

case "$mode" in
chaos)
  out=${2:-"$root/runs/soak/chaos-$stamp"}
  total=${3:-4000000}
  mkdir -p "$out"
  before=$(iox_files)
  name="chaos-$stamp"
  "$bin" up --actors 4 --task Hopper --seed 1 --total-steps "$total" --name "$name" \
    --run-dir "$out/faults" >"$out/faults.out" 2>&1 &
  run=$!
  actor_kills=0; learner_kills=0; declare -A recent
  start=$(date +%s)
  while kill -0 "$run" 2>/dev/null; do
    sleep $((6 + RANDOM % 5))
    step=$(tail -n 1 "$out/faults/metrics.csv" 2>/dev/null | cut -d, -f2)
    [[ "$step" =~ ^[0-9]+$ ]] || step=0
    # The learner at 1/3 and 2/3 of the run.
    if { [ "$learner_kills" -eq 0 ] && [ "$step" -gt $((total / 3)) ]; } ||
       { [ "$learner_kills" -eq 1 ] && [ "$step" -gt $((2 * total / 3)) ]; }; then
      if pkill -KILL -f "learner --run $name" ; then
        learner_kills=$((learner_kills + 1)); echo "soak: t=$(( $(date +%s) - start ))s SIGKILL learner"
      fi
      continue
    fi
    # A random actor, at most 3 times a minute each (the orchestrator gives up at 5).
    k=$((RANDOM % 4)); now=$(date +%s)
    times=(${recent[$k]:-}); keep=()
    for t in "${times[@]}"; do [ $((now - t)) -lt 60 ] && keep+=("$t"); done
    [ "${#keep[@]}" -ge 3 ] && { recent[$k]="${keep[*]}"; continue; }
    if pkill -KILL -f "actor --run $name --index $k\$" ; then
      actor_kills=$((actor_kills + 1)); keep+=("$now"); echo "soak: t=$((now - start))s SIGKILL actor $k"
    fi
    recent[$k]="${keep[*]}"
  done
  fail=0
  faulted_done "$run" "$out" "$start" "$before" "$actor_kills actor kills, $learner_kills learner kills" || fail=1
  python3 - "$out/faults/summary.json" "$actor_kills" "$learner_kills" <<'PY' || fail=1
import json, sys
s = json.load(open(sys.argv[1])); a, l = int(sys.argv[2]), int(sys.argv[3])
ok = s["actor_restarts"] == a and s["learner_restarts"] == l
print(f"soak: restarts counted {s['actor_restarts']} actor / {s['learner_restarts']} learner for {a} / {l} kills: {'ok' if ok else 'MISMATCH'}")
sys.exit(0 if ok else 1)
PY
  logged=$(grep -c "exited (signal: 9" "$out/faults.out" || true)
  echo "soak: kills logged by the orchestrator: $logged"
  [ "$logged" -eq $((actor_kills + learner_kills)) ] || { echo "FAIL: $logged kills logged, $((actor_kills + learner_kills)) made"; fail=1; }
  against_clean "$out" "$total" || fail=1
  [ "$fail" -eq 0 ] && echo PASS || { echo FAIL; exit 1; }
  ;;
hang)
  out=${2:-"$root/runs/soak/hang-$stamp"}
  total=${3:-2000000}
  lease=3
  mkdir -p "$out"
  before=$(iox_files)
  name="hang-$stamp"
  "$bin" up --actors 4 --task Hopper --seed 1 --total-steps "$total" --name "$name" \
    --set lease_s=$lease --run-dir "$out/faults" >"$out/faults.out" 2>&1 &
  run=$!
  stops=0; short=0; long=0; stopped_s=0; learner_stops=0
  start=$(date +%s)
  while kill -0 "$run" 2>/dev/null; do
    sleep $((6 + RANDOM % 5))
    step=$(tail -n 1 "$out/faults/metrics.csv" 2>/dev/null | cut -d, -f2)
    [[ "$step" =~ ^[0-9]+$ ]] || step=0
    if [ "$learner_stops" -eq 0 ] && [ "$step" -gt $((total / 2)) ]; then
      # The learner, once, for twice the lease: it must be evicted and restarted.
      if pkill -STOP -f "learner --run $name"; then
        learner_stops=1; echo "soak: t=$(( $(date +%s) - start ))s SIGSTOP learner for $((2 * lease)) s"
        sleep $((2 * lease)); pkill -CONT -f "learner --run $name" || true
      fi
      continue
    fi
    # A random actor, for 1-6 s: up to 2 s the lease holds (no eviction), from 4 s it cannot.
    k=$((RANDOM % 4)); d=$((1 + RANDOM % 6))
    if pkill -STOP -f "actor --run $name --index $k\$"; then
      stops=$((stops + 1)); stopped_s=$((stopped_s + d))
      [ "$d" -le $((lease - 1)) ] && short=$((short + 1))
      [ "$d" -ge $((lease + 1)) ] && long=$((long + 1))
      echo "soak: t=$(( $(date +%s) - start ))s SIGSTOP actor $k for ${d} s"
      sleep "$d"; pkill -CONT -f "actor --run $name --index $k\$" || true
    fi
  done
  fail=0
  faulted_done "$run" "$out" "$start" "$before" "$stops actor stops ($short within the lease, $long past it, ${stopped_s} s stopped in all), $learner_stops learner stop" || fail=1
  python3 - "$out/faults/summary.json" "$stops" "$long" "$learner_stops" <<'PY' || fail=1
import json, sys
s = json.load(open(sys.argv[1])); stops, long, learner = map(int, sys.argv[2:])
# Every stop past the lease is evicted, none within it, and only evictions restart anything
# (a stop and SIGCONT within the lease leave the process as it was).
ev, lr = s["evictions"], s["learner_restarts"]
ok = long + learner <= ev <= stops + learner and lr == learner and s["actor_restarts"] == ev - learner
print(f"soak: evictions {ev} for {long} actor stops past the lease (of {stops}) and {learner} learner stop; "
      f"learner restarts {lr}, actor restarts {s['actor_restarts']}: {'ok' if ok else 'MISMATCH'}")
sys.exit(0 if ok else 1)
PY
  against_clean "$out" "$total" || fail=1
  [ "$fail" -eq 0 ] && echo PASS || { echo FAIL; exit 1; }
  ;;
memory)
  out=${2:-"$root/runs/soak/memory-$stamp"}
  total=${3:-10000000}
  mkdir -p "$out"
  name="memsoak-$stamp"
  "$bin" up --actors 2 --task Hopper --seed 1 --total-steps "$total" --name "$name" \
    --run-dir "$out/run" >"$out/run.out" 2>&1 &
  run=$!
  echo "t_s,orchestrator_kb,learner_kb,actor0_kb,actor1_kb" >"$out/rss.csv"
  rss() { local p; p=$(pgrep -f "$1" | head -n 1); [ -n "$p" ] && awk '/VmRSS/ {print $2}' "/proc/$p/status" 2>/dev/null || echo 0; }
  start=$(date +%s)
  while kill -0 "$run" 2>/dev/null; do
    sleep 10
    echo "$(( $(date +%s) - start )),$(awk '/VmRSS/ {print $2}' "/proc/$run/status" 2>/dev/null || echo 0),$(rss "learner --run $name"),$(rss "actor --run $name --index 0\$"),$(rss "actor --run $name --index 1\$")" >>"$out/rss.csv"
  done
  status=0; wait "$run" || status=$?
  fail=0
  [ "$status" -eq 0 ] || fail=1
  check_run "$out/run" || fail=1
  python3 - "$out/rss.csv" <<'PY' || fail=1
import csv, sys
rows = [r for r in csv.DictReader(open(sys.argv[1])) if all(int(v) > 0 for v in r.values())]
if len(rows) < 4: print("FAIL: too few RSS samples"); sys.exit(1)
start, end = rows[1], rows[-1]  # skip the first sample: start-up
ok = True
for p in ["orchestrator_kb", "learner_kb", "actor0_kb", "actor1_kb"]:
    a, b = int(start[p]), int(end[p]); peak = max(int(r[p]) for r in rows[1:])
    flat = b <= a * 1.05 + 2048
    ok &= flat
    print(f"soak: {p[:-3]:12} RSS {a/1024:7.1f} MB at {start['t_s']} s -> {b/1024:7.1f} MB at {end['t_s']} s (peak {peak/1024:.1f}): {'flat' if flat else 'GROWS'}")
sys.exit(0 if ok else 1)
PY
  [ "$fail" -eq 0 ] && echo PASS || { echo FAIL; exit 1; }
  ;;
hosts)
  out=${2:-"$root/runs/soak/hosts-$stamp"}
  total=${3:-3000000}
  lease=3
  mkdir -p "$out"
  before=$(iox_files)
  name="hosts-$stamp"
  ns=(ppo-soak-$stamp-l ppo-soak-$stamp-j ppo-soak-$stamp-s)
  cleanup() { for n in "${ns[@]}"; do ip netns del "$n" 2>/dev/null || true; done; }
  trap cleanup EXIT
  for n in "${ns[@]}"; do ip netns add "$n"; ip -n "$n" link set lo up; done
  ip -n "${ns[2]}" link add br0 type bridge
  for side in "0 vl 127.1.0.1 127.1.0.2" "1 vj 127.1.0.2 127.1.0.1"; do
    read -r i port addr peer <<<"$side"
    ip link add "$port" netns "${ns[$i]}" type veth peer name "s$port" netns "${ns[2]}"
    ip -n "${ns[2]}" link set "s$port" master br0
    ip -n "${ns[2]}" link set "s$port" up
    ip netns exec "${ns[$i]}" sysctl -qw net.ipv4.conf.all.route_localnet=1 "net.ipv4.conf.$port.route_localnet=1"
    ip -n "${ns[$i]}" addr add "$addr/32" dev "$port"
    ip -n "${ns[$i]}" link set "$port" up
    ip -n "${ns[$i]}" route add "$peer/32" dev "$port"
  done
  ip -n "${ns[2]}" link set br0 up
  cut() { ip -n "${ns[2]}" link set br0 down; }
  heal() { ip -n "${ns[2]}" link set br0 up; }
  endpoint="tcp/127.1.0.1:7447"
  ip netns exec "${ns[0]}" "$bin" up --actors 2 --task Hopper --seed 1 --total-steps "$total" \
    --name "$name" --set lease_s=$lease --listen "$endpoint" --remote-actors 2 \
    --run-dir "$out/faults" >"$out/faults.out" 2>&1 &
  run=$!
  while [ ! -f "$out/faults/remote/credentials.toml" ]; do sleep 0.2; done; sleep 1
  creds=$(cat "$out/faults/remote/credentials.toml")
  join() { # HOST INDEX: a joined host in namespaces of its own, behind the link
    CREDS="$creds" ip netns exec "${ns[1]}" unshare --mount --pid --fork --mount-proc --kill-child=SIGKILL \
      sh -c "mount -t tmpfs tmpfs /dev/shm; mount -t tmpfs tmpfs /tmp; umask 077; printf '%s' \"\$CREDS\" > /tmp/c.toml;
             exec $bin join --connect $endpoint --run $name --credentials /tmp/c.toml --host $1 --actors 1 --index-base $2" \
      >>"$out/join-$1.out" 2>&1 &
  }
  join hosta 2; join hostb 3
  declare -A counts=()
  cut_s=0
  start=$(date +%s)
  remote_actor() { pgrep -f "actor --run $name --index $((2 + RANDOM % 2))\$" | head -n 1; }
  while kill -0 "$run" 2>/dev/null; do
    sleep $((6 + RANDOM % 5))
    kill -0 "$run" 2>/dev/null || break
    t=$(( $(date +%s) - start )); host=$([ $((RANDOM % 2)) -eq 0 ] && echo hosta || echo hostb)
    case $((RANDOM % 7)) in
    0) cut; sleep 1; heal; cut_s=$((cut_s + 1)); counts[short_cuts]=$((${counts[short_cuts]:-0} + 1)); echo "soak: t=${t}s cut 1 s" ;;
    1) d=$((2 * lease + RANDOM % (2 * lease + 1))); cut; sleep "$d"; heal; cut_s=$((cut_s + d))
       counts[long_cuts]=$((${counts[long_cuts]:-0} + 1)); echo "soak: t=${t}s cut ${d} s" ;;
    2) for f in 1 2 3 4 5; do cut; d=$((1 + RANDOM % 2)); sleep "$d"; heal; cut_s=$((cut_s + d)); sleep $((1 + RANDOM % 2)); done
       counts[flaps]=$((${counts[flaps]:-0} + 1)); echo "soak: t=${t}s flapping link" ;;
    3) if pkill -KILL -f "^$bin join --connect $endpoint --run $name --credentials /tmp/c.toml --host $host "; then
         sleep 1; join "$host" "$([ "$host" = hosta ] && echo 2 || echo 3)"
         counts[join_kills]=$((${counts[join_kills]:-0} + 1)); echo "soak: t=${t}s SIGKILL join of $host, started again"; fi ;;
    4) d=$((1 + RANDOM % 6))
       if pkill -STOP -f "^$bin join --connect $endpoint --run $name --credentials /tmp/c.toml --host $host "; then
         sleep "$d"; pkill -CONT -f "^$bin join --connect $endpoint --run $name --credentials /tmp/c.toml --host $host " || true
         counts[join_stops]=$((${counts[join_stops]:-0} + 1)); echo "soak: t=${t}s SIGSTOP join of $host for ${d} s"; fi ;;
    5) p=$(remote_actor); [ -n "$p" ] && kill -KILL "$p" && counts[remote_actor_kills]=$((${counts[remote_actor_kills]:-0} + 1)) && echo "soak: t=${t}s SIGKILL remote actor $p" ;;
    6) p=$(remote_actor); d=$((1 + RANDOM % 6))
       if [ -n "$p" ] && kill -STOP "$p"; then sleep "$d"; kill -CONT "$p" || true
         counts[remote_actor_stops]=$((${counts[remote_actor_stops]:-0} + 1)); echo "soak: t=${t}s SIGSTOP remote actor $p for ${d} s"; fi ;;
    esac
  done
  heal
  fail=0
  faults=""; for k in "${!counts[@]}"; do faults+="$k=${counts[$k]} "; done
  faulted_done "$run" "$out" "$start" "$before" "${faults}(${cut_s} s cut in all)" || fail=1
  sleep 5
  for h in hosta hostb; do
    echo "soak: join of $h: $(grep -c 'the run ended' "$out/join-$h.out" || true) saw the run end, $(grep -c 'answers again' "$out/join-$h.out" || true) links back"
  done
  pgrep -f "join --connect $endpoint --run $name" >/dev/null && { echo "FAIL: a join still runs"; fail=1; }
  rejoins=$(grep -cE "actor [23] \(pid [0-9]+ on host[ab]\) joined" "$out/faults.out" || true)
  python3 - "$out/faults/summary.json" "$rejoins" "$cut_s" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); rejoins, cut_s = int(sys.argv[2]), int(sys.argv[3])
print(f"soak: {s['evictions']} evictions, {rejoins - 2} rejoins of remote actors after the first two, "
      f"{s['chunks_invalid']} chunks refused (evicted senders), {s['errors']} errors; "
      f"{cut_s} s of cut link in {s['wall_s']:.0f} s")
PY
  against_clean "$out" "$total" || fail=1
  python3 - "$out" "$cut_s" <<'PY'
import json, sys
out, cut_s = sys.argv[1], int(sys.argv[2])
f = json.load(open(f"{out}/faults/summary.json"))["wall_s"]
c = json.load(open(f"{out}/clean-s1/summary.json"))["wall_s"]
print(f"soak: time lost {f - c:.0f} s (faulted {f:.0f} s, clean seed 1 {c:.0f} s) against {cut_s} s of cuts")
PY
  [ "$fail" -eq 0 ] && echo PASS || { echo FAIL; exit 1; }
  ;;
*) echo "usage: soak.sh chaos|hang|memory|hosts [OUT] [TOTAL_STEPS]" >&2; exit 2 ;;
esac
