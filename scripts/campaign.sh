#!/usr/bin/env bash
# The shipped model's training campaign, reproducible and resumable: run it again after
# an interruption and every step continues where it stopped (generation --resume, training --resume).
#
#   bash scripts/campaign.sh [DATA_DIR] [RUNS_DIR]        # defaults: data/sim2, runs
#
# 1. data: a 30,000-frame training split (3000 scenes x 10, seed 100), a validation split (24 x 5,
#    seed 2027) whose first 60 frames are scored during training, and the held-out test split
#    (40 x 5, seed 2026, unseen instances) the model card reports;
# 2. training: configs/D_cpu.yaml warm-started from the shipped checkpoint (--init), validation every
#    50 steps (log.csv, curves.png), checkpoints every 50 steps;
# 3. evaluation on the test split, the previous model's figures beside the new ones, and the
#    packaging command (scripts/ship_model.py) printed: run it once the figures are read.
# Environment: WORKERS (generation processes, default 2), THREADS (torch threads, default 1: on a machine shared with other jobs two OpenMP threads spin-wait on each other and run up to 10x slower),
# STEPS (training steps of this stage, default 800), STAGE (run folder name, default D_cpu_s1).
set -euo pipefail
here="$PWD"
cd "$(dirname "$0")/.."
# DATA and RUNS given are relative to the folder it was called from; the defaults to the repository
abspath() { case "$1" in /*) echo "$1" ;; *) echo "$here/$1" ;; esac; }
DATA="data/sim2"
if [ $# -ge 1 ]; then DATA="$(abspath "$1")"; fi
RUNS="runs"
if [ $# -ge 2 ]; then RUNS="$(abspath "$2")"; fi
PY="${PY:-.venv/bin/python}"
W="${WORKERS:-2}"
STAGE="${STAGE:-D_cpu_s1}"
STEPS="${STEPS:-800}"
case "$STEPS" in ''|*[!0-9]*) echo "campaign.sh: error: STEPS must be a whole number >= 4, got '$STEPS'" >&2; exit 2 ;; esac
[ "$STEPS" -ge 4 ] || { echo "campaign.sh: error: STEPS must be >= 4 (four epochs), got $STEPS" >&2; exit 2; }
gen() { "$PY" scripts/generate_scenes.py --out "$DATA" --frames-per-scene "$2" --num-scenes "$1" --seed "$3" \
        --split "$4" --workers "$W" --quiet --resume; }
gen 40 5 2026 test
gen 24 5 2027 val
for n in $(seq 100 100 3000); do gen "$n" 10 100 train; done   # a list after every 100 scenes

OUT="$RUNS/$STAGE"
RESUME=(); [ -f "$OUT/last.pt" ] && RESUME=(--resume)
"$PY" scripts/train.py --config configs/D_cpu.yaml --data "$DATA" --out "$OUT" \
    --init ssp_pose/checkpoints/ssp_pose_d_cpu.pt --val-data "$DATA" --val-every 50 --val-frames 60 \
    --set train.epochs=4 --set "train.steps_per_epoch=$((STEPS / 4))" --seed 2 --threads "${THREADS:-1}" \
    --ckpt-every 50 --no-progress "${RESUME[@]}"
"$PY" scripts/eval.py --checkpoint ssp_pose/checkpoints/ssp_pose_d_cpu.pt --data "$DATA" --split test \
    --out "$RUNS/eval_previous"
"$PY" scripts/eval.py --checkpoint "$OUT/final.pt" --data "$DATA" --split test --out "$RUNS/eval_$STAGE"
echo "compare $RUNS/eval_$STAGE/metrics.json with $RUNS/eval_previous/metrics.json; if better, ship with:"
echo "  $PY scripts/ship_model.py --run $OUT --data $DATA --eval $RUNS/eval_$STAGE --previous-eval $RUNS/eval_previous"
