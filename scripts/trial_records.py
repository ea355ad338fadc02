"""Reading a `salt eval` folder's trials.jsonl, for the scripts beside this file."""
import json
import sys
from pathlib import Path


def read(folder, fields):
    """Every record of FOLDER/trials.jsonl, each checked to hold FIELDS; exits naming the file
    (and the line) when it cannot be read or a record is not a trial record."""
    path = Path(folder) / "trials.jsonl"
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        sys.exit(f"error: cannot read {path}: {e.strerror}")
    out = []
    for n, line in enumerate(lines, 1):
        try:
            r = json.loads(line)
        except ValueError as e:
            sys.exit(f"error: {path} line {n}: not a trial record ({e})")
        if not isinstance(r, dict):
            sys.exit(f"error: {path} line {n}: not a trial record (not a JSON object)")
        missing = [f for f in fields if f not in r]
        if missing:
            sys.exit(f"error: {path} line {n}: not a trial record (no {', '.join(missing)})")
        out.append(r)
    return out
