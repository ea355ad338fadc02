#!/usr/bin/env python3
"""Whether the same seeds succeed across evaluations (`salt eval` folders on the same seeds).

For each seed, count the evaluations in which it succeeded, and compare the spread of those
counts with what independent trials at each evaluation's own success rate would give. A spread
near the independent one says no seed is easy or hard: which trials succeed is chance, given the
weights. Then compare the spread of the evaluations' success counts with binomial noise: a larger
one says the evaluations differ in earnest.

    python3 scripts/seed-agreement.py results/antmaze-paper/probes/oracle-ep3{6,7,9} ...
"""
import argparse
import pathlib
import sys

import trial_records


def successes(folder: pathlib.Path, method: str) -> dict:
    path = folder / "trials.jsonl"
    out = {}
    for r in trial_records.read(folder, ["method", "seed", "success"]):
        if r["method"] == method:
            try:
                out[int(r["seed"])] = bool(r["success"])
            except (ValueError, TypeError) as e:
                sys.exit(f"error: {path}: a trial's seed is not a number ({e})")
    if not out:
        sys.exit(f"error: {path}: no trials of method '{method}'")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=pathlib.Path, help="salt eval --out folders")
    ap.add_argument("--method", default="oracle")
    a = ap.parse_args()
    if len(a.folders) < 2:
        sys.exit("error: give at least two evaluation folders")
    runs = {f: successes(f, a.method) for f in a.folders}
    seeds = sorted(set.intersection(*(set(r) for r in runs.values())))
    if not seeds:
        sys.exit("error: the evaluations share no seed")
    n, k = len(seeds), len(runs)
    rates = [sum(r[s] for s in seeds) / n for r in runs.values()]
    for f, p in zip(runs, rates):
        print(f"{f}: {round(p * n)}/{n}")
    per_seed = [sum(r[s] for r in runs.values()) for s in seeds]
    mean = sum(per_seed) / n
    observed = sum((c - mean) ** 2 for c in per_seed) / n
    independent = sum(p * (1 - p) for p in rates)
    print(f"per-seed successes over {k} evaluations: variance {observed:.2f}, {independent:.2f} if seeds did not matter")
    counts = [p * n for p in rates]
    cm = sum(counts) / k
    spread = sum((c - cm) ** 2 for c in counts) / (k - 1)
    pooled = cm / n
    print(f"success counts across evaluations: variance {spread:.1f}, {n * pooled * (1 - pooled):.1f} from binomial noise alone")


if __name__ == "__main__":
    main()
