#!/usr/bin/env bash
# The ablation (paper Table II rows) at one CPU budget, with two training seeds a row,
# resumable: run it again after an interruption and each run continues (--resume) or is skipped
# when its evaluation exists.
#
#   bash scripts/ablation.sh [DATA_DIR] [RUNS_DIR]       # defaults: data/sim2, runs/ablation
#
# Every row: configs/<ROW>_cpu.yaml (D: configs/D_cpu.yaml), trained from scratch on DATA's train
# split with the same schedule (STEPS optimiser steps of 32, warm-up STEPS/10, cosine from 72 %),
# at POINTS observed points, seeds SEEDS; evaluated on DATA's held-out test split (GT masks);
# the table (mean ± half the range over the seeds) is printed at the end and written to
# RUNS_DIR/table.md.
# Environment: ROWS (default "A1 A2 A3 B2 D"), SEEDS (default "1 2"), STEPS (default 200),
# POINTS (default 256), THREADS (torch threads, default 1).
set -euo pipefail
here="$PWD"
cd "$(dirname "$0")/.."
# DATA and RUNS given are relative to the folder it was called from; the defaults to the repository
abspath() { case "$1" in /*) echo "$1" ;; *) echo "$here/$1" ;; esac; }
DATA="data/sim2"
if [ $# -ge 1 ]; then DATA="$(abspath "$1")"; fi
RUNS="runs/ablation"
if [ $# -ge 2 ]; then RUNS="$(abspath "$2")"; fi
PY="${PY:-.venv/bin/python}"
ROWS="${ROWS:-A1 A2 A3 B2 D}"
SEEDS="${SEEDS:-1 2}"
STEPS="${STEPS:-200}"
POINTS="${POINTS:-256}"
T="${THREADS:-1}"
case "$STEPS" in ''|*[!0-9]*) echo "ablation.sh: error: STEPS must be a whole number >= 10, got '$STEPS'" >&2; exit 2 ;; esac
[ "$STEPS" -ge 10 ] || { echo "ablation.sh: error: STEPS must be >= 10 (warm-up STEPS/10, two epochs), got $STEPS" >&2; exit 2; }
table=()
for seed in $SEEDS; do
  for row in $ROWS; do
    out="$RUNS/${row}_s$seed"
    if [ ! -f "$RUNS/eval_${row}_s$seed/metrics.json" ]; then
      if [ ! -f "$out/final.pt" ]; then
        resume=(); [ -f "$out/last.pt" ] && resume=(--resume)
        "$PY" scripts/train.py --config "configs/${row}_cpu.yaml" --data "$DATA" --out "$out" \
            --seed "$seed" --threads "$T" --no-progress --ckpt-every 50 \
            --set model.n_points="$POINTS" --set train.epochs=2 --set "train.steps_per_epoch=$((STEPS / 2))" \
            --set "train.warmup_steps=$((STEPS / 10))" "${resume[@]}"
      fi
      "$PY" scripts/eval.py --checkpoint "$out/final.pt" --data "$DATA" --split test \
          --out "$RUNS/eval_${row}_s$seed" --threads "$T"
    fi
  done
done
for row in $ROWS; do
  dirs=""; for seed in $SEEDS; do dirs="${dirs:+$dirs,}$RUNS/eval_${row}_s$seed"; done
  table+=("$row=$dirs")
done
# the table into a temporary file first: a failing table script leaves an earlier table.md as it was
"$PY" scripts/ablation_table.py "${table[@]}" > "$RUNS/.table.md.tmp"
mv "$RUNS/.table.md.tmp" "$RUNS/table.md"
cat "$RUNS/table.md"
