#!/usr/bin/env bash
# Check 2 of the ladder on Algorithm 1's schedule (experiments/paper-schedule.toml):
# toss, 150 episodes, seeds 0-2, two runs at a time, then `smoothrl diagnose` on each.
# Resumable: a run whose report exists is skipped. Usage: experiments/paper-schedule/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local seed=$1 out=experiments/paper-schedule/toss-seed$1
  if [ ! -f "$out/report.json" ]; then
    rm -rf "$out"; mkdir -p "$out"
    "$bin" train --task toss --seed "$seed" --episodes 150 --eval-at 150 \
        --config experiments/paper-schedule.toml --out "$out" > "$out.log" 2>&1
    mv "$out.log" "$out/train.log"
  fi
  [ -f "$out/diagnose.log" ] || "$bin" diagnose "$out" > "$out/diagnose.log" 2>&1
}
one 0 & one 1 & wait
one 2
