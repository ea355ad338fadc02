#!/usr/bin/env python3
"""How much nearer the goal one evaluation ends than another on the same seeds: the mean of
A's final distance minus B's over the seeds both ran, its standard error, and on how many seeds
A ended nearer. Each argument is a `salt eval` folder, with `:METHOD` where it holds several.

    python3 scripts/paired-distance.py results/antmaze-paper/eval-raw-state results/antmaze-paper/eval-offline:salt
"""
import math
import sys

import trial_records


def final_distances(arg):
    folder, _, method = arg.partition(":")
    records = trial_records.read(folder, ["method", "seed", "final_distance"])
    methods = sorted({r["method"] for r in records})
    if not method:
        if len(methods) != 1:
            sys.exit(f"error: {folder} holds methods {', '.join(methods)}: name one as {folder}:METHOD")
        method = methods[0]
    try:
        out = {int(r["seed"]): float(r["final_distance"]) for r in records if r["method"] == method}
    except (ValueError, TypeError) as e:
        sys.exit(f"error: {folder}/trials.jsonl: a trial's seed or final distance is not a number ({e})")
    if not out:
        sys.exit(f"error: {folder}/trials.jsonl: no trials of method '{method}' (it has {', '.join(methods)})")
    return f"{folder}:{method}", out


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    (name_a, a), (name_b, b) = final_distances(sys.argv[1]), final_distances(sys.argv[2])
    seeds = sorted(a.keys() & b.keys())
    if len(seeds) < 2:
        sys.exit(f"error: {name_a} and {name_b} share {len(seeds)} seeds; at least 2 are needed")
    diff = [a[s] - b[s] for s in seeds]
    mean = sum(diff) / len(diff)
    se = math.sqrt(sum((d - mean) ** 2 for d in diff) / (len(diff) - 1) / len(diff))
    nearer = sum(d < 0 for d in diff)
    print(f"{name_a} minus {name_b} over {len(seeds)} shared seeds: {mean:+.2f} +- {se:.2f} m final distance; A nearer on {nearer}")


main()
