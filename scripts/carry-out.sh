#!/usr/bin/env bash
# Stop scripts/antmaze-paper.sh where it is and put its state into the checkout, so that the run
# goes on from there on another machine: the job picks up each piece again when it starts.
#   - a finished step's model -> models/antmaze-medium-{offline,online,bc,raw-state}.safetensors
#   - an unfinished training -> models/in-progress/antmaze-neural-<preset>[-raw].safetensors
#     (`salt export`: weights, normalisation, epoch and step; Adam's moments start afresh)
#   - each training's metrics.jsonl and metrics.csv -> results/antmaze-paper/training/<name>/
#   - what each exported model knows (salt inspect --json) -> results/antmaze-paper/inspect-<name>.json
#   - each evaluation's eval.json, trials.jsonl and summary.json -> results/antmaze-paper/<name>/
#   - an unfinished online run -> results/antmaze-paper/online/ (its weights exported, its replay,
#     its progress rows and episode records); a finished one keeps only the record there
#   - the networks fitted on the offline model's encoders -> results/antmaze-paper/fitted/
# It commits nothing: `git status` lists what it wrote.
#
#   bash scripts/carry-out.sh            # the job in $SALT_RUNS (default ~/salt-runs)
#   KEEP_RUNNING=1 bash scripts/carry-out.sh   # copy what is there without stopping the job
#   AFTER_TRIALS=1 bash scripts/carry-out.sh   # stop once the evaluation under way records its
#                                              # next trials (at most AFTER_TRIALS_MINUTES, 60)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${SALT_RUNS:-$HOME/salt-runs}
PRESET=${PRESET:-paper}
SALT=${SALT:-$RUNS/salt-bin}
OUT=$RUNS/$PRESET/antmaze-neural-$PRESET
RAW=$OUT-raw
CARRIED=results/antmaze-paper
[ -x "$SALT" ] || { echo "carry-out: no salt binary at $SALT (set SALT)" >&2; exit 1; }
[ -d "$OUT" ] || { echo "carry-out: no run in $OUT" >&2; exit 1; }

# An evaluation runs its trials in batches (8 environments stepped together) and records a batch
# when it ends, so a stop loses the batch under way: up to 8 trials of 10-20 minutes each with the
# paper's CEM. AFTER_TRIALS=1 waits for that batch first (the evaluation is the job's `eval`
# process, its folder the one after --out).
if [ "${AFTER_TRIALS:-0}" = 1 ] && [ "${KEEP_RUNNING:-0}" != 1 ] && [ -f "$RUNS/job.pgid" ]; then
    pgid=$(tr -d ' ' < "$RUNS/job.pgid")
    eval_dir=$(pgrep -a -g "$pgid" | sed -n 's/.* eval .*--out \([^ ]*\).*/\1/p' | head -1)
    if [ -n "$eval_dir" ]; then
        recorded() { wc -l < "$eval_dir/trials.jsonl" 2> /dev/null || echo 0; }
        before=$(recorded)
        limit=$((SECONDS + 60 * ${AFTER_TRIALS_MINUTES:-60}))
        echo "waiting for $eval_dir to record more than its $before trials (at most ${AFTER_TRIALS_MINUTES:-60} minutes)"
        while [ "$(recorded)" -le "$before" ] && [ "$SECONDS" -lt "$limit" ] && pgrep -g "$pgid" > /dev/null; do
            sleep 1
        done
        echo "$eval_dir: $(recorded) trials recorded"
    fi
fi

# Stop the job: SIGTERM to its process group. Training writes its checkpoint at the signal,
# `salt up` stops its roles in order, and an evaluation keeps every finished trial.
if [ "${KEEP_RUNNING:-0}" != 1 ] && [ -f "$RUNS/job.pgid" ]; then
    pgid=$(tr -d ' ' < "$RUNS/job.pgid")
    if pgrep -g "$pgid" > /dev/null; then
        echo "stopping the job (process group $pgid)"
        kill -TERM -- "-$pgid"
        for _ in $(seq 180); do
            pgrep -g "$pgid" > /dev/null || break
            sleep 1
        done
        if pgrep -g "$pgid" > /dev/null; then
            echo "carry-out: the job's processes are still there after 180 s; nothing copied" >&2
            exit 1
        fi
    fi
fi

