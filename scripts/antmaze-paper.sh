#!/usr/bin/env bash
# The paper-scale AntMaze protocol (docs/behaviour-policy.md) as one resumable job: the neural
# behaviour policy's dataset, the `paper` preset for 50 epochs, the 300-trial evaluation with the
# paper's CEM (population 100, elite 0.5, 100 iterations, L = 10, radius 1.0) beside the low-level
# policy and BC baselines on the same seeds, then online finetuning and its evaluation, then the
# raw-state planning baseline (trained as long, evaluated on the same seeds). Every step
# skips what is done and resumes what was stopped (training from its checkpoint, evaluations from
# their trials.jsonl), so the script can be started again after any stop.
#
#   bash scripts/antmaze-paper.sh                 # everything, in $SALT_RUNS (default ~/salt-runs)
#   PRESET=tiny EPOCHS=1 TRIALS=2 DIAG_TRIALS=2 EPISODES=20 BC_STEPS=200 ONLINE_EPISODES=4 FIT_STEPS=50 SALT_RUNS=/tmp/smoke \
#       bash scripts/antmaze-paper.sh                                                  # a smoke run
#   MATMUL=f32 bash scripts/antmaze-paper.sh      # f32 products everywhere, even where bf16 is there
#   LOW_PRIORITY=1 setsid nohup bash scripts/antmaze-paper.sh >> ~/salt-runs/paper.log 2>&1 &   # in the background
#
# To carry the job to another machine: `bash scripts/carry-out.sh` stops it and writes its state
# into the checkout (models/in-progress/, results/antmaze-paper/, finished models under models/);
# commit that, and this script on the other machine goes on from it.
set -euo pipefail
# The whole job is one function, read in full before it starts: bash reads a script as it runs,
# so without it an edit of this file (a checkout, a pull) would change a running job midway.
main() {
    cd "$(dirname "$0")/.."
    if [ "${LOW_PRIORITY:-0}" = 1 ]; then
        # Builds and tests in other sessions come first. `nice` alone does not do that where the
        # kernel shares CPU time between sessions (autogroups): lower this session's group as well.
        renice -n 19 $$ > /dev/null
        echo 19 > /proc/self/autogroup 2> /dev/null || echo "cannot lower this session's autogroup; only nice applies"
    fi
    RUNS=${SALT_RUNS:-$HOME/salt-runs}
    mkdir -p "$RUNS"
    # Where scripts/carry-out.sh finds the job to stop it.
    ps -o pgid= $$ > "$RUNS/job.pgid"
    if [ -z "${SALT:-}" ]; then
        # A copy of the binary, so that a rebuild in the checkout does not change the program
        # between one step of the job and the next.
        cp target/release/salt "$RUNS/salt-bin"
        git rev-parse --short HEAD > "$RUNS/salt-bin.commit" 2> /dev/null || true
        SALT=$RUNS/salt-bin
        echo "salt binary: a copy of commit $(cat "$RUNS/salt-bin.commit" 2> /dev/null || echo "(unknown)") in $SALT"
    fi
    PRESET=${PRESET:-paper}
    EPOCHS=${EPOCHS:-50}
    TRIALS=${TRIALS:-300}
    ONLINE_EPISODES=${ONLINE_EPISODES:-500}
    BC_STEPS=${BC_STEPS:-100000}
    # bf16 products with f32 sums where the CPU has AMX tiles or AVX512-BF16, f32 elsewhere: in
    # training (EM steps in about half the time on tiles, 0.63x on AVX512-BF16; a run may change
    # between the two at a resume, only the bit-for-bit replay is lost) and in online finetuning's
    # planner and learner (decisions in about half the time on tiles, 0.62-0.72x on AVX512-BF16).
    # The evaluations plan with the same products (EVAL_MATMUL): a row carried to a machine with
    # other products goes on in that machine's, each trial recording its own, and `salt eval`
    # and `salt results` count them (rows finished before this was so planned in f32).
    if [ -z "${MATMUL:-}" ]; then
        if grep -qw -e amx_bf16 -e avx512_bf16 /proc/cpuinfo; then MATMUL=bf16; else MATMUL=f32; fi
    fi
    EVAL_MATMUL=${EVAL_MATMUL:-$MATMUL}
    # Dataset episodes (default: D4RL's million transitions).
    EPISODES=${EPISODES:+--episodes $EPISODES}
    DATA=$RUNS/data/antmaze-medium-diverse-neural.hdf5
    OUT=$RUNS/$PRESET/antmaze-neural-$PRESET
    CK=$OUT/checkpoint.safetensors
    mkdir -p "$RUNS/data" "$OUT"
    # A training carried over from another machine: the exported checkpoint committed to the
    # repository (`salt export`: weights, normalisation, epoch and step; Adam's moments start
    # afresh), used where the run has no checkpoint of its own, and the metrics of its epochs so
    # far, which the resumed training appends to. `carry_in CHECKPOINT CARRIED NAME`, NAME the
    # folder of results/antmaze-paper/training/ that scripts/carry-out.sh wrote the metrics to.
    carry_in() {
        if [ ! -e "$1" ] && [ -f "$2" ]; then
            echo "resuming from the carried checkpoint $2"
            local run metrics=$PWD/results/antmaze-paper/training/$3
            run=$(dirname "$1")
            mkdir -p "$run"
            cp "$2" "$1"
            for f in metrics.jsonl metrics.csv; do
                [ -f "$metrics/$f" ] && [ ! -e "$run/$f" ] && cp "$metrics/$f" "$run/"
            done
        fi
        true
    }
    carry_in "$CK" "${CARRIED:-$PWD/models/in-progress/antmaze-neural-$PRESET.safetensors}" "antmaze-neural-$PRESET"

    step() { echo "== $(date -u +%FT%TZ) $*"; }

    # `--resume` only where an earlier run of the same step left its state.
    resume_if() { [ -e "$1" ] && echo "--resume $2"; true; }

    step "dataset"
    # shellcheck disable=SC2086
    [ -f "$DATA" ] || "$SALT" dataset generate --env antmaze-medium --kind diverse --out "$DATA" $EPISODES

    # Where the repository ships the offline model, it is this run's result: nothing to train.
    shipped() { [ "$PRESET" = paper ] && [ -f "$PWD/models/$1" ]; }

    step "train $PRESET for $EPOCHS epochs"
    # shellcheck disable=SC2046
    shipped antmaze-medium-offline.safetensors || "$SALT" train --config "$PRESET" --dataset "$DATA" --out "$OUT" --epochs "$EPOCHS" --matmul "$MATMUL" --checkpoint-minutes 10 $(resume_if "$CK" "$CK")

    # Evaluations carried over from another machine: a folder of results/antmaze-paper/ (its
    # eval.json and trials.jsonl, committed) goes on where it stopped when the model it
    # evaluated is this one (the same SHA-256), as it is for the committed models.
    CARRIED_RESULTS=$PWD/results/antmaze-paper
    evaluate() { # name, --checkpoint or --bc-checkpoint, the model, then salt eval's own flags
        local name=$1 flag=$2 model=$3
        shift 3
        local carried=$CARRIED_RESULTS/$name
        if [ ! -e "$OUT/$name/eval.json" ] && [ -f "$carried/eval.json" ] \
            && grep -q "$(sha256sum "$model" | cut -d' ' -f1)" "$carried/eval.json"; then
            echo "resuming $name from the carried trials in $carried"
            mkdir -p "$OUT/$name"
            cp "$carried/eval.json" "$carried/trials.jsonl" "$OUT/$name/"
        fi
        # shellcheck disable=SC2046
        # The probes' methods and flags are `salt probe eval`'s.
        local verb=eval
        case " $* " in
            *" --method oracle"* | *" --method choice"* | *" --method proposal"* | *" --method library"* | *" --method subgoals"* | *" --skill-"* | *" --compare-oracle "* | *" --start"* | *" --filter-window "*) verb="probe eval" ;;
        esac
        # shellcheck disable=SC2086
        "$SALT" $verb --env antmaze-medium --success-radius 1.0 --trials "${EVAL_TRIALS:-$TRIALS}" --out "$OUT/$name" "$flag" "$model" "$@" $(resume_if "$OUT/$name/eval.json" "")
    }

    # A model the repository ships (models/NAME) where it is there, else the one this run
    # made: `shipped_or NAME FILE COMMAND...` leaves FILE in place either way.
    shipped_or() {
        local name=$1 file=$2
        shift 2
        [ -f "$file" ] && return
        if shipped "$name"; then cp "$PWD/models/$name" "$file"; else "$@"; fi
    }

    # The offline model as shipped: weights and normalisation only. The evaluations and the
    # online run start from this file, so that they can be carried between machines by its hash.
    OFFLINE=$OUT/offline.safetensors
    shipped_or antmaze-medium-offline.safetensors "$OFFLINE" "$SALT" export --checkpoint "$CK" --out "$OFFLINE"

    # What the model knows (`salt inspect`: probes, the score model on the data's skills and on
    # the prior's, the skill replay), beside its evaluations: `inspect_model NAME MODEL`.
    inspect_model() {
        [ -f "$OUT/inspect-$1.json" ] && return
        "$SALT" inspect --checkpoint "$2" --dataset "$DATA" --json > "$OUT/inspect-$1.json.partial"
        mv "$OUT/inspect-$1.json.partial" "$OUT/inspect-$1.json"
    }
    step "what the offline model knows"
    inspect_model offline "$OFFLINE"

    step "the low-level policy with the data's skills (what a perfect planner could get from it)"
    evaluate eval-oracle --checkpoint "$OFFLINE" --method oracle

    step "BC baseline (the learnability gate's recipe)"
    BC=$RUNS/bc/bc-neural-h512-$BC_STEPS.safetensors
    mkdir -p "$RUNS/bc"
    shipped_or antmaze-medium-bc.safetensors "$BC" "$SALT" train-bc --dataset "$DATA" --out "$BC" --hidden 512 --steps "$BC_STEPS"
    evaluate eval-bc --bc-checkpoint "$BC" --method bc

    # The rows that need no planning come first (minutes each); SALT's 300 CEM trials take about
    # 6 hours on 2 cores, and a stop in between carries them on from their trials.jsonl.
    step "evaluate the low-level policy and SALT offline"
    evaluate eval-offline --checkpoint "$OFFLINE" --method lowlevel,salt --matmul "$EVAL_MATMUL"

    step "online finetuning for $ONLINE_EPISODES episodes"
    RUN_FILE=$OUT/online.toml
    cat > "$RUN_FILE" <<EOF
