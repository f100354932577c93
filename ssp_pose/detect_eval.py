"""Class-aware COCO-style mask AP of instance detections (pycocotools' ``COCOeval``, ``segm``).

``mask_ap(frames)`` takes one dict per image: ``gt_masks`` (G, H, W) bool and ``gt_class_ids`` (G,)
of the objects of the six categories, ``masks`` (N, H, W) bool, ``class_ids`` (N,) and ``scores``
(N,) of the detections. AP is COCO's: 101-point interpolated precision, greedy matching by score
within each class and image, averaged over the classes that have ground truth; AP50 and AP75 at
mask IoU 0.5 and 0.75, AP the mean over 0.50:0.05:0.95. Figures are percentages.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np

from simdata import categories


def _rle(mask: np.ndarray) -> dict:
    from pycocotools import mask as mask_util
    r = mask_util.encode(np.asfortranarray(mask.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return r


def mask_ap(frames: list[dict]) -> dict:
    """{"AP", "AP50", "AP75": mean over classes with ground truth, "per_class": {name: {"AP50",
    "AP75", "n_gt"} or "absent"}, "n_images", "n_gt", "n_det"}; percentages (None without ground
    truth)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, dets = [], [], []
    for i, fr in enumerate(frames):
        gm = np.asarray(fr["gt_masks"], bool)
        dm = np.asarray(fr["masks"], bool)
        H, W = gm.shape[1:] if gm.ndim == 3 and len(gm) else dm.shape[1:] if dm.ndim == 3 and len(dm) else (1, 1)
        images.append({"id": i, "height": int(H), "width": int(W)})
        for m, c in zip(gm, np.asarray(fr["gt_class_ids"]).reshape(-1)):
            if not m.any():
                continue
            ys, xs = np.nonzero(m)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": int(c), "segmentation": _rle(m),
                         "area": float(m.sum()), "iscrowd": 0,
                         "bbox": [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1), float(np.ptp(ys) + 1)]})
        for m, c, s in zip(dm, np.asarray(fr["class_ids"]).reshape(-1), np.asarray(fr["scores"]).reshape(-1)):
            dets.append({"image_id": i, "category_id": int(c), "segmentation": _rle(m), "score": float(s)})
    cats = [{"id": c.class_id, "name": c.name} for c in categories.CATEGORIES]
    n_gt_class = {c.class_id: sum(a["category_id"] == c.class_id for a in anns) for c in categories.CATEGORIES}
    out = {"n_images": len(frames), "n_gt": len(anns), "n_det": len(dets)}
    if not anns:
        return {**out, "AP": None, "AP50": None, "AP75": None,
                "per_class": {c.name: "absent" for c in categories.CATEGORIES}}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": cats}
        gt.createIndex()
        dt = gt.loadRes(dets) if dets else COCO()
        if not dets:
            dt.dataset = {"images": images, "annotations": [], "categories": cats}
            dt.createIndex()
        ev = COCOeval(gt, dt, iouType="segm")
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"]  # (T, R, K, A, M): IoU thresholds, recall, class, area, max dets
    thr = ev.params.iouThrs
    k_of = {c: k for k, c in enumerate(ev.params.catIds)}

    def ap(t_index, k):
        p = prec[t_index, :, k, 0, -1]
        return float(np.mean(p)) * 100 if np.all(p > -1) else None

    per = {}
    for c in categories.CATEGORIES:
        if n_gt_class[c.class_id] == 0:
            per[c.name] = "absent"
            continue
        k = k_of[c.class_id]
        per[c.name] = {"AP50": ap(int(np.argmin(np.abs(thr - 0.5))), k),
                       "AP75": ap(int(np.argmin(np.abs(thr - 0.75))), k),
                       "AP": float(np.mean([ap(t, k) for t in range(len(thr))])), "n_gt": n_gt_class[c.class_id]}
    present = [v for v in per.values() if v != "absent"]
    return {**out, **{key: float(np.mean([v[key] for v in present])) for key in ("AP", "AP50", "AP75")},
            "per_class": per}


def format_ap(doc: dict, label: str) -> str:
    """A table of :func:`mask_ap`'s figures."""
    lines = [f"mask AP (%), {label}, {doc['n_images']} images, {doc['n_gt']} objects, {doc['n_det']} detections",
             f"{'class':<8}{'AP50':>8}{'AP75':>8}{'AP':>8}{'n_gt':>6}"]
    for name, v in doc["per_class"].items():
        lines.append(f"{name:<8}{'absent':>8}" if v == "absent" else
                     f"{name:<8}{v['AP50']:>8.1f}{v['AP75']:>8.1f}{v['AP']:>8.1f}{v['n_gt']:>6}")
    if doc["AP50"] is not None:
        lines.append(f"{'mean':<8}{doc['AP50']:>8.1f}{doc['AP75']:>8.1f}{doc['AP']:>8.1f}")
    return "\n".join(lines)
