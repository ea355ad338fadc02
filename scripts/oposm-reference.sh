#!/usr/bin/env bash
# The OPOSM reference row (docs/oposm.md) as one resumable job: the neural behaviour policy's
# antmaze-medium-diverse data (the paper table's), OPOSM trained as its authors train it
# (`salt train --config oposm`, the checkpoint with the best held-out s_T loss kept), then 300
# trials on seeds 0-299 with the authors' planner under their protocol (2,000 steps) and at the
# paper table's 1,000 steps. Every step skips what is done and resumes what was stopped, so the
# script can be started again after any stop.
#
#   bash scripts/oposm-reference.sh                 # everything, in $SALT_RUNS (default ~/salt-runs)
#   STEPS=40 PRESET=oposm-tiny TRIALS=2 EPISODES=20 SALT_RUNS=/tmp/smoke bash scripts/oposm-reference.sh   # a smoke run
#   LOW_PRIORITY=1 setsid nohup bash scripts/oposm-reference.sh >> ~/salt-runs/oposm.log 2>&1 &
#   bash scripts/oposm-reference.sh carry-out       # stop it, and put its state into the checkout
#
# Carried state (models/in-progress/antmaze-medium-oposm.safetensors: weights without Adam's
# moments, which start afresh; results/oposm/: metrics and trials) is picked up where the run
# folder has none of its own.
set -euo pipefail
main() {
    cd "$(dirname "$0")/.."
    RUNS=${SALT_RUNS:-$HOME/salt-runs}
    PRESET=${PRESET:-oposm}
    OUT=$RUNS/oposm/antmaze-medium
    CARRIED_MODEL=$PWD/models/in-progress/antmaze-medium-$PRESET.safetensors
    CARRIED=$PWD/results/oposm
    if [ "${1:-}" = carry-out ]; then
        carry_out
        return
    fi
    if [ "${LOW_PRIORITY:-0}" = 1 ]; then
        renice -n 19 $$ > /dev/null
        echo 19 > /proc/self/autogroup 2> /dev/null || echo "cannot lower this session's autogroup; only nice applies"
    fi
    mkdir -p "$RUNS/data" "$OUT"
    ps -o pgid= $$ > "$RUNS/oposm/job.pgid"
    if [ -z "${SALT:-}" ]; then
        # A copy of the binary: a rebuild in the checkout does not change the job midway.
        cp target/release/salt "$RUNS/oposm/salt-bin"
        git rev-parse --short HEAD > "$RUNS/oposm/salt-bin.commit" 2> /dev/null || true
        SALT=$RUNS/oposm/salt-bin
        echo "salt binary: a copy of commit $(cat "$RUNS/oposm/salt-bin.commit" 2> /dev/null || echo "(unknown)") in $SALT"
    fi
    step() { echo "== $(date -u +%FT%TZ) $*"; }
    DATA=$RUNS/data/antmaze-medium-diverse-neural.hdf5

    step "dataset"
    # shellcheck disable=SC2086
    [ -f "$DATA" ] || "$SALT" dataset generate --env antmaze-medium --kind diverse --out "$DATA" ${EPISODES:+--episodes $EPISODES}

    if [ ! -e "$OUT/checkpoint.safetensors" ] && [ -f "$CARRIED_MODEL" ]; then
        echo "resuming from the carried checkpoint $CARRIED_MODEL"
        cp "$CARRIED_MODEL" "$OUT/checkpoint.safetensors"
        [ -f "$CARRIED/training/metrics.jsonl" ] && cp "$CARRIED/training/metrics.jsonl" "$OUT/"
    fi
    step "train $PRESET"
    # shellcheck disable=SC2086
    "$SALT" train --config "$PRESET" --dataset "$DATA" --out "$OUT" --matmul f32 --checkpoint-minutes 10 ${STEPS:+--steps $STEPS}

    evaluate() { # name, max steps
        local dir=$OUT/$1
        if [ ! -e "$dir/eval.json" ] && [ -f "$CARRIED/$1/eval.json" ] \
            && grep -q "$(sha256sum "$OUT/best.safetensors" | cut -d' ' -f1)" "$CARRIED/$1/eval.json"; then
            echo "resuming $1 from the carried trials in $CARRIED/$1"
            mkdir -p "$dir"
            cp "$CARRIED/$1/eval.json" "$CARRIED/$1/trials.jsonl" "$dir/"
        fi
        local resume=""
        [ -e "$dir/eval.json" ] && resume=--resume
        "$SALT" eval --checkpoint "$OUT/best.safetensors" --env antmaze-medium --method oposm --success-radius 1.0 \
            --trials "${TRIALS:-300}" --max-steps "$2" --out "$dir" $resume
    }
    step "evaluate under OPOSM's protocol (2,000 steps)"
    evaluate eval-2000 2000
    step "evaluate at the paper table's 1,000 steps"
    evaluate eval-1000 1000
    step "done"
}

# Stop the job (SIGTERM: training checkpoints first; an evaluation keeps its finished trials) and
# copy what goes on elsewhere into the checkout.
carry_out() {
    local pgid
    if [ -f "$RUNS/oposm/job.pgid" ] && pgid=$(tr -d ' ' < "$RUNS/oposm/job.pgid") && kill -0 -- "-$pgid" 2> /dev/null; then
        kill -TERM -- "-$pgid"
        while kill -0 -- "-$pgid" 2> /dev/null; do sleep 1; done
        echo "stopped the job (process group $pgid)"
    fi
    mkdir -p "$(dirname "$CARRIED_MODEL")" "$CARRIED/training"
    if [ -f "$OUT/checkpoint.safetensors" ]; then
        "$RUNS/oposm/salt-bin" export --checkpoint "$OUT/checkpoint.safetensors" --out "$CARRIED_MODEL"
        cp "$OUT/metrics.jsonl" "$CARRIED/training/" 2> /dev/null || true
    fi
    for e in eval-2000 eval-1000; do
        if [ -f "$OUT/$e/eval.json" ]; then
            mkdir -p "$CARRIED/$e"
            cp "$OUT/$e/eval.json" "$OUT/$e/trials.jsonl" "$CARRIED/$e/"
        fi
    done
    echo "carried into $CARRIED_MODEL and $CARRIED"
}

main "$@"