ship() { # file, name under models/ (the paper preset's names: other presets are not shipped)
    if [ "$PRESET" != paper ]; then
        [ -f "$1" ] && echo "not shipped: $1 (preset $PRESET)"
        return 0
    fi
    if [ -f "$1" ] && ! cmp -s "$1" "models/$2"; then
        cp "$1" "models/$2"
        echo "models/$2 <- $1"
    fi
}

# A training: its finished model where the job exported one, else its state so far; and its
# metrics per epoch either way (the learning curve of a run that moved between machines).
carry_training() { # run folder, finished model, shipped name, in-progress name
    local in_progress=models/in-progress/$4.safetensors
    if [ -f "$2" ]; then
        ship "$2" "$3"
        rm -f "$in_progress"
    elif [ -f "$1/checkpoint.safetensors" ]; then
        mkdir -p models/in-progress
        "$SALT" export --checkpoint "$1/checkpoint.safetensors" --out "$in_progress"
    fi
    for f in metrics.jsonl metrics.csv; do
        if [ -f "$1/$f" ]; then
            mkdir -p "$CARRIED/training/$4"
            cp "$1/$f" "$CARRIED/training/$4/"
        fi
    done
}
carry_training "$OUT" "$OUT/offline.safetensors" antmaze-medium-offline.safetensors "antmaze-neural-$PRESET"
carry_training "$RAW" "$RAW/raw-state.safetensors" antmaze-medium-raw-state.safetensors "antmaze-neural-$PRESET-raw"
ship "$RUNS/bc/bc-neural-h512-100000.safetensors" antmaze-medium-bc.safetensors

# The online run: finished (the job exported its model), or its state so far.
carry_online() { # the files of $OUT/online to carry
    rm -rf "$CARRIED/online"
    mkdir -p "$CARRIED/online"
    for f in "$@"; do
        [ -e "$OUT/online/$f" ] && cp -r "$OUT/online/$f" "$CARRIED/online/"
    done
    echo "$CARRIED/online <- $OUT/online ($*)"
}
# Its record (the curve's progress rows, the workers' episode records): what the run did.
online_record=(online_progress.jsonl episodes sessions)
if [ ! -d "$OUT/online" ]; then
    # No run here (a machine that took the shipped model): the record carried in stays as it is.
    true
elif [ -f "$OUT/online.safetensors" ]; then
    ship "$OUT/online.safetensors" antmaze-medium-online.safetensors
    # The shipped model replaces the weights and the replay; the record stays.
    carry_online "${online_record[@]}"
elif [ -f "$OUT/online/online.safetensors" ]; then
    carry_online replay.snapshot replay.log weights_version "${online_record[@]}"
    "$SALT" export --checkpoint "$OUT/online/online.safetensors" --out "$CARRIED/online/online.safetensors"
    # How far it came (what is carried is copied already: a binary older than `stats --run-dir`
    # only prints nothing).
    "$SALT" stats --run-dir "$CARRIED/online" || true
fi

# The networks fitted on the offline model's encoders (policies, the relabelled score model),
# with that model's hash: a fit made again on another machine would read another dataset's
# windows, and its evaluations could not go on.
if [ -f "$OUT/offline.safetensors" ]; then
    offline_sha=$(sha256sum "$OUT/offline.safetensors" | cut -d' ' -f1)
    for f in "$OUT"/policy-*.safetensors "$OUT"/score-*.safetensors; do
        [ -f "$f" ] || continue
        mkdir -p "$CARRIED/fitted"
        dest=$CARRIED/fitted/$(basename "$f")
        if ! cmp -s "$f" "$dest"; then
            cp "$f" "$dest"
            echo "$dest <- $f"
        fi
        echo "$offline_sha" > "$dest.offline-sha256"
    done
fi

# What each exported model knows (`salt inspect --json`).
for f in "$OUT"/inspect-*.json; do
    [ -f "$f" ] || continue
    mkdir -p "$CARRIED"
    cp "$f" "$CARRIED/"
    echo "$CARRIED/$(basename "$f") <- $f"
done

# The evaluations, finished or not.
for d in "$OUT"/eval-*/; do
    [ -f "$d/eval.json" ] || continue
    name=$(basename "$d")
    mkdir -p "$CARRIED/$name"
    for f in eval.json trials.jsonl summary.json; do
        [ -f "$d/$f" ] && cp "$d/$f" "$CARRIED/$name/"
    done
    echo "$CARRIED/$name <- $d ($(wc -l < "$d/trials.jsonl" 2> /dev/null || echo 0) trial records)"
done
git status --short models results 2> /dev/null || true
