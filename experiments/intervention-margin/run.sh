#!/usr/bin/env bash
# The intervention margin on check 2's setting (toss, 150 episodes, seeds 0-2), for each
# named configuration here (NAME.toml; by default kappa-1, kappa-1-offset and its control
# offset), two runs at a time, then `smoothrl diagnose` on each. Resumable: a finished run
# is skipped.
# Usage: experiments/intervention-margin/run.sh [SMOOTHRL] [NAME ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
shift || true
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(kappa-1 kappa-1-offset offset)
one() {
  local name=$1 seed=$2
  local out=experiments/intervention-margin/$name/toss-seed$seed
  if [ ! -f "$out/train.log" ]; then
    rm -rf "$out"; mkdir -p "$out"
    "$bin" train --task toss --seed "$seed" --episodes 150 --eval-at 150 \
        --config "experiments/intervention-margin/$name.toml" --out "$out" > "$out.log" 2>&1
    mv "$out.log" "$out/train.log"
  fi
  [ -f "$out/diagnose.log" ] || "$bin" diagnose "$out" > "$out/diagnose.log" 2>&1
}
export bin
export -f one
for name in "${names[@]}"; do for seed in 0 1 2; do echo "$name $seed"; done; done |
  xargs -P 2 -L 1 bash -c 'one "$0" "$1"'
