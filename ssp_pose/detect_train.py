"""Training data and loop of the region classifier (:mod:`ssp_pose.detect`).

A split's frames become region samples (:func:`frame_samples`): the detector's candidates
(:func:`ssp_pose.detect.candidate_masks`) of the frame with their crop, features, class (the class
of the object they cover with mask IoU >= 0.5, else 0: distractors, fragments, merged objects)
and IoU target (their best IoU with any object).
The samples of a split are cached in one ``.npz`` (:func:`load_or_build_cache`), with each
region's mask and the frame's ground-truth masks as COCO RLEs so that the mask AP of a
checkpoint on the split needs no segmentation again (:func:`cache_ap`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdata import nocs_io
from simdata.utils.atomic import atomic_save
from ssp_pose.detect import (CROP, CROP_CHANNELS, NUM_FEATURES, build_classifier, detections_from_probs,
                             region_inputs, segment_regions)

#: A region is its object's when their mask IoU reaches this (COCO's loosest AP threshold).
MATCH_IOU = 0.5


def _iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) mask IoUs of two stacks of (H, W) bool masks."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    fa, fb = a.reshape(len(a), -1).astype(np.float32), b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None] - inter
    return inter / np.maximum(union, 1)


def frame_samples(root: Path, source: str, entry: str, K: np.ndarray) -> dict:
    """Region samples of one frame: ``crops`` (N, C, CROP, CROP) float16, ``feats`` (N, F),
    ``cls`` (N,) int64, ``iou`` (N,), ``rle`` (N region masks), ``gt_rle`` / ``gt_cls`` (the
    label's objects of the six categories)."""
    from ssp_pose.detect_eval import _rle

    prefix = root / source / entry
    rgb = _read_rgb(Path(f"{prefix}_color.png"))
    depth_m = nocs_io.read_depth(f"{prefix}_depth.png").astype(np.float64) / 1000.0
    inst = nocs_io.read_mask(f"{prefix}_mask.png")
    label = nocs_io.read_label(f"{prefix}_label.pkl")
    meta = {m.instance_id: m.class_id for m in nocs_io.read_meta(f"{prefix}_meta.txt")}
    regions = segment_regions(depth_m, K)
    crops, feats, masks, parts = region_inputs(rgb, depth_m, regions)
    ids = [i for i in np.unique(inst) if i != 0 and i != 255]
    objs = np.stack([inst == i for i in ids]) if ids else np.zeros((0,) + inst.shape, bool)
    obj_cls = np.array([meta.get(int(i), 0) for i in ids], np.int64)
    iou = _iou_matrix(masks, objs)
    best = iou.argmax(1) if len(ids) else np.zeros(len(masks), np.int64)
    best_iou = iou.max(1) if len(ids) else np.zeros(len(masks))
    cls = np.where(best_iou >= MATCH_IOU, obj_cls[best] if len(ids) else 0, 0)
    gt_ids = [int(i) for i in label["instance_ids"]]
    return {"crops": crops.astype(np.float16), "feats": feats, "cls": cls.astype(np.int64),
            "iou": best_iou.astype(np.float32), "rle": [_rle(m) for m in masks], "parts": parts,
            "gt_rle": [_rle(inst == i) for i in gt_ids], "gt_cls": [int(c) for c in label["class_ids"]]}


def _read_rgb(path: Path) -> np.ndarray:
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable colour image")
    return np.ascontiguousarray(img[:, :, ::-1])


def _regions_code_hash() -> str:
    """A hash of the code that makes the region samples: a cache built by other code is rebuilt."""
    import hashlib
    import inspect

    from ssp_pose.detect import candidates_code
    return hashlib.sha256((candidates_code() + inspect.getsource(frame_samples)).encode()).hexdigest()[:16]


def _frame_job(args):
    return frame_samples(*args)


def load_or_build_cache(root: Path, source: str, split: str, cache: Path, workers: int = 1,
                        limit: int | None = None) -> dict:
    """The region samples of a split, from ``cache`` when it was built from the same frames, else
    built (``workers`` processes) and written atomically."""
    from ssp_pose.data.dataset import load_intrinsics

    entries = nocs_io.read_list(root / source / f"{split}_list.txt")[:limit]
    if not entries:
        raise ValueError(f"{root / source / f'{split}_list.txt'}: lists no frames")
    key = json.dumps({"root": str(root.resolve()), "source": source, "entries": entries,
                      "regions": _regions_code_hash()})
    if cache.is_file():
        z = np.load(cache, allow_pickle=False)
        if str(z["key"]) == key:
            return {k: z[k] for k in z.files}
    K = load_intrinsics(root, source, None)
    jobs = [(root, source, e, K) for e in entries]
    t0 = time.time()
    if workers > 1:
        from multiprocessing import get_context
        with get_context("spawn").Pool(workers) as pool:
            frames = pool.map(_frame_job, jobs, chunksize=8)
    else:
        frames = [_frame_job(j) for j in jobs]
    n = [len(f["cls"]) for f in frames]
    data = {
        "key": np.array(key),
        "crops": np.concatenate([f["crops"] for f in frames]) if sum(n) else
        np.zeros((0, CROP_CHANNELS, CROP, CROP), np.float16),
        "feats": np.concatenate([f["feats"] for f in frames]).reshape(-1, NUM_FEATURES),
        "cls": np.concatenate([f["cls"] for f in frames]),
        "iou": np.concatenate([f["iou"] for f in frames]),
        "frame": np.repeat(np.arange(len(frames)), n),
        "rle": np.array(json.dumps([f["rle"] for f in frames])),
        "parts": np.array(json.dumps([f["parts"] for f in frames])),
        "gt": np.array(json.dumps([[f["gt_rle"], f["gt_cls"]] for f in frames])),
    }
    atomic_save(cache, lambda f: np.savez(f, **data))
    print(f"{split}: {len(frames)} frames, {sum(n)} regions cached in {time.time() - t0:.0f} s", flush=True)
    return data


def cache_ap(data: dict, probs: np.ndarray, iou: np.ndarray, min_score: float) -> dict:
    """Mask AP (:func:`ssp_pose.detect_eval.mask_ap`) of class probabilities (N, 7) and predicted
    IoUs (N,) of a cache's regions."""
    from pycocotools import mask as mask_util
    from ssp_pose.detect_eval import mask_ap

    rles, gts, parts = (json.loads(str(data[k])) for k in ("rle", "gt", "parts"))
    frames = []
    for f, (frame_rles, (gt_rles, gt_cls), frame_parts) in enumerate(zip(rles, gts, parts)):
        sel = np.flatnonzero(data["frame"] == f)
        dec = lambda r: mask_util.decode({"size": r["size"], "counts": r["counts"].encode()}).astype(bool)
        masks = np.stack([dec(r) for r in frame_rles]) if frame_rles else np.zeros((0, 1, 1), bool)
        det = detections_from_probs(masks, probs[sel], iou[sel], min_score, [tuple(p) for p in frame_parts])
        gm = np.stack([dec(r) for r in gt_rles]) if gt_rles else np.zeros((0,) + masks.shape[1:], bool)
        frames.append({"gt_masks": gm, "gt_class_ids": gt_cls, **det})
    return mask_ap(frames)


@dataclass
class DetectorTrainConfig:
    """The classifier's training recipe."""

    width: int = 16
    epochs: int = 30
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    iou_weight: float = 1.0
    seed: int = 0
    threads: int = 1


def _augment(crops, feats, g):
    """Random horizontal flips, per-channel colour gains and small feature noise, in place."""
    import torch
    flip = torch.rand(len(crops), generator=g) < 0.5
    crops[flip] = crops[flip].flip(-1)
    crops[:, :3] *= 0.75 + 0.5 * torch.rand(len(crops), 3, 1, 1, generator=g)
    crops[:, :3].clamp_(0, 1)
    feats *= 1 + 0.05 * torch.randn(feats.shape, generator=g)
    return crops, feats


def predict_cache(model, data: dict, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Class probabilities and IoUs of every region of a cache."""
    import torch
    model.eval()
    probs, ious = [], []
    with torch.inference_mode():
        for i in range(0, len(data["cls"]), batch):
            lo, io = model(torch.from_numpy(data["crops"][i:i + batch].astype(np.float32)),
                           torch.from_numpy(data["feats"][i:i + batch].astype(np.float32)))
            probs.append(torch.softmax(lo, 1).double().numpy())
            ious.append(torch.sigmoid(io).double().numpy())
    return (np.concatenate(probs) if probs else np.zeros((0, 7))), (np.concatenate(ious) if ious else np.zeros(0))


def train_classifier(train: dict, cfg: DetectorTrainConfig, out: Path, val: dict | None = None,
                     log=print) -> dict:
    """Train (resuming from ``out/last.pt``), write ``out/last.pt`` every epoch and
    ``out/detector.pt`` ({"width", "model"} fp16) at the end; returns the run summary."""
    import torch
    import torch.nn.functional as F
    from ssp_pose.checkpoint import atomic_torch_save, half_weights

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = build_classifier(cfg.width)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(train["cls"])
    steps_per_epoch = (n + cfg.batch_size - 1) // cfg.batch_size
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.epochs * steps_per_epoch)
    start, history, elapsed = 0, [], 0.0
    last = out / "last.pt"
    if last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=True)
        if ck["config"] != asdict(cfg):
            raise ValueError(f"{last}: written with another recipe {ck['config']}; use a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start, history, elapsed = ck["epoch"], ck["history"], ck["elapsed_s"]
        log(f"resumed at epoch {start}")
    crops_all = torch.from_numpy(train["crops"])
    feats_all = torch.from_numpy(train["feats"].astype(np.float32))
    cls_all = torch.from_numpy(train["cls"])
    iou_all = torch.from_numpy(train["iou"].astype(np.float32))
    for epoch in range(start, cfg.epochs):
        t0 = time.time()
        g = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        model.train()
        perm = torch.randperm(n, generator=g)
        tot = [0.0, 0.0, 0]
        for i in range(0, n, cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            crops, feats = _augment(crops_all[idx].float(), feats_all[idx].clone(), g)
            logits, iou = model(crops, feats)
            l_cls = F.cross_entropy(logits, cls_all[idx])
            l_iou = F.binary_cross_entropy_with_logits(iou, iou_all[idx])
            loss = l_cls + cfg.iou_weight * l_iou
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot[0] += l_cls.item() * len(idx)
            tot[1] += l_iou.item() * len(idx)
            tot[2] += len(idx)
        elapsed += time.time() - t0
        row = {"epoch": epoch + 1, "loss_cls": tot[0] / tot[2], "loss_iou": tot[1] / tot[2],
               "elapsed_s": elapsed}
        if val is not None:
            probs, _ = predict_cache(model, val)
            row["val_region_acc"] = float(np.mean(probs.argmax(1) == val["cls"]))
        history.append(row)
        log(json.dumps(row))
        atomic_torch_save({"config": asdict(cfg), "model": model.state_dict(), "optimizer": opt.state_dict(),
                           "scheduler": sched.state_dict(), "epoch": epoch + 1, "history": history,
                           "elapsed_s": elapsed}, last)
    atomic_torch_save({"width": cfg.width, "model": half_weights(model.state_dict())}, out / "detector.pt")
    return {"config": asdict(cfg), "history": history, "train_regions": n, "train_s": elapsed,
            "params": sum(p.numel() for p in model.parameters())}
