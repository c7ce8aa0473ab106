#!/usr/bin/env bash
# The value term leads (q-leads.toml), with the guarded value term
# (q-leads-lower-bound.toml) and with a 2 cm bound on the residual (q-leads-bound-2cm.toml):
# toss, seeds 0-2, 250 episodes, two runs at a time.
# Resumable: a run whose report exists is skipped. Usage: experiments/guarded/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local config=$1 seed=$2 out=experiments/guarded/$1/toss-seed$2
  [ -f "$out/report.json" ] && return 0
  rm -rf "$out"; mkdir -p "$out"
  "$bin" train --task toss --seed "$seed" --config "experiments/guarded/$config.toml" \
      --out "$out" > "$out.log" 2>&1
  mv "$out.log" "$out/train.log"
}
for seed in 0 1 2; do
  one q-leads "$seed" & one q-leads-lower-bound "$seed" & wait
done
one q-leads-bound-2cm 0 & one q-leads-bound-2cm 1 & wait
one q-leads-bound-2cm 2
