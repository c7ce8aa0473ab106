#!/usr/bin/env bash
# The initial fit on Algorithm 1's schedule (prefit-paper.toml), check 2's setting: toss,
# 150 episodes, seeds 0 and 1 side by side, then `smoothrl diagnose` on each (72 minutes
# a run on a 2-core machine with the test suite beside). Resumable: a finished run is skipped.
# Usage: experiments/critic-ranking/run-prefit-paper.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local out=experiments/critic-ranking/prefit-paper/toss-seed$1
  if [ ! -f "$out/train.log" ]; then
    rm -rf "$out"; mkdir -p "$out"
    "$bin" train --task toss --seed "$1" --episodes 150 --eval-at 150 \
        --config experiments/critic-ranking/prefit-paper.toml --out "$out" > "$out.log" 2>&1
    mv "$out.log" "$out/train.log"
  fi
  [ -f "$out/diagnose.log" ] || "$bin" diagnose "$out" > "$out/diagnose.log" 2>&1
}
one 0 & one 1 & wait