# Written by scripts/antmaze-paper.sh: the paper's CEM, the score model frozen.
[run]
name = "antmaze-online-$PRESET"
checkpoint = "$OFFLINE"
dataset = "$DATA"
env = "antmaze-medium"
dir = "$OUT/online"
workers = 1
envs_per_worker = 2

[planner]
# Planning is most of the run's work (100 CEM iterations per skill); the learner's 10 EM steps an
# episode are a tenth of it, so the planner takes both cores.
threads = 2
matmul = "$MATMUL"
iterations = 100
population = 100
elite_fraction = 0.5
horizon = 10

[learner]
matmul = "$MATMUL"
em_steps_per_episode = 10
online_fraction = 0.2
freeze_score = true
checkpoint_every = 10
snapshot_every = 500
EOF
    ONLINE_CK=$OUT/online/online.safetensors
    # An online run carried over from another machine (scripts/carry-out.sh): its exported
    # weights, replay and episode records; the learner resumes from them with fresh Adam moments.
    if [ ! -e "$ONLINE_CK" ] && [ -f "$CARRIED_RESULTS/online/online.safetensors" ]; then
        echo "resuming the online run from $CARRIED_RESULTS/online"
        mkdir -p "$OUT/online"
        cp -r "$CARRIED_RESULTS/online/." "$OUT/online/"
    fi
    # A finished run is not started again: its learner would write a new checkpoint at the stop,
    # and the evaluation of the old one could not be resumed.
    # Counted as `salt up --episodes` counts them: the episodes the learner stored whole, as the
    # run's checkpoint records them (exact after a stop). The workers' episode records can lack
    # a few of them (those of a killed worker's last chunks), so they would never reach the count.
    collected() {
        if [ -d "$OUT/online" ]; then
            "$SALT" stats --run-dir "$OUT/online" --json | sed -n 's/.*"episodes":\([0-9]*\).*/\1/p'
        else
            echo 0
        fi
    }
    [ "$(collected)" -ge "$ONLINE_EPISODES" ] || shipped antmaze-medium-online.safetensors || "$SALT" up --config "$RUN_FILE" --episodes "$ONLINE_EPISODES"
    # `salt up` also ends cleanly when it is stopped by a signal: only a full run goes on.
    if [ "$(collected)" -lt "$ONLINE_EPISODES" ] && ! shipped antmaze-medium-online.safetensors; then
        echo "the online run stopped after $(collected) of $ONLINE_EPISODES episodes: start this script again to go on"
        exit 1
    fi

    ONLINE=$OUT/online.safetensors
    shipped_or antmaze-medium-online.safetensors "$ONLINE" "$SALT" export --checkpoint "$ONLINE_CK" --out "$ONLINE"

    inspect_model online "$ONLINE"
    step "evaluate SALT after online finetuning"
    evaluate eval-online --checkpoint "$ONLINE" --method salt --matmul "$EVAL_MATMUL"

    step "raw-state planning baseline (OPOSM-like): $PRESET without state abstraction, $EPOCHS epochs"
    # The same networks, windows and epochs, with S_k = the normalised o_{kH}: what planning gains or
    # loses from learning the abstract states.
    RAW=$RUNS/$PRESET/antmaze-neural-$PRESET-raw
    RAW_CK=$RAW/checkpoint.safetensors
    carry_in "$RAW_CK" "$PWD/models/in-progress/antmaze-neural-$PRESET-raw.safetensors" "antmaze-neural-$PRESET-raw"
    # shellcheck disable=SC2046
    shipped antmaze-medium-raw-state.safetensors \
        || "$SALT" train --config "$PRESET" --raw-state --dataset "$DATA" --out "$RAW" --epochs "$EPOCHS" --matmul "$MATMUL" --checkpoint-minutes 10 $(resume_if "$RAW_CK" "$RAW_CK")
    RAW_MODEL=$RAW/raw-state.safetensors
    shipped_or antmaze-medium-raw-state.safetensors "$RAW_MODEL" "$SALT" export --checkpoint "$RAW_CK" --out "$RAW_MODEL"
    inspect_model raw-state "$RAW_MODEL"
    evaluate eval-raw-state --checkpoint "$RAW_MODEL" --method salt --matmul "$EVAL_MATMUL"
    # The diagnoses come after every row of the table: the rows the paper reports first, then
    # what tells where the loss is. Online finetuning and raw-state training are most of the
    # job's hours, so they are not kept waiting behind refits and their evaluations.
    # Networks fitted on the trained encoders (`fitted NAME COMMAND...` leaves $OUT/NAME in place).
    # A fit carried from another machine (scripts/carry-out.sh) is used where it was fitted to
    # this offline model (the SHA-256 beside it): one made again here would read another
    # dataset's windows, and its carried evaluations could not go on.
    fitted() {
        local name=$1 carried=$CARRIED_RESULTS/fitted/$1
        shift
        [ -f "$OUT/$name" ] && return
        if [ -f "$carried" ] && [ "$(cat "$carried.offline-sha256" 2> /dev/null)" = "$(sha256sum "$OFFLINE" | cut -d' ' -f1)" ]; then
            echo "$name, fitted on another machine: $carried"
            cp "$carried" "$OUT/$name"
        else
            "$@"
        fi
    }

    # The model's choice among the data's skills (`--method choice`): at every decision the
    # behaviour policy is run ahead towards the goal and towards 7 random cells, and the model
    # picks the sequence it scores highest. After epoch 35 the score model as EM trained it picked
    # the goal's look-ahead less often than chance (5 of 50 goals); refitted (`salt probe fit-score`,
    # 20,000 steps at lr 1e-3) it reached 7-12 of 50, as many as or more than the oracle's skills
    # (7), whether with goals drawn from the data, with the windows' own goals, or with maze
    # distances (docs/behaviour-policy.md). Diagnoses beside the table, not rows of it; the
    # paper's CEM runs on the straight-line refit.
    step "the model's choice among the data's skills, as trained and with the score refitted on relabelled goals"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-choice --checkpoint "$OFFLINE" --method choice
    fitted score-relabelled.safetensors "$SALT" probe fit-score --checkpoint "$OFFLINE" --dataset "$DATA" --out "$OUT/score-relabelled.safetensors"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-choice-relabelled --checkpoint "$OUT/score-relabelled.safetensors" --method choice
    fitted score-maze.safetensors "$SALT" probe fit-score --checkpoint "$OFFLINE" --dataset "$DATA" --score-target maze --out "$OUT/score-maze.safetensors"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-choice-maze --checkpoint "$OUT/score-maze.safetensors" --method choice

    # Beyond the paper: a goal-conditioned skill proposal fitted to the encoder's skills
    # (`salt probe fit-proposal`), its mean executed with no search: behaviour cloning in skill space,
    # as cheap as the oracle. The search from it (`--start proposal`) runs with the diagnoses
    # after the table.
    step "a skill proposal fitted to the data's skills"
    fitted proposal.safetensors "$SALT" probe fit-proposal --checkpoint "$OFFLINE" --dataset "$DATA" --out "$OUT/proposal.safetensors"
    evaluate eval-proposal --checkpoint "$OUT/proposal.safetensors" --method proposal

    # Policies fitted to the trained encoders' skills (`fit_policy WIDTH`: $OUT/policy-WIDTH.safetensors).
    # The paper gives the policy as "a 2-layer MLP" without a width. After epoch 18 the preset's
    # EM-trained 2x256 policy carried out the data's skills to 1 goal in 50, a 2x256 fitted on
    # the same skills to 5 and a 2x512 to 12 (docs/behaviour-policy.md): the fits tell the policy's
    # training from its width. Reported beside the preset's rows, not instead of them.
    fit_policy() {
        fitted "policy-$1.safetensors" "$SALT" probe fit-policy --checkpoint "$OFFLINE" --dataset "$DATA" --out "$OUT/policy-$1.safetensors" \
            --steps "${FIT_STEPS:-10000}" --lr 1e-3 --policy-hidden "$1"
    }
    step "policies fitted to the trained encoders' skills, with the data's skills"
    fit_policy 256
    evaluate eval-oracle-p256 --checkpoint "$OUT/policy-256.safetensors" --method oracle
    fit_policy 512
    evaluate eval-oracle-p512 --checkpoint "$OUT/policy-512.safetensors" --method oracle

    # Diagnoses with the paper's CEM, beside the table rather than rows of it, so they come after
    # every row: at 100 trials (DIAG_TRIALS) each is about 2 hours of planning on two cores where
    # the choice and oracle diagnoses above take tens of minutes
    # (docs/benchmarks.md#planning-several-environments-together).
    step "diagnoses with the paper's CEM: the refitted score model, the fitted 2x512 policy, and the search from the skill proposal"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-offline-relabelled --checkpoint "$OUT/score-relabelled.safetensors" --method salt --matmul "$EVAL_MATMUL"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-offline-p512 --checkpoint "$OUT/policy-512.safetensors" --method salt --matmul "$EVAL_MATMUL"
    EVAL_TRIALS=${DIAG_TRIALS:-100} evaluate eval-offline-from-proposal --checkpoint "$OUT/proposal.safetensors" --method salt --start proposal --start-std 0.2 --matmul "$EVAL_MATMUL"
    step "done: results in $OUT/eval-*/summary.json"
}
main "$@"
exit
