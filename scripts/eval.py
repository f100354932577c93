#!/usr/bin/env python
"""Evaluate SSP-Pose on a NOCS-layout test set (NOCS protocol), or score existing result pickles.

    python scripts/eval.py --checkpoint CKPT --data DIR --out OUT [--masks {gt,perturbed,detect,FILE}]
        [--split test] [--source CAMERA|Real] [--iou-mode nocs|per_axis] [--limit N] [--overlays N]
        [--[no-]rotation-search] [--resamples K] [--refine {none,icp}] [--quiet]
    python scripts/eval.py --results DIR_OR_FILES... --out OUT [--iou-mode nocs|per_axis]

Writes
  OUT/results/results_{split}_{scene}_{frame}.pkl  one per image, SPD's results interchange: gt_class_ids,
      gt_bboxes, gt_RTs, gt_scales, gt_handle_visibility (from the label's class_ids, bboxes, poses,
      size, handle_visibility), pred_class_ids, pred_bboxes, pred_RTs, pred_scales, pred_scores;
      numpy arrays, scale folded into the RTs, NOCS-unit scales, non-zero 2D boxes, pickled as
      SPD's files are (protocol 3, loadable by NumPy 1.x), so that the NOCS ``compute_degree_cm_mAP``
      and SPD ``compute_mAP`` run on them unchanged;
  OUT/metrics.json   mean over the classes with ground truth (listed) and per class, in percent:
      IoU25, IoU50, IoU75, 5deg2cm, 5deg5cm, 10deg2cm, 10deg5cm, 10deg10cm; ``label`` says which
      masks were used ("GT masks": pred_scores 1);
  OUT/precision.png  AP against the IoU / rotation / translation thresholds;
  OUT/mrcnn_results/results_{split}_{scene}_{frame}.pkl  with ``--masks detect``: the detector's
      output in the detection format below (the ``--masks DIR`` reader takes the folder);
  OUT/detection.json with ``--masks detect`` or a detection FILE / DIR: class-aware COCO mask AP
      (AP50, AP75, AP over 0.50:0.95, per class; ``ssp_pose.detect_eval``) of the masks against
      the labels' objects, also under ``detection`` in metrics.json;
  OUT/overlays/*.png GT (green) and predicted (red) 3D boxes and axes on the first N colour images.
  OUT/.eval_written.json  the pickles and overlays this run wrote: a later run into OUT removes those
                     it does not write again, and no other file (a symlinked results/ or overlays/
                     is refused).

Masks (``--masks``): ``gt`` the dataset's instance masks (pred_scores 1, "GT masks");
``perturbed`` those masks degraded by ``ssp_pose.data.masks.perturb_mask`` (seeded per frame and
instance; detector-like shapes, scores 1); ``detect`` the detector's masks, classes and scores
(``ssp_pose.detect.Detector``, ``--detector`` or the shipped one) from colour, depth and intrinsics
alone; or a detection FILE / DIR in the format SPD reads in its
``evaluate.py`` (``results/mrcnn_results/{val,real_test}/results_{val,test}_{scene}_{frame}.pkl``:
``masks`` (H, W, K) bool, ``class_ids`` (K,), ``scores`` (K,), ``rois`` (K, 4) [y1, x1, y2, x2]);
the scores and rois become pred_scores and pred_bboxes. A DIR is searched (and its sub-folders,
one level) for ``results_*_{scene}_{frame}.pkl``; a FILE serves a one-frame run.
Bad input - a missing, truncated or corrupt file, a label with a NaN pose or an unknown class id,
images of different sizes, a pickle that would run code (refused: :mod:`simdata.utils.pickles`),
an unwritable OUT - stops the run with a one-line error naming the file or argument (exit status
2) before anything is written: the outputs are written together once every frame has been scored.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from simdata import nocs_io
from simdata.utils.atomic import atomic_write_json
from simdata.utils.cli import OneLineParser, fail
from simdata.utils.outputs import prepare_output_dir, write_files
from ssp_pose.refine import DEFAULT_REFINE, REFINE_MODES

METRIC_KEYS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")
MASK_MODES = ("gt", "perturbed")
DETECT = "detect"


# --------------------------------------------------------------------------------------------
# Frames, ground truth, detections
# --------------------------------------------------------------------------------------------

def frame_entries(data: Path, source: str, split: str, limit: int | None) -> list[str]:
    """List entries ``{split}/{scene}/{frame}`` of ``data/{source}/{split}_list.txt``."""
    entries = nocs_io.read_list(data / source / f"{split}_list.txt")
    if not entries:
        raise ValueError(f"{data / source / f'{split}_list.txt'}: lists no frames")
    return entries[:limit] if limit is not None else entries


def result_name(entry: str) -> str:
    """SPD's result file name of a list entry: ``results_{split}_{scene}_{frame}.pkl``."""
    parts = entry.strip("/").split("/")
    if len(parts) < 3:
        raise ValueError(f"list entry {entry!r}: expected split/scene/frame")
    return "results_{}.pkl".format("_".join(parts[-3:]))


