#!/usr/bin/env python3
"""The fleet throughput table (markdown) from experiments/fleet-throughput/hosts-N/."""
import glob
import json
import os
import statistics

here = os.path.dirname(os.path.abspath(__file__))
print("| hosts | episodes/s ingested | learner busy | snapshot latency, publish to applied (median / max) | host wait for the learner | policy lag (actor steps, mean / max) | wall |")
print("|---|---|---|---|---|---|---|")
for run in sorted(glob.glob(os.path.join(here, "hosts-*")), key=lambda p: int(p.rsplit("-", 1)[1])):
    fleet_file = os.path.join(run, "learner", "fleet.json")
    if not os.path.exists(fleet_file):
        continue
    fleet = json.load(open(fleet_file))
    hosts = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(run, "sim-*", "host.json")))]
    latencies = [a["latency_ms"] for h in hosts for a in h["applied"]]
    waited = sum(h["waited_s"] for h in hosts) / max(1, sum(h["wall_s"] for h in hosts))
    wall = max(h["wall_s"] for h in hosts)
    lag = fleet["lag_actor_steps"]
    print(
        f"| {len(hosts)} | {fleet['ingested_per_s']:.2f} | {100 * fleet['learner_utilisation']:.0f} % "
        f"| {statistics.median(latencies):.0f} / {max(latencies):.0f} ms "
        f"| {100 * waited:.0f} % of host time | {lag['mean']:.1f} / {lag['max']} | {wall:.0f} s |"
    )
print()
sizes = [json.load(open(p)) for p in glob.glob(os.path.join(here, "hosts-*", "learner", "fleet.json"))]
if sizes:
    print(f"episode message {statistics.mean(s['episode_bytes'] for s in sizes) / 1024:.0f} KiB, "
          f"snapshot message {sizes[0]['snapshot_bytes'] / 1024 / 1024:.2f} MiB")
