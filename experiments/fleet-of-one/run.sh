#!/usr/bin/env bash
# A fleet of one simulator host against `train`: toss, seeds 0-2, 250 episodes, evaluated
# at 150, 200 and 250, the default configuration. Host and learner share the seed, so the
# host runs `train --seed S`'s training episodes and the learner evaluates on its
# evaluation sets. The `train` side is the study's default runs (study/vla-faults/toss/
# default/seedS). A fleet (learner and host) loads the machine as one
# `train` run does; two at a time, as the study runs `train`. Resumable: a finished seed is skipped.
# Usage: experiments/fleet-of-one/run.sh [SMOOTHRL]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/smoothrl}
one() {
  local seed=$1 port=$((17600 + $1))
  local out=experiments/fleet-of-one/toss-seed$seed
  [ -f "$out/learner/fleet.json" ] && return 0
  rm -rf "$out"; mkdir -p "$out"
  "$bin" fleet learner --task toss --seed "$seed" --episodes 250 --eval-at 150,200,250 \
      --listen tcp/127.0.0.1:$port --out "$out/learner" > "$out/learner.log" 2>&1 &
  local learner=$!
  "$bin" fleet robot --task toss --host sim --seed "$seed" --episodes 250 \
      --connect tcp/127.0.0.1:$port --out "$out/sim" > "$out/sim.log" 2>&1
  wait "$learner"
  rm -rf "$out/learner/checkpoint" "$out/learner"/replay.sqlite*
}
export bin
export -f one
printf '%s\n' 0 1 2 | xargs -P 2 -I{} bash -c 'one {}'
python3 experiments/fleet-of-one/summary.py
