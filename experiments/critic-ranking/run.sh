#!/usr/bin/env bash
# Check 2 of the ladder for two candidates of a critic that ranks actions: symmetric
# sampling (symmetric.toml) and the critics' initial fit (prefit.toml). Toss, 150 episodes,
# seeds 0-2, then `smoothrl diagnose` on each. At most two training runs at a time on
# the machine (other runs included). Resumable: a run whose report exists is skipped.
# Usage: experiments/critic-ranking/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local config=$1 seed=$2 out=experiments/critic-ranking/$1/toss-seed$2
  if [ ! -f "$out/report.json" ]; then
    rm -rf "$out"; mkdir -p "$out"
    "$bin" train --task toss --seed "$seed" --episodes 150 --eval-at 150 \
        --config "experiments/critic-ranking/$config.toml" --out "$out" > "$out.log" 2>&1
    mv "$out.log" "$out/train.log"
  fi
  [ -f "$out/diagnose.log" ] || "$bin" diagnose "$out" > "$out/diagnose.log" 2>&1
}
# A free slot: fewer than two smoothrl processes training or diagnosing. The check and the
# start hold a lock other queues share, so two queues never take the same slot.
slot() { while [ "$(pgrep -fc 'smoothrl[^ ]* (train|diagnose)')" -ge 2 ]; do sleep 10; done; }
for config in symmetric prefit; do
  for seed in 0 1 2; do
    exec 9>/tmp/smoothrl-slots.lock; flock 9
    slot; one "$config" "$seed" & sleep 15
    flock -u 9
  done
done
wait
