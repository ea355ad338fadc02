#!/usr/bin/env python3
"""Whether two `salt eval` runs gave the same trials: every record of A and B (by method and
trial) compared field by field, the paths and timings aside. Exits 1 on the first difference.

    python3 scripts/same-trials.py runs/eval-before runs/eval-after
"""
import sys

import trial_records

IGNORED = {"path", "decision_log"}


def records(folder):
    return {
        (r["method"], r["trial"]): {k: v for k, v in r.items() if k not in IGNORED}
        for r in trial_records.read(folder, ["method", "trial"])
    }


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = records(sys.argv[1]), records(sys.argv[2])
    if a.keys() != b.keys():
        sys.exit(f"different trials: {sorted(a.keys() ^ b.keys())[:10]}")
    for key in sorted(a):
        if a[key] != b[key]:
            field = next(k for k in a[key].keys() | b[key].keys() if a[key].get(k) != b[key].get(k))
            sys.exit(f"{key[0]} trial {key[1]}: {field} is {a[key].get(field)} in A, {b[key].get(field)} in B")
    print(f"the same {len(a)} trials ({', '.join(sorted({m for m, _ in a}))}) in every recorded field")


main()
