#!/usr/bin/env bash
# The capacity campaign (issue 31): configs/D_half.yaml - half the paper's widths, 3.3 M parameters
# against the shipped D_cpu's 0.98 M, bf16 autocast (1.9x the float32 step on an avx512_bf16 CPU,
# bench/train_speed.py --bf16) - trained from scratch in stages on a growing first part of
# the shipped model's training split (seed 100, 10 frames a scene). Resumable: run the same command
# again after an interruption and every step continues where it stopped (generation --resume,
# training --resume from RUN/last.pt).
#
#   bash scripts/campaign_capacity.sh [DATA_DIR] [RUNS_DIR]     # defaults: data/capacity, runs/capacity
#
# 1. data: the first SCENES scenes of the training split (grown by 100 scenes at a time), and the
#    val split (24 x 5, seed 2027) under VAL_DATA, whose first 60 frames are scored during training;
# 2. training: stage STAGE for STEPS steps (4 epochs; warm-up 100, flat, cosine from 72 %),
#    validation every 50 steps (log.csv, curves.png), a checkpoint every 25 steps (last.pt); a new
#    stage on more scenes starts from the last one's weights: STAGE=s2 SCENES=1000 INIT=RUNS/s1/final.pt;
# 3. the stage's final.pt and the shipped model scored on the whole val split (scripts/eval.py), side
#    by side; ship only if val says it is better.
# Environment: SCENES (default 300), STAGE (run folder name, default s1), STEPS (default 2000, a
# multiple of 4), INIT (checkpoint a stage starts from; default none: from scratch), SEED (default 0),
# VAL_DATA (a root holding the val split, used as it is; default: generated into DATA), WORKERS (generation processes, default 1), THREADS (torch threads,
# default 1), NUM_WORKERS (training loader processes, default 0: data in the training process, one
# core in all), PY (default .venv/bin/python).
set -euo pipefail
here="$PWD"
cd "$(dirname "$0")/.."
abspath() { case "$1" in /*) echo "$1" ;; *) echo "$here/$1" ;; esac; }
DATA="$PWD/data/capacity"
if [ $# -ge 1 ]; then DATA="$(abspath "$1")"; fi
RUNS="$PWD/runs/capacity"
if [ $# -ge 2 ]; then RUNS="$(abspath "$2")"; fi
VAL="$DATA"; [ -n "${VAL_DATA:-}" ] && VAL="$(abspath "$VAL_DATA")"
PY="${PY:-.venv/bin/python}"
SCENES="${SCENES:-300}"
STAGE="${STAGE:-s1}"
STEPS="${STEPS:-2000}"
whole() { case "$2" in ''|*[!0-9]*) echo "campaign_capacity.sh: error: $1 must be a whole number, got '$2'" >&2; exit 2 ;; esac; }
whole SCENES "$SCENES"; whole STEPS "$STEPS"; whole SEED "${SEED:-0}"
[ "$SCENES" -ge 100 ] && [ $((SCENES % 100)) -eq 0 ] || { echo "campaign_capacity.sh: error: SCENES must be a multiple of 100, got $SCENES" >&2; exit 2; }
[ "$STEPS" -ge 4 ] && [ $((STEPS % 4)) -eq 0 ] || { echo "campaign_capacity.sh: error: STEPS must be a multiple of 4 (four epochs), got $STEPS" >&2; exit 2; }
INIT_ARGS=()
if [ -n "${INIT:-}" ]; then
    INIT="$(abspath "$INIT")"
    [ -f "$INIT" ] || { echo "campaign_capacity.sh: error: INIT $INIT: no such checkpoint" >&2; exit 2; }
    INIT_ARGS=(--init "$INIT")
fi
gen() { "$PY" scripts/generate_scenes.py --out "$1" --num-scenes "$2" --frames-per-scene "$3" --seed "$4" \
        --split "$5" --workers "${WORKERS:-1}" --quiet --resume; }
if [ -n "${VAL_DATA:-}" ]; then   # the caller's val split: used as it is, never regenerated
    [ -f "$VAL/CAMERA/val_list.txt" ] || { echo "campaign_capacity.sh: error: VAL_DATA $VAL: no CAMERA/val_list.txt" >&2; exit 2; }
else
    gen "$VAL" 24 5 2027 val
fi
for n in $(seq 100 100 "$SCENES"); do gen "$DATA" "$n" 10 100 train; done   # a list after every 100 scenes

OUT="$RUNS/$STAGE"
RESUME=(); [ -f "$OUT/last.pt" ] && RESUME=(--resume)
"$PY" scripts/train.py --config configs/D_half.yaml --data "$DATA" --out "$OUT" "${INIT_ARGS[@]}" \
    --val-data "$VAL" --val-every 50 --val-frames 60 --set train.epochs=4 \
    --set "train.steps_per_epoch=$((STEPS / 4))" --seed "${SEED:-0}" --threads "${THREADS:-1}" \
    --num-workers "${NUM_WORKERS:-0}" --ckpt-every 25 --no-progress "${RESUME[@]}"
"$PY" scripts/eval.py --checkpoint ssp_pose/checkpoints/ssp_pose_d_cpu.pt --data "$VAL" --split val \
    --threads "${THREADS:-1}" --out "$RUNS/eval_shipped_val"
"$PY" scripts/eval.py --checkpoint "$OUT/final.pt" --data "$VAL" --split val --threads "${THREADS:-1}" \
    --out "$RUNS/eval_${STAGE}_val"
echo "compare $RUNS/eval_${STAGE}_val/metrics.json with $RUNS/eval_shipped_val/metrics.json (val); ship only if better"
