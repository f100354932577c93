#!/usr/bin/env python
"""Speed of the detector (ssp_pose.detect) on 640 x 480 frames, batch 1, on this CPU.

    python bench/detect_speed.py --data ROOT [--split test] [--frames 20] [--threads 1]
        [--detector FILE] [--json OUT.json]

Times :meth:`ssp_pose.detect.Detector.detect` on the first ``--frames`` frames of a split (colour,
sensor depth, intrinsics as the generator writes them), after one warm-up frame, and prints the
median and mean time per frame, frames per second (1 / median) and the share of the time in the
segmenter, the region crops and the classifier. Target: >= 5 frames/s.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from simdata import nocs_io
from simdata.utils.atomic import atomic_write_json
from simdata.utils.cli import OneLineParser, fail

TARGET_FPS = 5.0


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset root (NOCS layout)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", default="CAMERA")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--detector", default=None, help="default: the shipped detector")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    try:
        from ssp_pose.data.dataset import load_intrinsics
        from ssp_pose.detect import Detector, detections_from_probs, region_inputs, segment_regions

        if args.frames < 1 or args.threads < 1:
            raise ValueError("--frames and --threads must be at least 1")
        root = Path(args.data)
        entries = nocs_io.read_list(root / args.source / f"{args.split}_list.txt")[:args.frames + 1]
        K = load_intrinsics(root, args.source, None)
        det = Detector.from_checkpoint(args.detector, num_threads=args.threads)
        frames = []
        for e in entries:
            p = root / args.source / e
            rgb = cv2.imread(f"{p}_color.png", cv2.IMREAD_COLOR)
            if rgb is None:
                raise ValueError(f"{p}_color.png: not a readable image")
            frames.append((np.ascontiguousarray(rgb[:, :, ::-1]), nocs_io.read_depth(f"{p}_depth.png")))
    except ValueError as e:
        return fail(e)
    total, stage_s = [], {"segment": [], "crops": [], "classify": []}
    n_det = 0
    for i, (rgb, depth) in enumerate(frames):
        t0 = time.perf_counter()
        regions = segment_regions(depth.astype(np.float64) / 1000.0, K)
        t1 = time.perf_counter()
        crops, feats, masks, parts = region_inputs(rgb, depth.astype(np.float64) / 1000.0, regions)
        t2 = time.perf_counter()
        out = detections_from_probs(masks, *det.classify(crops, feats), det.min_score, parts)
        t3 = time.perf_counter()
        if i == 0:
            continue  # warm-up
        n_det += len(out["class_ids"])
        total.append(t3 - t0)
        for k, dt in zip(stage_s, (t1 - t0, t2 - t1, t3 - t2)):
            stage_s[k].append(dt)
    med = statistics.median(total)
    doc = {"frames": len(total), "size": [int(frames[0][0].shape[1]), int(frames[0][0].shape[0])],
           "threads": args.threads, "median_s": med, "mean_s": statistics.fmean(total), "fps": 1.0 / med,
           "share": {k: sum(v) / sum(total) for k, v in stage_s.items()},
           "detections_per_frame": n_det / len(total), "target_fps": TARGET_FPS}
    print(f"detector, {doc['size'][0]}x{doc['size'][1]}, batch 1, {args.threads} thread(s), {len(total)} frames: "
          f"median {1000 * med:.0f} ms, mean {1000 * doc['mean_s']:.0f} ms, {doc['fps']:.1f} frames/s "
          f"(target >= {TARGET_FPS:g}: {'met' if doc['fps'] >= TARGET_FPS else 'MISSED'}); time in "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in doc["share"].items()))
    if args.json:
        atomic_write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
