#!/usr/bin/env bash
# The decoders' fuzz tests (tests/tests/fuzz.rs) with more cases than make test runs: every
# decoder of outside bytes and text, arbitrary and mutated-valid inputs, no panic, no call past
# its time or allocation bound. A failing input is shrunk and kept in
# tests/proptest-regressions/fuzz.txt (commit it: make test replays it first).
#
#   scripts/fuzz.sh [CASES]     (default 100000 per target)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
FUZZ_CASES=${1:-100000} cargo test -p integration-tests --test fuzz -- --nocapture --test-threads 1
