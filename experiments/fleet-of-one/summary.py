#!/usr/bin/env python3
"""A fleet of one host against `train`, toss seeds 0-2: success at each evaluation point."""
import json
import os

root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")


def points(path):
    report = json.load(open(path))
    return {c["episodes"]: c for c in report["checkpoints"]}


def rate(c):
    return 100.0 * c["successes"] / c["trials"]


rows = []
for seed in range(3):
    fleet = os.path.join(root, "experiments", "fleet-of-one", f"toss-seed{seed}", "learner", "report.json")
    train = os.path.join(root, "study", "vla-faults", "toss", "default", f"seed{seed}", "report.json")
    if os.path.exists(fleet) and os.path.exists(train):
        rows.append((seed, points(train), points(fleet)))
print("| seed | point | train | fleet of one | fleet − train |")
print("|---|---|---|---|---|")
diffs = {}
for seed, train, fleet in rows:
    for e in (0, 150, 200, 250):
        if e in train and e in fleet:
            d = rate(fleet[e]) - rate(train[e])
            diffs.setdefault(e, []).append(d)
            print(f"| {seed} | {e} | {rate(train[e]):.1f} % | {rate(fleet[e]):.1f} % | {d:+.1f} |")
for e, ds in sorted(diffs.items()):
    print(f"mean difference at {e}: {sum(ds) / len(ds):+.1f} points over {len(ds)} seeds (per seed {', '.join(f'{d:+.1f}' for d in ds)})")
