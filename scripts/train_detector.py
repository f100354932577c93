#!/usr/bin/env python
"""Train the region classifier of the detector (ssp_pose.detect) on generated scenes.

    python scripts/train_detector.py --data ROOT --split train --out DIR [--val-data ROOT
        --val-split val] [--epochs 30] [--width 16] [--seed 0] [--workers 2]

The split's frames are segmented once and their region samples cached in DIR/regions_{split}.npz
(reused when the frames and the code that makes the samples are the same); the classifier trains from scratch, writes DIR/last.pt
every epoch (a stopped run resumes from it with the same command) and DIR/detector.pt at the end
(the shipped form: ssp_pose/checkpoints/detector.pt), and DIR/run.json (recipe, losses, time,
and with --val-data the mask AP of the val split's detections).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields
from pathlib import Path

from simdata.utils.atomic import atomic_write_json
from simdata.utils.cli import OneLineParser, fail


def main(argv=None) -> int:
    from ssp_pose.detect_train import DetectorTrainConfig

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset root (NOCS layout, this generator's output)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--source", default="CAMERA")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--val-data", default=None, help="dataset root of the validation split")
    ap.add_argument("--val-split", default="val")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of the split only")
    ap.add_argument("--workers", type=int, default=1, help="processes that segment the frames")
    ap.add_argument("--min-score", type=float, default=0.05, help="lowest score kept for the val AP")
    for f in fields(DetectorTrainConfig):
        ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    args = ap.parse_args(argv)
    try:
        cfg = DetectorTrainConfig(**{f.name: getattr(args, f.name) for f in fields(DetectorTrainConfig)})
        for name in ("epochs", "batch_size", "width", "threads", "workers"):
            v = getattr(cfg, name, None) if name != "workers" else args.workers
            if v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
        if not cfg.lr > 0:
            raise ValueError(f"--lr must be positive, got {cfg.lr}")
        if args.limit is not None and args.limit < 1:
            raise ValueError(f"--limit must be at least 1, got {args.limit}")
        root = Path(args.data)
        if not (root / args.source / f"{args.split}_list.txt").is_file():
            raise ValueError(f"--data {root}: no {args.source}/{args.split}_list.txt")
        if args.val_data and not (Path(args.val_data) / args.source / f"{args.val_split}_list.txt").is_file():
            raise ValueError(f"--val-data {args.val_data}: no {args.source}/{args.val_split}_list.txt")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        print(f"config {cfg}", flush=True)
        from ssp_pose.detect_train import cache_ap, load_or_build_cache, predict_cache, train_classifier
        train = load_or_build_cache(root, args.source, args.split, out / f"regions_{args.split}.npz",
                                    args.workers, args.limit)
        val = None
        if args.val_data:
            val = load_or_build_cache(Path(args.val_data), args.source, args.val_split,
                                      out / f"regions_{args.val_split}.npz", args.workers)
        summary = train_classifier(train, cfg, out, val)
        summary.update(data=str(root), split=args.split, frames=int(train["frame"].max()) + 1 if len(train["frame"]) else 0)
        if val is not None:
            from ssp_pose.detect import Detector
            model = Detector.from_checkpoint(out / "detector.pt").model
            probs, iou = predict_cache(model, val)
            doc = cache_ap(val, probs, iou, args.min_score)
            summary["val"] = {"data": args.val_data, "split": args.val_split, "min_score": args.min_score, **doc}
            from ssp_pose.detect_eval import format_ap
            print(format_ap(doc, f"{args.val_split} of {args.val_data}"))
        atomic_write_json(out / "run.json", summary)
    except ValueError as e:
        return fail(e)
    print(f"wrote {Path(args.out) / 'detector.pt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
