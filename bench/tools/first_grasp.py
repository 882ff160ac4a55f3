#!/usr/bin/env python3
"""Where a policy first closes its gripper, against where the scripted expert does.

A diagnostic for the simulated benchmark (docs/training.md, "Full"): it tells a policy that
reaches for the wrong block apart from one that reaches the right block and fails later.
Both inputs are `lmoe sim eval ... --paths --json-out FILE` reports on the same scenes:

    lmoe sim eval --reference expert --episodes 10 --seed 1000 --paths --json-out expert.json
    lmoe sim eval --checkpoint RUN/policy.safetensors --episodes 10 --seed 1000 --paths --json-out run.json
    python3 bench/tools/first_grasp.py expert.json run.json

For every (task, scene) it takes the first proprio row whose grip is closed (> 0.5) and
counts the episodes where the policy's is within the grasp radius (4 cm, GRASP_RADIUS in
service/sim/src/world.rs) of the expert's; an episode that never closes is a miss. It
prints that count, the median distance, and the count per outcome.
"""
import json
import math
import statistics
import sys

GRASP_RADIUS = 0.04


def first_close(path):
    return next((q for q in path if q[2] > 0.5), None)


def load(file):
    with open(file) as f:
        report = json.load(f)
    rows = {}
    for e in report["episodes"]:
        if "path" not in e:
            sys.exit(f"{file}: episode without a path (run `lmoe sim eval` with --paths)")
        rows[(e["task"], e["scene"])] = (e["outcome"], first_close(e["path"]))
    return rows


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: first_grasp.py EXPERT.json POLICY.json")
    expert, policy = load(sys.argv[1]), load(sys.argv[2])
    missing = sorted(set(expert) - set(policy))
    if missing:
        sys.exit(f"{sys.argv[2]}: no episode for (task, scene) {missing[0]} of the expert's")
    hits, dists, by_outcome = 0, [], {}
    for key, (_, grasp) in sorted(expert.items()):
        outcome, close = policy[key]
        d = math.hypot(close[0] - grasp[0], close[1] - grasp[1]) if close and grasp else math.inf
        hit = d <= GRASP_RADIUS
        hits += hit
        dists.append(d)
        by_outcome.setdefault(outcome, [0, 0])[0 if hit else 1] += 1
    print(
        f"{sys.argv[2]}: first close within {100 * GRASP_RADIUS:.0f} cm of the expert's in "
        f"{hits} of {len(expert)} episodes; median distance {100 * statistics.median(dists):.1f} cm"
    )
    for outcome, (h, m) in sorted(by_outcome.items()):
        print(f"  {outcome}: {h} within, {m} not (never closed counts as not)")


if __name__ == "__main__":
    main()
