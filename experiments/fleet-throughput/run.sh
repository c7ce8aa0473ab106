#!/usr/bin/env bash
# Fleet throughput on toss: one learner and N simulator hosts (N = 1, 2, 4) as processes on
# this machine, 152 stored episodes in all (the default 50 seed episodes included),
# default configuration, evaluated at the base policy and at the end. Each run's folder
# keeps the learner's fleet.json and every host's host.json; summary.py tables them.
# Resumable: a finished N is skipped. Run it on an otherwise quiet machine.
# Usage: experiments/fleet-throughput/run.sh [SMOOTHRL] [N ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
shift || true
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(1 2 4)
total=152
for n in "${counts[@]}"; do
  out=experiments/fleet-throughput/hosts-$n
  [ -f "$out/learner/fleet.json" ] && continue
  rm -rf "$out"; mkdir -p "$out"
  port=$((17500 + n))
  "$bin" fleet learner --task toss --seed 0 --episodes $total --eval-at $total \
      --listen tcp/127.0.0.1:$port --out "$out/learner" > "$out/learner.log" 2>&1 &
  learner=$!
  each=$((total / n))
  hosts=()
  for h in $(seq 1 "$n"); do
    "$bin" fleet robot --task toss --host "sim-$h" --seed $((h - 1)) --episodes $each \
        --connect tcp/127.0.0.1:$port --out "$out/sim-$h" > "$out/sim-$h.log" 2>&1 &
    hosts+=($!)
  done
  for p in "${hosts[@]}"; do wait "$p"; done
  wait "$learner"
  rm -rf "$out/learner/checkpoint" "$out/learner"/replay.sqlite*
done
python3 experiments/fleet-throughput/summary.py
