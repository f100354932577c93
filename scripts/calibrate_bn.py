#!/usr/bin/env python
"""Re-estimate a trained model's batch-norm statistics on plain training samples (PreciseBN).

    python scripts/calibrate_bn.py --checkpoint RUN/final.pt --data DATA --out RUN/final_bn.pt \
        [--batches 64] [--frames N] [--seed 0] [--threads N]

A training leaves exponential averages of augmented batches, taken on the optimiser's fast
weights (Ranger's Lookahead), as the running statistics; inference runs on plain samples. This
pass resets them and averages them over ``--batches`` batches of unaugmented samples of DATA's
train split (``ssp_pose.engine.recalibrate_batch_norm``), drawn from its first ``--frames``
frames (list order: generation order, so a split that grows does not change the draw); no
parameter changes. The shared
encoder's batch norms get the observed points' and the priors' statistics apart
(``ssp_pose.gcn3d.StreamBatchNorm1d``): for a checkpoint written before the two were kept apart,
whose single set blended them, this is the fix (the shipped s7 model: test IoU75 45.8 -> 49.5,
5deg5cm 35.2 -> 41.6, 10deg5cm 57.6 -> 60.8); after a training that kept them apart it changed
nothing measurable (README, training section). The output is the input checkpoint with the new
statistics (in its own dtypes) and a ``bn_calibration`` record (data, batches, samples, seed),
written atomically; the input file is left as it was.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from simdata.utils.cli import OneLineParser, fail


def calibrate(checkpoint: Path, data: Path, out: Path, batches: int = 64, seed: int = 0,
              frames: int | None = None) -> dict:
    """Load ``checkpoint``, recalibrate on ``data``'s train split, write ``out``; the record."""
    from ssp_pose.data.dataset import PoseDataset, collate
    from simdata.prior import load_prior, subsample_prior
    from ssp_pose.engine import recalibrate_batch_norm
    from ssp_pose.rewrite import first_frames_pool, load_for_rewrite, save_rewritten

    ckpt, config, model, dtypes = load_for_rewrite(checkpoint)
    prior = subsample_prior(load_prior(), config.model.n_prior_points)
    ds = PoseDataset(data, split="train", n_points=config.model.n_points, prior=prior, seed=seed)
    pool = first_frames_pool(ds, frames, data)
    bs = config.train.batch_size
    n = min(len(pool), batches * bs)
    idx = np.random.default_rng(seed).choice(pool, n, replace=False)
    loader = DataLoader(Subset(ds, idx.tolist()), batch_size=bs, collate_fn=collate, drop_last=n >= bs)
    seen = recalibrate_batch_norm(model, loader)
    record = {"data": str(Path(data).resolve()), "split": "train", "frames": int(frames or len(ds.frames)),
              "batches": len(loader),
              "samples": seen, "seed": int(seed), "source_checkpoint": str(checkpoint.resolve())}
    save_rewritten(ckpt, model, dtypes, out, bn_calibration=record)
    return record


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="training checkpoint {'config', 'model', ...}")
    ap.add_argument("--data", required=True, help="dataset root with a CAMERA train split")
    ap.add_argument("--out", required=True, help="the calibrated checkpoint to write")
    ap.add_argument("--batches", type=int, default=64, help="batches of train.batch_size samples")
    ap.add_argument("--frames", type=int, default=None, help="draw from the first N frames (default: all)")
    ap.add_argument("--seed", type=int, default=0, help="which samples, and their point draws")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args(argv)
    try:
        from ssp_pose.rewrite import check_positive, check_rewrite_paths

        check_positive(batches=args.batches, frames=args.frames, threads=args.threads)
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        check_rewrite_paths(args.checkpoint, args.data, args.out)
        record = calibrate(Path(args.checkpoint), Path(args.data), Path(args.out), args.batches, args.seed,
                           args.frames)
    except ValueError as e:
        return fail(e)
    print(f"wrote {args.out} (batch norm statistics over {record['samples']} samples)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
