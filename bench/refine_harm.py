#!/usr/bin/env python
"""Harm of a pose refinement: each instance's error without and with it, against ground truth.

    python bench/refine_harm.py RAW_OUT REFINED_OUT [--json OUT.json]

RAW_OUT and REFINED_OUT are two ``scripts/eval.py --masks gt`` output folders of the same split
(``--refine none`` and ``--refine icp``): with GT masks the i-th prediction of a frame is the i-th
ground-truth instance, so instances pair up without matching. Per instance: the rotation error
(degrees; the y axis alone for the y-symmetric cases, as the NOCS protocol measures it) and the
translation error (cm), raw and refined. Prints, per class and over all: instances, how many got
worse by more than 5 degrees or 2 cm (the harm limit: fewer than 3 %), how many got better by as
much, the median changes, and the IoU50 of both folders' metrics.json (no class may fall).
Exit status 2 for folders that do not pair up.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from simdata import categories
from simdata.utils.cli import OneLineParser, fail
from ssp_pose.evaluate import rotation_translation_error
from ssp_pose.results_io import load_results

WORSE_DEG, WORSE_CM = 5.0, 2.0


def instance_errors(results: list[dict]) -> list[tuple[int, float, float]]:
    """(class id, rotation error deg, translation error cm) per GT instance, in file order."""
    out = []
    for r in results:
        for i, cid in enumerate(r["gt_class_ids"]):
            hv = bool(r["gt_handle_visibility"][i])
            rot, cm = rotation_translation_error(r["pred_RTs"][i], r["gt_RTs"][i], categories.get(int(cid)).name,
                                                 hv, clip=True)
            out.append((int(cid), rot, cm))
    return out


def harm_table(raw: list[tuple], refined: list[tuple]) -> dict:
    """Per class and ``all``: n, worse, better, median rotation / translation change."""
    rows = {}
    cid = np.array([c for c, _, _ in raw])
    d_rot = np.array([b[1] - a[1] for a, b in zip(raw, refined)])
    d_cm = np.array([b[2] - a[2] for a, b in zip(raw, refined)])
    for name, sel in [(categories.get(int(c)).name, cid == c) for c in sorted(set(cid.tolist()))] + [("all", cid > 0)]:
        worse = (d_rot[sel] > WORSE_DEG) | (d_cm[sel] > WORSE_CM)
        better = (d_rot[sel] < -WORSE_DEG) | (d_cm[sel] < -WORSE_CM)
        rows[name] = {"n": int(sel.sum()), "worse": int(worse.sum()), "better": int(better.sum()),
                      "worse_pct": 100.0 * float(worse.mean()) if sel.any() else 0.0,
                      "median_d_rot_deg": float(np.median(d_rot[sel])), "median_d_trans_cm": float(np.median(d_cm[sel]))}
    return rows


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("raw", help="eval.py output folder without refinement")
    ap.add_argument("refined", help="eval.py output folder with refinement")
    ap.add_argument("--json", default=None, help="also write the table here")
    a = ap.parse_args(argv)
    try:
        runs = [load_results(Path(p) / "results") for p in (a.raw, a.refined)]
        if [len(r["gt_class_ids"]) for r in runs[0]] != [len(r["gt_class_ids"]) for r in runs[1]]:
            raise ValueError(f"{a.raw} and {a.refined}: not the same frames and instances")
        for p, run in zip((a.raw, a.refined), runs):
            if any(len(r["pred_class_ids"]) != len(r["gt_class_ids"]) for r in run):
                raise ValueError(f"{p}: predictions do not pair with ground truth (not a --masks gt run)")
        iou = [json.loads((Path(p) / "metrics.json").read_text()) for p in (a.raw, a.refined)]
    except (ValueError, OSError) as e:
        return fail(e)
    rows = harm_table(*(instance_errors(r) for r in runs))
    print(f"{'class':8s} {'n':>4s} {'worse':>6s} {'worse%':>7s} {'better':>7s} {'d_rot_med':>10s} "
          f"{'d_cm_med':>9s} {'IoU50 raw':>10s} {'IoU50 ref':>10s}")
    for name, r in rows.items():
        cls = [m.get("per_class", {}).get(name, {}).get("IoU50") if name != "all" else m.get("mean", {}).get("IoU50")
               for m in iou]
        fmt = lambda v: f"{v:10.1f}" if isinstance(v, (int, float)) else f"{'-':>10s}"
        print(f"{name:8s} {r['n']:4d} {r['worse']:6d} {r['worse_pct']:7.1f} {r['better']:7d} "
              f"{r['median_d_rot_deg']:10.2f} {r['median_d_trans_cm']:9.2f} {fmt(cls[0])} {fmt(cls[1])}")
        r["IoU50_raw"], r["IoU50_refined"] = cls
    if a.json:
        from simdata.utils.atomic import atomic_write_json
        atomic_write_json(a.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
