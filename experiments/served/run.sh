#!/bin/sh
# The toss study's default condition (study/plan.json: 250 episodes, evaluations at
# 150, 200 and 250) with the base policy behind `hil-policy-server` over openpi's websocket
# protocol, its latency a real wait. Compare with study/toss/default/seed<S>.
# Usage (from the repository root, release build): experiments/served/run.sh SEED PORT
set -eu
seed=$1
port=$2
bin=${BIN:-target/release}
"$bin/hil-policy-server" --task toss --listen "127.0.0.1:$port" &
server=$!
trap 'kill $server' EXIT
sleep 1
"$bin/smoothrl" train --task toss --seed "$seed" --ablation default --episodes 250 \
    --eval-at 150,200,250 --threads 1 --base-policy "ws://127.0.0.1:$port" \
    --out "experiments/served/toss-seed$seed"
