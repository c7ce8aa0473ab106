#!/usr/bin/env bash
# The smoothness penalty on the residual (residual.toml) against the default's check-2 runs
# (experiments/check2/): toss, 150 episodes, seeds 0-2, then `smoothrl diagnose`. At most
# two smoothrl processes at a time on the machine (queues share the lock). Resumable.
# Usage: experiments/smoothness/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local out=experiments/smoothness/residual/toss-seed$1
  if [ ! -f "$out/report.json" ]; then
    rm -rf "$out"; mkdir -p "$out"
    "$bin" train --task toss --seed "$1" --episodes 150 --eval-at 150 \
        --config experiments/smoothness/residual.toml --out "$out" > "$out.log" 2>&1
    mv "$out.log" "$out/train.log"
  fi
  [ -f "$out/diagnose.log" ] || "$bin" diagnose "$out" > "$out/diagnose.log" 2>&1
}
slot() { while [ "$(pgrep -fc 'smoothrl[^ ]* (train|diagnose)')" -ge 2 ]; do sleep 10; done; }
for seed in 0 1 2; do
  exec 9>/tmp/smoothrl-slots.lock; flock 9
  slot; one "$seed" & sleep 15
  flock -u 9
done
wait
