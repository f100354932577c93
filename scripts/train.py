#!/usr/bin/env python
"""Train SSP-Pose.

    python scripts/train.py --config configs/D.yaml --data DIR [--data DIR2 --ratio 3:1] \
        --out RUN_DIR [--max-steps N] [--resume] [--set train.lr=1e-3 ...]

    torchrun --nproc_per_node 4 scripts/train.py --config configs/D.yaml --data DIR --out RUN_DIR

DIR is our generator's output or an SPD-prepared CAMERA25 root (its CAMERA/train split); a second
--data is a public CAMERA25/REAL275 root read as source --real-source (default Real), mixed with
the first at --ratio (default 3:1). train.batch_size is the global batch; with torchrun each
process takes batch_size / W of it. RUN_DIR gets config.yaml, run.json, log.csv, last.pt (resume
checkpoint) and final.pt ({"config", "model", "step", "total_steps"}); with --val-data also the
validation metrics in log.csv and curves.png (loss and metrics against steps); with --ema DECAY
also final_ema.pt, the moving average of the weights (validated beside the model: ema_val_*).

Example (the shipped model's recipe, warm start from the shipped weights):

    python scripts/train.py --config configs/D_cpu.yaml --data data/sim --out runs/D_cpu \
        --val-data data/sim --val-every 100 --init ssp_pose/checkpoints/ssp_pose_d_cpu.pt
"""
from __future__ import annotations

import argparse
import sys

from simdata.utils.cli import OneLineParser, fail
from ssp_pose.train import DEFAULT_ROTATION_DEG, TrainOptions, load_config, parse_ratio, train


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="config YAML (configs/*.yaml)")
    ap.add_argument("--data", action="append", required=True, metavar="DIR",
                    help="dataset root or training pack (scripts/pack_data.py); give twice for synthetic + public (mixed at --ratio)")
    ap.add_argument("--ratio", default=None, help="samples per block of each --data, e.g. 3:1 (default 3:1)")
    ap.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="stop after this many optimiser steps in total (schedule unchanged)")
    ap.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    ap.add_argument("--init", default=None, metavar="CKPT",
                    help="start from this checkpoint's weights (fresh optimiser and schedule)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. train.lr=1e-3 (repeatable)")
    ap.add_argument("--seed", type=int, default=None, help="shorthand for --set train.seed=S")
    ap.add_argument("--num-workers", type=int, default=None, help="DataLoader workers (default train.num_workers)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--log-every", type=int, default=10, help="steps per log.csv row (mean over them)")
    ap.add_argument("--ckpt-every", type=int, default=None,
                    help="steps between checkpoints (default: one epoch; 0: only at the end)")
    ap.add_argument("--real-source", default="Real", choices=["Real", "CAMERA"],
                    help="source of the second --data root")
    ap.add_argument("--no-augment", action="store_true", help="no geometric augmentation")
    ap.add_argument("--rotation-deg", type=float, default=DEFAULT_ROTATION_DEG, metavar="DEG",
                    help="augmentation: turn about the camera origin (random axis) up to DEG "
                         f"(default {DEFAULT_ROTATION_DEG:g}, GPV's)")
    ap.add_argument("--mask-mode", default="gt", choices=["gt", "perturbed"],
                    help="observed masks: ground truth or detector-like perturbed")
    ap.add_argument("--depth", default="noisy", choices=["noisy", "clean", "mixed"],
                    help="depth images: sensor, noise-free, or half of each (our data only)")
    ap.add_argument("--prior", default=None, help="category prior .npy (default simdata/data/shape_prior.npy)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--sync-bn", action="store_true", help="SyncBatchNorm across processes (CUDA)")
    ap.add_argument("--val-data", default=None, metavar="DIR",
                    help="score a fixed subset of DIR's --val-split with the NOCS protocol during training")
    ap.add_argument("--val-split", default="val", choices=["val", "test"])
    ap.add_argument("--val-frames", type=int, default=60, help="first frames of the split to use")
    ap.add_argument("--val-every", type=int, default=None,
                    help="steps between validations (default: every checkpoint)")
    ap.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                    help="also keep an exponential moving average of the weights (e.g. 0.998; ours, not "
                         "the paper's): RUN_DIR/final_ema.pt, validated beside the model (default 0 = off)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
            import torch

            torch.set_num_threads(args.threads)
        overrides = list(args.overrides) + ([f"train.seed={args.seed}"] if args.seed is not None else [])
        cfg = load_config(args.config, overrides)
        ratio = parse_ratio(args.ratio) if args.ratio is not None else None
        options = TrainOptions(
            data=args.data, out=args.out, ratio=ratio, max_steps=args.max_steps, resume=args.resume, init=args.init,
            num_workers=args.num_workers, device=args.device, log_every=args.log_every,
            ckpt_every=args.ckpt_every, real_source=args.real_source, augment=not args.no_augment,
            rotation_deg=args.rotation_deg,
            mask_mode=args.mask_mode, depth=args.depth, prior=args.prior, progress=not args.no_progress,
            sync_bn=args.sync_bn, val_data=args.val_data, val_split=args.val_split,
            val_frames=args.val_frames, val_every=args.val_every, ema=args.ema)
        train(cfg, options)
    except ValueError as e:
        return fail(e)
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
