#!/usr/bin/env python
"""Pose accuracy of upright against toppled objects, per class, from NOCS result pickles.

    python scripts/pose_by_tilt.py --results EVAL_DIR/results [--tilt-deg 20] [--min-objects 3]
        [--json OUT.json]

Our scenes drop most objects upright and some in a random orientation (``simdata.scene``,
``p_upright``), so a test split holds toppled bottles, cans, cameras and mugs; the mean AP hides how a
model does on them. An object counts as *toppled* when its ground-truth y axis (NOCS up) is more
than ``--tilt-deg`` from the frame's support normal, estimated as the normalised median of the
ground-truth y axes of the frame's objects (most stand upright); frames with fewer than
``--min-objects`` objects give no estimate and are left out. Each ground truth is paired with the
prediction of the same class nearest in translation (with GT masks: its own), and the figures are
the *fraction* of objects within 10 degrees and 5 cm (and 5 degrees 5 cm), the NOCS protocol's
errors (:func:`ssp_pose.evaluate.rotation_translation_error`: symmetric classes by the y axis
alone, handle-hidden mugs as symmetric; the arccos clipped as SPD does) - a share of objects, not an AP.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from simdata import categories
from simdata.utils.atomic import atomic_write_json
from simdata.utils.outputs import check_output_file
from ssp_pose.evaluate import rotation_translation_error
from ssp_pose.tilt import SUPPORT_MIN_OBJECTS, TOPPLED_DEG, support_tilts
from ssp_pose.results_io import load_results


def _unit_rotation(rt: np.ndarray) -> np.ndarray:
    m = np.asarray(rt, dtype=np.float64)[:3, :3]
    return m / np.cbrt(np.linalg.det(m))


def object_rows(results: list[dict], min_objects: int) -> tuple[list[dict], int]:
    """One row per ground truth of the frames with at least ``min_objects`` objects: class, tilt
    (deg) to the frame's support normal, rotation (deg) and translation (cm) errors."""
    rows, skipped = [], 0
    for r in results:
        n = len(r["gt_class_ids"])
        if n < min_objects:
            skipped += 1
            continue
        tilts = support_tilts(np.stack([_unit_rotation(rt)[:, 1] for rt in r["gt_RTs"]]))
        for i, cid in enumerate(np.asarray(r["gt_class_ids"]).astype(int)):
            same = np.flatnonzero(np.asarray(r["pred_class_ids"]).astype(int) == cid)
            if same.size == 0:
                # missed: counted in its tilt group too (the tilt is the ground truth's)
                rows.append({"class_id": cid, "tilt": float(tilts[i]), "deg": np.inf, "cm": np.inf})
                continue
            gt = r["gt_RTs"][i]
            k = same[np.argmin([np.linalg.norm(r["pred_RTs"][j][:3, 3] - gt[:3, 3]) for j in same])]
            deg, cm = rotation_translation_error(r["pred_RTs"][k], gt, cid, r["gt_handle_visibility"][i],
                                                 clip=True)
            rows.append({"class_id": cid, "tilt": float(tilts[i]), "deg": float(deg), "cm": float(cm)})
    return rows, skipped


def summarise(rows: list[dict], tilt_deg: float) -> dict:
    out = {}
    for c in range(1, categories.NUM_CATEGORIES + 1):
        mine = [r for r in rows if r["class_id"] == c]
        entry = {}
        for group, keep in (("upright", lambda r: r["tilt"] <= tilt_deg),
                            ("toppled", lambda r: r["tilt"] > tilt_deg), ("all", lambda r: True)):
            g = [r for r in mine if keep(r)]
            deg = np.array([r["deg"] for r in g])
            cm = np.array([r["cm"] for r in g])
            entry[group] = {"n": len(g),
                            "10deg5cm": float(np.mean((deg <= 10) & (cm <= 5))) if g else None,
                            "5deg5cm": float(np.mean((deg <= 5) & (cm <= 5))) if g else None}
        out[categories.BY_ID[c].name] = entry
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", required=True, help="folder of results_*.pkl (scripts/eval.py's results/)")
    ap.add_argument("--tilt-deg", type=float, default=TOPPLED_DEG,
                    help=f"toppled above this tilt (default {TOPPLED_DEG:g})")
    ap.add_argument("--min-objects", type=int, default=SUPPORT_MIN_OBJECTS,
                    help=f"frames with fewer objects are left out (default {SUPPORT_MIN_OBJECTS})")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    if not Path(args.results).is_dir():
        print(f"error: --results {args.results}: not a folder", file=sys.stderr)
        return 2
    try:
        if args.json is not None:
            check_output_file(args.json, "--json")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.min_objects < 1 or not 0 < args.tilt_deg < 180:
        print("error: --min-objects must be >= 1 and --tilt-deg in (0, 180)", file=sys.stderr)
        return 2
    try:
        results = load_results(args.results)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows, skipped = object_rows(results, args.min_objects)
    table = summarise(rows, args.tilt_deg)
    print(f"{len(rows)} objects of {len(results) - skipped} frames ({skipped} frames with fewer than "
          f"{args.min_objects} objects left out); toppled = tilt > {args.tilt_deg:g} deg")
    print("| class | upright n | upright 10deg5cm | toppled n | toppled 10deg5cm | all 10deg5cm |")
    print("|---|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    for name, e in table.items():
        print(f"| {name} | {e['upright']['n']} | {fmt(e['upright']['10deg5cm'])} | {e['toppled']['n']} | "
              f"{fmt(e['toppled']['10deg5cm'])} | {fmt(e['all']['10deg5cm'])} |")
    if args.json:
        atomic_write_json(args.json, {"tilt_deg": args.tilt_deg, "min_objects": args.min_objects,
                                      "frames_left_out": skipped, "classes": table})
    return 0


if __name__ == "__main__":
    sys.exit(main())
