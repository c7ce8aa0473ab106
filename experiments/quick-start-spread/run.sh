#!/usr/bin/env bash
# The quick start's run five times: `smoothrl train --task toss --seed 0` on the embedded
# default, into experiments/quick-start-spread/run1..run5, to measure how much repeated runs
# of one seed differ (the trainer runs beside the rollout). Here run5 is the fresh clone's
# `cargo xtask train` (docs/quick-start.md), copied in. At most two smoothrl processes at a
# time on the machine (queues share the lock). Resumable: a finished run is skipped.
# Usage: experiments/quick-start-spread/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local out=experiments/quick-start-spread/run$1
  [ -f "$out/report.json" ] && return 0
  rm -rf "$out"; mkdir -p "$out"
  "$bin" train --task toss --seed 0 --out "$out" > "$out.log" 2>&1
  mv "$out.log" "$out/train.log"
}
slot() { while [ "$(pgrep -fc 'smoothrl[^ ]* (train|diagnose)')" -ge 2 ]; do sleep 10; done; }
for k in 1 2 3 4 5; do
  exec 9>/tmp/smoothrl-slots.lock; flock 9
  slot; one "$k" & sleep 15
  flock -u 9
done
wait