def find_detection_file(masks_arg: Path, entry: str, n_frames: int) -> Path:
    """The detection pickle of one frame under a FILE / DIR ``--masks`` argument."""
    if masks_arg.is_file():
        if n_frames != 1:
            raise ValueError(f"--masks {masks_arg}: a single detection file serves a one-frame run "
                             f"(this run has {n_frames} frames); pass the folder of "
                             "results_*_{scene}_{frame}.pkl files")
        return masks_arg
    if not masks_arg.is_dir():
        raise ValueError(f"--masks {masks_arg}: expected 'gt', 'perturbed', or an existing "
                         "detection file or folder")
    scene, frame = entry.strip("/").split("/")[-2:]
    pattern = f"results_*_{scene}_{frame}.pkl"
    found = sorted(masks_arg.glob(pattern)) or sorted(masks_arg.glob(f"*/{pattern}"))
    if not found:
        raise ValueError(f"{masks_arg}: no detection file {pattern} for frame {entry}")
    if len(found) > 1:
        raise ValueError(f"{masks_arg}: several detection files match frame {entry}: "
                         f"{[str(f) for f in found]}")
    return found[0]


def frame_masks(mode: str, masks_arg: Path | None, entry: str, n_frames: int, mask_img: np.ndarray,
                label: dict, seed: int, frame_index: int):
    """Masks (K, H, W), class ids (K,), scores (K,), rois (K, 4) or None, for one frame."""
    if mode in MASK_MODES:
        ids = [int(i) for i in label["instance_ids"]]
        masks = np.stack([mask_img == i for i in ids]) if ids else np.zeros((0,) + mask_img.shape, bool)
        if mode == "perturbed":
            from ssp_pose.data.masks import perturb_mask
            masks = np.stack([perturb_mask(m, np.random.default_rng([seed, frame_index, i]))
                              for m, i in zip(masks, ids)]) if ids else masks
        n = len(ids)
        return masks, np.asarray(label["class_ids"], np.int64).reshape(n), np.ones(n), None
    from ssp_pose.results_io import read_detections
    path = find_detection_file(masks_arg, entry, n_frames)
    det = read_detections(path, mask_img.shape)
    return det["masks"], det["class_ids"], det["scores"], det["rois"]


def read_color(path: Path) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image (corrupt or not a PNG)")
    return np.ascontiguousarray(img[:, :, ::-1])


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

def check_result(result: dict, where: str) -> None:
    """Validate a result dict with the evaluator's own reader (shapes, finite, non-zero boxes)."""
    from ssp_pose.results_io import normalise_result
    normalise_result(result, where)


def metrics_document(metrics, label: str, extra: dict) -> dict:
    """metrics.json content: summary in percent at the top, the full curves under ``detail``."""
    from ssp_pose.evaluate import metrics_to_dict
    s = metrics.summary()
    doc = {"label": label, **extra,
           "classes": s["classes"], "absent": s["absent"], "mean_over": s["mean_over"],
           "mean": {k: s[k] for k in METRIC_KEYS},
           "per_class": {c: ("absent" if v is None else v) for c, v in s["per_class"].items()},
           "n_images": s["n_images"], "n_gt": s["n_gt"], "n_pred": s["n_pred"],
           "iou_mode": s["iou_mode"], "n_nan_errors": s["n_nan_errors"],
           "detail": metrics_to_dict(metrics)}
    return doc


def format_table(metrics, label: str) -> str:
    s = metrics.summary()
    head = f"{'class':<8}" + "".join(f"{k:>10}" for k in METRIC_KEYS)
    lines = [f"NOCS-protocol mAP (%), {label}, {s['iou_mode']} IoU, {s['n_images']} images", head]
    for c, v in s["per_class"].items():
        if v is None:
            lines.append(f"{c:<8}" + f"{'absent':>10}")
        else:
            lines.append(f"{c:<8}" + "".join(f"{v[k]:>10.1f}" for k in METRIC_KEYS))
    mean = "".join(f"{s[k]:>10.1f}" if s[k] is not None else f"{'-':>10}" for k in METRIC_KEYS)
    lines.append(f"{'mean':<8}{mean}   (over: {', '.join(s['classes']) or 'none'})")
    return "\n".join(lines)


