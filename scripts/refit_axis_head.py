#!/usr/bin/env python
"""Re-fit the last layers of a trained model's r_y branch with a direction logit (axis_sign).

    python scripts/refit_axis_head.py --checkpoint CKPT --data DATA --out OUT.pt \
        [--frames N] [--samples 12000] [--epochs 100] [--lr 1e-3] [--seed 0] [--threads N]

A model trained with the plain L1 on r_y fits upright objects but leaves lying ones about 90 degrees
off: where its features do not tell which end of the axis is up, the pulls of the two ends cancel
and the prediction stays perpendicular to both (``ssp_pose.losses.pose_loss``, README). Its features
hold the axis *line* all the same (a linear probe on the r_y branch's pooled features finds the line
of toppled bottles, cans and mugs to a median 9 degrees on the test split, where the head itself is
90 degrees off), so this script keeps the network and re-fits only the r_y branch's global layers
(Linear, batch norm, ReLU, Linear) with ``model.axis_sign`` switched on: the vector against the
nearer end of the axis, a direction logit by cross-entropy, the confidence against its target
(``ssp_pose.losses.r_y_terms``). Its input - the branch's max-pooled point features - is computed
once, in inference mode, on ``--samples`` training samples drawn from DATA's first ``--frames``
frames with the training augmentation; the layers are fitted in inference mode too (batch norm's
running statistics fixed, no dropout), so the fitted function is the one inference runs. Nothing
else changes: the encoder, the other heads and every other output are the checkpoint's. One
sample in ten is held out and its share within 10 degrees is printed before and after, upright and
toppled apart. The output is the checkpoint with the new layers (its own dtypes), its config with
``axis_sign`` on, and an ``axis_refit`` record; written atomically, the input kept as it was.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from simdata.utils.cli import OneLineParser, fail


def _pooled_features(model, ds, idx, batch: int = 64):
    from ssp_pose.data.dataset import collate

    feats, axes = [], []
    with torch.no_grad():
        for s in range(0, len(idx), batch):
            b = collate([ds[int(i)] for i in idx[s:s + batch]])
            _, _, feat, glob = model._encode_obs(b["points"], b["category"])
            feats.append(model.pose_head.pooled("rot_y", feat, glob))
            axes.append(b["R"][:, :, 1])
    return torch.cat(feats), torch.cat(axes)


def _share_within(head, feats, gy, mask, deg: float = 10.0) -> float | None:
    from ssp_pose.heads import PoseHead

    if not mask.any():
        return None
    with torch.no_grad():
        r_y = PoseHead.r_y_outputs(head(feats[mask]), axis_sign=True)["r_y"]
    return float(((r_y * gy[mask]).sum(-1).clamp(-1, 1).acos().rad2deg() <= deg).double().mean())


def refit(checkpoint: Path, data: Path, out: Path, frames: int | None = None, samples: int = 12000,
          epochs: int = 100, lr: float = 1e-3, seed: int = 0, log=print) -> dict:
    """Load ``checkpoint``, re-fit its r_y branch's global layers on ``data``, write ``out``."""
    import dataclasses

    from ssp_pose.data.dataset import AugmentConfig, PoseDataset
    from simdata.prior import load_prior, subsample_prior
    from ssp_pose.tilt import TOPPLED_DEG, frame_tilts
    from ssp_pose.heads import PoseHead
    from ssp_pose.losses import r_y_terms
    from ssp_pose.model import SSPPose
    from ssp_pose.rewrite import first_frames_pool, load_for_rewrite, save_rewritten

    ckpt, config, old, dtypes = load_for_rewrite(checkpoint)
    if not config.model.direct:
        raise ValueError(f"--checkpoint {checkpoint}: config {config.name!r} has no pose head (direct: false)")
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, axis_sign=True))
    model = SSPPose(config)
    model.load_state_dict(old.state_dict())  # a 4-output r_y layer gets its logit row at zero
    model.eval()

    torch.manual_seed(seed)
    prior = subsample_prior(load_prior(), config.model.n_prior_points)
    ds = PoseDataset(data, split="train", n_points=config.model.n_points, prior=prior, seed=seed,
                     augment=AugmentConfig())
    pool = first_frames_pool(ds, frames, data)
    rng = np.random.default_rng(seed)
    idx = rng.choice(pool, min(samples, len(pool)), replace=False)
    tilt = frame_tilts(ds.instances["frame"], ds.instances["R"][:, :, 1])[idx]
    log(f"features of {len(idx)} samples ({int(np.sum(tilt > TOPPLED_DEG))} toppled) ...")
    feats, gy = _pooled_features(model, ds, idx)
    held = torch.zeros(len(idx), dtype=torch.bool)
    held[torch.as_tensor(rng.permutation(len(idx))[:max(1, len(idx) // 10)])] = True
    toppled = torch.as_tensor(tilt > TOPPLED_DEG)
    head = model.pose_head.rot_y["global"]

    def shares():
        return {g: _share_within(head, feats, gy, held & m)
                for g, m in (("upright", ~toppled), ("toppled", toppled))}

    before = shares()
    fit = ~held
    params = list(head.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    rows = fit.nonzero().flatten()
    bs = 256
    for epoch in range(epochs):
        order = rows[torch.randperm(len(rows), generator=gen)]
        total = 0.0
        for s in range(0, len(order), bs):
            k = order[s:s + bs]
            pred = PoseHead.r_y_outputs(head(feats[k]), axis_sign=True)
            terms = r_y_terms(pred, gy[k], config.loss.conf_k, config.loss.axis_sign_wt)
            loss = sum(terms.values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(k)
        if epoch % 10 == 0 or epoch == epochs - 1:
            log(f"epoch {epoch}: r_y loss {total / len(rows):.4f}")
    after = shares()
    fmt = lambda d: ", ".join(f"{g} {'-' if v is None else f'{100 * v:.1f} %'}" for g, v in d.items())  # noqa: E731
    log(f"held-out samples within 10 deg: before {fmt(before)}; after {fmt(after)}")
    record = {"data": str(Path(data).resolve()), "split": "train", "frames": int(frames or len(ds.frames)),
              "samples": int(len(idx)), "held_out": int(held.sum()), "epochs": int(epochs), "lr": float(lr),
              "seed": int(seed), "held_out_within_10deg_before": before, "held_out_within_10deg_after": after,
              "source_checkpoint": str(checkpoint.resolve())}
    save_rewritten(ckpt, model, dtypes, out, config=config.to_dict(), axis_refit=record)
    return record


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="trained checkpoint {'config', 'model', ...}")
    ap.add_argument("--data", required=True, help="dataset root with a CAMERA train split")
    ap.add_argument("--out", required=True, help="the re-fitted checkpoint to write")
    ap.add_argument("--frames", type=int, default=None, help="draw from the first N frames (default: all)")
    ap.add_argument("--samples", type=int, default=12000, help="training samples to compute features of")
    ap.add_argument("--epochs", type=int, default=100, help="passes over the features")
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    ap.add_argument("--seed", type=int, default=0, help="which samples, their draws, the fit's order")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args(argv)
    try:
        from ssp_pose.rewrite import check_positive, check_rewrite_paths

        check_positive(frames=args.frames, samples=args.samples, epochs=args.epochs, threads=args.threads)
        if not (math.isfinite(args.lr) and args.lr > 0):
            raise ValueError(f"--lr must be positive and finite, got {args.lr}")
        if args.seed < 0:
            raise ValueError(f"--seed must be non-negative, got {args.seed}")
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        check_rewrite_paths(args.checkpoint, args.data, args.out)
        record = refit(Path(args.checkpoint), Path(args.data), Path(args.out), args.frames, args.samples,
                       args.epochs, args.lr, args.seed)
    except ValueError as e:
        return fail(e)
    print(f"wrote {args.out} (r_y head re-fitted on {record['samples'] - record['held_out']} samples)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