def encode_png(rgb: np.ndarray, name: str) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError(f"{name}: could not encode the image")
    return buf.tobytes()


def finish(results: list[dict], out: Path, iou_mode: str, label: str, extra: dict,
           files: dict[str, bytes] | None = None, detection: dict | None = None) -> dict:
    """Score ``results``, then write ``files`` (path under OUT -> bytes: the result pickles and
    overlays), metrics.json and precision.png, and print the table. Nothing is written before
    every frame has been read and scored, so a run stopped by bad input leaves no partial output."""
    from ssp_pose.evaluate import evaluate
    from ssp_pose.plots import plot_precision_curves
    metrics = evaluate(results, iou_mode=iou_mode)
    doc = metrics_document(metrics, label, extra)
    files = dict(files or {})
    if detection is not None:
        doc["detection"] = detection
        files["detection.json"] = (json.dumps(detection, indent=1, allow_nan=False) + "\n").encode()
    files["metrics.json"] = (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode()
    check_own_folders(out)
    earlier = written_by_earlier_runs(out)
    write_files(out, files, "--out")
    if any(rel.startswith("results/") for rel in files):  # --checkpoint: this run's pickles and overlays
        mine = sorted(rel for rel in files if _OWN_FILE.fullmatch(rel))
        atomic_write_json(out / WRITTEN, {"written_by": "scripts/eval.py", "files": mine})
        _remove_stale(out, earlier, files)
    plot_precision_curves(metrics, out / "precision.png", title=label)
    print(format_table(metrics, label))
    if detection is not None:
        from ssp_pose.detect_eval import format_ap
        print(format_ap(detection, label))
    return doc


#: The record of the result pickles and overlays a --checkpoint run wrote into OUT: the next run
#: removes those it does not write again, and nothing else (a user's own files stay).
WRITTEN = ".eval_written.json"
_OWN_FILE = re.compile(r"((results|mrcnn_results)/results_[^/]+\.pkl|overlays/[^/]+\.png)")


def check_own_folders(out: Path) -> None:
    """Refuse an ``OUT/results``, ``OUT/mrcnn_results`` or ``OUT/overlays`` that is a symbolic link (or not a folder): this
    command writes and removes files there, and never through a link into someone else's folder."""
    for sub in ("results", "overlays", "mrcnn_results"):
        path = out / sub
        if path.is_symlink():
            raise ValueError(f"--out {out}: {path} is a symbolic link; eval.py writes and removes its own files "
                             "there and follows no link: remove the link or choose another --out")
        if path.exists() and not path.is_dir():
            raise ValueError(f"--out {out}: {path} exists and is not a folder")


def written_by_earlier_runs(out: Path) -> list[str]:
    """The files (relative to OUT) the last --checkpoint run into OUT recorded in :data:`WRITTEN`;
    only names of its own patterns (``results/results_*.pkl``, ``mrcnn_results/results_*.pkl``,
    ``overlays/*.png``) count, and an
    unreadable record counts as none (nothing is removed on its word)."""
    try:
        doc = json.loads((out / WRITTEN).read_text())
    except (OSError, ValueError):
        return []
    files = doc.get("files") if isinstance(doc, dict) else None
    return [f for f in files if isinstance(f, str) and _OWN_FILE.fullmatch(f)] if isinstance(files, list) else []


def _remove_stale(out: Path, earlier: list[str], files: dict[str, bytes]) -> list[str]:
    """Remove what an earlier run recorded writing (``earlier``) and this run did not write again
    (another --limit, --split or --overlays), so that ``OUT/results`` scores as ``metrics.json``
    says; any other file, and anything that is a link, is left alone. Returns what was removed."""
    gone = []
    for rel in earlier:
        f = out / rel
        if rel not in files and f.is_file() and not f.is_symlink() and not f.parent.is_symlink():
            f.unlink()
            gone.append(rel)
    return gone


# --------------------------------------------------------------------------------------------
# The two modes
# --------------------------------------------------------------------------------------------

def run_checkpoint(args) -> dict:
    from ssp_pose.data.dataset import load_intrinsics
    from ssp_pose.evaluate import ground_truth_from_label
    from ssp_pose.infer import Predictor, predictions_to_nocs
    from ssp_pose.plots import draw_pose_overlay

    data, out = Path(args.data), Path(args.out)
    mode = args.masks if args.masks in MASK_MODES + (DETECT,) else "detections"
    masks_arg = None if mode != "detections" else Path(args.masks)
    detector = None
    if mode == DETECT:
        from ssp_pose.detect import Detector
        from ssp_pose.results_io import detections_to_file
        detector = Detector.from_checkpoint(args.detector, num_threads=args.threads)
    predictor = Predictor.from_checkpoint(args.checkpoint, device=args.device, seed=args.seed,
                                          trusted=args.trusted_checkpoint, num_threads=args.threads,
                                          rotation_search=args.rotation_search, resamples=args.resamples,
                                          refine=args.refine)
    print(f"config {predictor.config.name}: direct={predictor.direct} "
          f"n_points={predictor.n_points}; masks: {args.masks}; refine: {args.refine}"
          f"{'; rotation search' if predictor.rotation_search else ''}"
          f"{f'; {args.resamples} point draws averaged' if args.resamples > 1 else ''}", flush=True)
    K = load_intrinsics(data, args.source, None)
    encoded = not nocs_io.written_by_simdata(data)  # CAMERA25's 3-channel depth; ours is 16-bit
    entries = frame_entries(data, args.source, args.split, args.limit)
    results, files, n_inst, n_invalid, t_predict, t_detect, ap_frames = [], {}, 0, 0, 0.0, 0.0, []
    from tqdm import tqdm  # off with --quiet or when the output is not a terminal

    for f, entry in enumerate(tqdm(entries, unit="image", desc="images", disable=True if args.quiet else None,
                                   dynamic_ncols=True)):
        prefix = data / args.source / entry
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        result = ground_truth_from_label(label, f"{prefix}_label.pkl")  # a bad label is the label's fault
        depth = nocs_io.read_depth(f"{prefix}_depth.png", encoded)
        mask_img = nocs_io.read_mask(f"{prefix}_mask.png")
        rgb = read_color(Path(f"{prefix}_color.png"))
        if depth.shape != mask_img.shape or rgb.shape[:2] != depth.shape:
            raise ValueError(f"{prefix}: colour {rgb.shape[:2]}, depth {depth.shape} and mask "
                             f"{mask_img.shape} differ in size")
        if detector is not None:
            start = time.perf_counter()
            det = detector.detect(rgb, depth, K)
            t_detect += time.perf_counter() - start
            files[f"mrcnn_results/{result_name(entry)}"] = nocs_io.dumps_pickle(detections_to_file(det))
            masks, ids, scores, rois = det["masks"], det["class_ids"], det["scores"], det["rois"]
        else:
            masks, ids, scores, rois = frame_masks(mode, masks_arg, entry, len(entries), mask_img,
                                                   label, args.seed, f)
        if mode in (DETECT, "detections"):
            gt_ids = [int(i) for i in label["instance_ids"]]
            ap_frames.append({"gt_masks": np.stack([mask_img == i for i in gt_ids]) if gt_ids else
                              np.zeros((0,) + mask_img.shape, bool),
                              "gt_class_ids": np.asarray(label["class_ids"], np.int64).reshape(-1),
                              "masks": masks, "class_ids": ids, "scores": scores})
        start = time.perf_counter()
        preds = predictor.predict(rgb, depth, masks, ids, K, scores=scores)
        t_predict += time.perf_counter() - start
        result.update(predictions_to_nocs(preds))
        if rois is not None:  # SPD: the detector's boxes
            keep = ~np.all(rois == 0, axis=1)
            result["pred_bboxes"][keep] = rois[keep]
        name = f"results/{result_name(entry)}"
        check_result(result, str(out / name))
        files[name] = nocs_io.dumps_pickle(result)
        results.append(result)
        n_inst += len(preds)
        n_invalid += sum(not p["valid"] for p in preds)
        if f < args.overlays:
            img = draw_pose_overlay(rgb, K, result["gt_RTs"], result["gt_scales"],
                                    result["pred_RTs"], result["pred_scales"])
            overlay = "overlays/" + result_name(entry)[len("results_"):-4] + ".png"
            files[overlay] = encode_png(img, str(out / overlay))
    label_text = {"gt": "GT masks", "perturbed": "perturbed GT masks (simdata.noise)",
                  DETECT: f"detected masks ({args.detector or 'shipped detector'})"}.get(
        mode, f"detections from {args.masks}")
    extra = {"masks": args.masks, "checkpoint": str(args.checkpoint), "config": predictor.config.name,
             "data": str(data), "source": args.source, "split": args.split,
             "rotation_search": predictor.rotation_search, "resamples": args.resamples, "refine": args.refine,
             "instances": n_inst, "instances_too_few_points": n_invalid,
             "predict_s_per_image": t_predict / len(entries)}
    detection = None
    if ap_frames:
        from ssp_pose.detect_eval import mask_ap
        detection = mask_ap(ap_frames)
        if detector is not None:
            extra["detector"] = str(args.detector or "shipped")
            extra["detect_s_per_image"] = t_detect / len(entries)
    print(f"{len(entries)} images, {n_inst} instances ({n_invalid} with < {predictor.min_points} "
          f"depth points), {1000 * t_predict / len(entries):.1f} ms/image in Predictor.predict")
    return finish(results, out, args.iou_mode, label_text, extra, files, detection)


def run_results(args) -> dict:
    from ssp_pose.results_io import load_results
    results = load_results([Path(p) for p in args.results])
    all_ones = all(np.all(r["pred_scores"] == 1) for r in results)
    label = "GT masks" if all_ones else "detections"
    return finish(results, Path(args.out), args.iou_mode, label,
                  {"results": [str(p) for p in args.results]})


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint {'config', 'model'} (RUN_DIR/final.pt)")
    src.add_argument("--results", nargs="+", help="result pickles or folders of results_*.pkl to score")
    ap.add_argument("--data", help="dataset root (NOCS / SPD layout); needed with --checkpoint")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--masks", default="gt", help=f"gt, perturbed, {DETECT}, or a detection FILE / DIR")
    ap.add_argument("--detector", default=None, help=f"--masks {DETECT}: detector checkpoint (default: the shipped one)")
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--source", default="CAMERA", choices=["CAMERA", "Real"])
    ap.add_argument("--iou-mode", default="nocs", choices=["nocs", "per_axis"],
                    help="nocs: the published IoU (NOCS issue #47); per_axis: axis-aligned boxes")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of the list only")
    ap.add_argument("--overlays", type=int, default=4, help="qualitative overlays of the first N frames")
    ap.add_argument("--seed", type=int, default=0, help="point sampling and mask perturbation seed")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (1 per free core; on a busy machine 1 is often fastest)")
    ap.add_argument("--rotation-search", action=argparse.BooleanOptionalAction, default=None,
                    help="search the rotation of unsure estimates (ssp_pose.search; ours, not the paper's); "
                         "default: the Predictor's (on with the pose head); --no-rotation-search: off")
    ap.add_argument("--resamples", type=int, default=1, metavar="K",
                    help="draw each instance's points K times and average the answers (ssp_pose.ensemble; "
                         "ours, not the paper's; default 1)")
    ap.add_argument("--refine", default=None, choices=REFINE_MODES,
                    help="refine each pose on its depth points (ssp_pose.refine; ours, not the paper's); "
                         f"default: the Predictor's ({DEFAULT_REFINE})")
    ap.add_argument("--trusted-checkpoint", action="store_true",
                    help="allow full unpickling of a checkpoint that is not weights-only")
    ap.add_argument("--quiet", action="store_true", help="no progress bar (there is none either when the output is not a terminal)")
    args = ap.parse_args(argv)
    try:
        if args.limit is not None and args.limit < 1:
            raise ValueError(f"--limit must be at least 1, got {args.limit}")
        if args.overlays < 0:
            raise ValueError(f"--overlays must be >= 0, got {args.overlays}")
        if args.threads is not None and args.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {args.threads}")
        if args.rotation_search is not None and not args.checkpoint:
            raise ValueError("--rotation-search applies to --checkpoint only (--results are scored as they are)")
        if args.resamples < 1:
            raise ValueError(f"--resamples must be at least 1, got {args.resamples}")
        if args.refine is not None and not args.checkpoint:
            raise ValueError("--refine applies to --checkpoint only (--results are scored as they are)")
        args.refine = DEFAULT_REFINE if args.refine is None else args.refine
        if args.resamples > 1 and not args.checkpoint:
            raise ValueError("--resamples applies to --checkpoint only (--results are scored as they are)")
        if args.detector and args.masks != DETECT:
            raise ValueError(f"--detector applies to --masks {DETECT} only")
        prepare_output_dir(args.out, "--out")
        check_own_folders(Path(args.out))
        if args.checkpoint:
            if not args.data:
                raise ValueError("--data is required with --checkpoint")
            run_checkpoint(args)
        else:
            run_results(args)
    except ValueError as e:
        return fail(e)
    print(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
