#!/usr/bin/env python
"""Category-level 9-DoF pose and size of the objects in your own RGB-D frame (SSP-Pose).

    python scripts/predict.py --rgb color.png --depth depth.png --intrinsics 577.5,577.5,319.5,239.5 \\
        --masks mask.png --classes can,camera --out out/predict

Inputs
  --rgb FILE          8-bit colour image (PNG / JPEG; grey or RGBA are converted).
  --depth FILE        uint16 PNG in millimetres (0 = no depth; CAMERA's 3-channel encoding is read
                      too) or a float .npy in metres (0 or NaN = no depth), the colour's size and
                      registered to it.
  --intrinsics K      fx,fy,cx,cy (pixels), or a JSON file holding {"fx", "fy", "cx", "cy"}, a 3x3
                      matrix or [fx, fy, cx, cy], or one of those under "intrinsics" / "K" (our
                      meta.json).
  --masks M           ``detect`` (the default): the detector (ssp_pose.detect) finds every object
                      of the six categories, its mask, class and score; or an instance-id PNG (each
                      value one object; 0 and 255 are background), or a folder of one PNG per
                      object (non-zero = object; files in natural name order are instances 1, 2,
                      ...), or ``segment`` with --points: the tabletop segmenter (ssp_pose.detect)
                      picks the segment under each pixel x,y.
  --classes C [C..]   with mask files or ``segment``: one class per instance, in increasing
                      instance-id order: names (bottle, bowl, camera, can, laptop, mug) or ids
                      1..6, comma- or space-separated; with ``detect``: the classes to keep
                      (default all six).
  --detector FILE     with ``detect``: default the shipped detector (ssp_pose/checkpoints/detector.pt).
  --checkpoint FILE   default: the shipped model (ssp_pose/checkpoints/ssp_pose_d_cpu.pt), read with
                      torch.load(weights_only=True).
  --[no-]rotation-search  search the rotation of unsure estimates again (ssp_pose.search; ours, not
                      the paper's): toppled bottles, cans, mugs. Default: on (the Predictor's default
                      with the pose head); --no-rotation-search turns it off.
  --resamples K       draw each instance's points K times and average the K answers
                      (ssp_pose.ensemble; ours, not the paper's): K times the network's work, steadier
                      rotations (docs/RESULTS.md). Default 1.
  --refine {none,icp} refine each pose on the instance's depth points (ssp_pose.refine: the
                      category prior fitted by robust ICP, the table plane by RANSAC from the
                      depth image; ours, not the paper's). Default: the Predictor's.

Writes (each file atomically; on an error none is left half-written)
  OUT/poses.json      {"frame": the camera frame, "instances": [...]}: per instance, in instance-id
                      order, ``instance_id``, ``class``, ``class_id``, ``R`` (3x3, object -> camera),
                      ``t_m`` (box centre, m), ``size_m`` (box extents x, y, z in the object's NOCS
                      frame: y up), ``score``, ``T_cam_obj`` (4x4 [[R, t], [0, 1]]: a point p_obj in
                      metres in the object frame is T_cam_obj @ p_obj in the camera frame), ``valid``,
                      ``n_points``, ``mask``; an instance with fewer than 32 mask pixels with depth
                      is kept with ``valid`` false, ``score`` 0 and null pose (a warning says so).
                      Mugs: SPD's body-centred pose (t on the body axis, the handle toward +x).
                      With ``--refine icp`` each valid instance also has ``refine``: ``plane``
                      (false: no table plane under it, refined without the support term),
                      ``accepted``, ``hypothesis``, the costs and evidence shares, and ``initial``
                      (the network's R, t, size before the refinement).
                      With ``detect`` the instances are the detections in decreasing score
                      (instance_id 1, 2, ...), ``score`` the detector's, ``mask`` "detected".
  OUT/overlay.png     the predicted 3D boxes and object axes (x red, y green, z blue) on the colour,
                      over the masks used (tinted, one colour each).
  OUT/poses.pkl       the NOCS results interchange (pred_class_ids, pred_bboxes, pred_RTs,
                      pred_scales, pred_scores; empty gt_*), as scripts/eval.py writes it.

Bad input (missing or corrupt files, wrong sizes, dtypes or counts, NaN / infinite depth,
unknown classes, malformed intrinsics, an unwritable OUT) stops with a one-line error naming the
file or argument, exit status 2.

A tabletop scene with nothing but RGB-D (the detector names and masks the objects):

    python scripts/predict.py --rgb color.png --depth depth.png --intrinsics K.json --out out/predict

or one pixel x,y on each object, metric depth in a .npy:

    python scripts/predict.py --rgb color.png --depth depth.npy --intrinsics K.json \\
        --masks segment --points 320,260 410,250 --classes can,mug --out out/predict

Example on the frame shipped with the tests:

    python scripts/predict.py --rgb tests/data/rgbd_frame/color.png \\
        --depth tests/data/rgbd_frame/depth.png --intrinsics tests/data/rgbd_frame/intrinsics.json \\
        --masks tests/data/rgbd_frame/mask.png --classes can,bowl,camera --out out/predict
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

from simdata import categories, nocs_io
from simdata.camera import check_intrinsics
from simdata.utils.cli import OneLineParser, fail
from simdata.utils.outputs import prepare_output_dir, write_files
from ssp_pose.refine import DEFAULT_REFINE, REFINE_MODES

#: The camera frame every pose of poses.json is in.
CAMERA_FRAME = ("camera_opencv: x right, y down, z forward (OpenCV), metres; R and T_cam_obj map "
                "object coordinates (NOCS canonical frame, y up, metres) to camera coordinates")
#: Mask values that mean "no object" in an instance-id PNG.
MASK_BACKGROUND = (0, 255)
#: A median depth beyond this many metres is taken for other units by mistake (millimetres in a
#: .npy of metres, a colour image or 0.1 mm steps in a depth PNG) ...
MAX_DEPTH_M = 20.0
#: ... and one below this many (5 cm, nearer than any RGB-D sensor sees) for metres in a PNG of mm.
MIN_DEPTH_M = 0.05
SEGMENT = "segment"
DETECT = "detect"


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

def _read_image(path: Path, flags: int, what: str) -> np.ndarray:
    """Decode an image file (cv2.imdecode of its bytes); ``what`` (the argument) starts errors."""
    try:
        data = np.frombuffer(path.read_bytes(), np.uint8)
    except FileNotFoundError:
        raise ValueError(f"{what} {path}: file not found") from None
    except OSError as e:  # a folder, no permission
        raise ValueError(f"{what} {path}: cannot read ({e.strerror or e})") from None
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise ValueError(f"{what} {path}: not a readable image (empty, corrupt, truncated or not an image)")
    return img


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an 8-bit colour, grey or RGBA image."""
    img = _read_image(path, cv2.IMREAD_UNCHANGED, "--rgb")
    if img.dtype != np.uint8:
        raise ValueError(f"--rgb {path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.shape[2] != 3:
        raise ValueError(f"--rgb {path}: expected 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_depth_mm(path: Path) -> np.ndarray:
    """(H, W) uint16 millimetres from a uint16 PNG or a float .npy in metres (0 / NaN = none)."""
    if not path.is_file():
        raise ValueError(f"--depth {path}: file not found")
    if path.suffix.lower() != ".npy":
        try:
            mm = nocs_io.read_depth(path)
        except ValueError as e:  # names the file
            raise ValueError(f"--depth {e}") from None
        valid = mm > 0
        median = float(np.median(mm[valid])) if valid.any() else 0.0
        if valid.any() and not MIN_DEPTH_M * 1000 <= median <= MAX_DEPTH_M * 1000:
            raise ValueError(
                f"--depth {path}: median depth {median:.0f} (as millimetres: {median / 1000:.3g} m), outside "
                f"{MIN_DEPTH_M:g}-{MAX_DEPTH_M:g} m: a depth PNG holds millimetres (a uint16 image, or "
                "CAMERA's 3-channel encoding); is it a colour image, or depth in other units?")
        return mm
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"--depth {path}: not a readable .npy array ({e})") from None
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.dtype.kind != "f":
        raise ValueError(f"--depth {path}: expected an (H, W) float array in metres, got "
                         f"{depth.dtype} of shape {depth.shape}"
                         + ("; millimetres belong in a uint16 PNG" if depth.dtype.kind in "iu" else ""))
    known = ~np.isnan(depth)
    if np.isinf(depth).any():
        raise ValueError(f"--depth {path}: {int(np.isinf(depth).sum())} infinite values (use 0 or NaN "
                         "for pixels without depth)")
    if (depth[known] < 0).any():
        raise ValueError(f"--depth {path}: {int((depth[known] < 0).sum())} negative depths")
    valid = known & (depth > 0)
    if valid.any() and np.median(depth[valid]) > MAX_DEPTH_M:
        raise ValueError(f"--depth {path}: median depth {np.median(depth[valid]):.0f}: these look like "
                         "millimetres; a .npy holds metres")
    mm = np.zeros(depth.shape, np.uint16)
    mm[valid] = np.clip(np.rint(depth[valid] * 1000.0), 0, 65535).astype(np.uint16)
    return mm


def parse_intrinsics(arg: str) -> np.ndarray:
    """(3, 3) K from ``fx,fy,cx,cy`` or a JSON file (see --help)."""
    if not arg.lower().endswith(".json") and re.fullmatch(r"[^,]+(,[^,]+){3}", arg.strip()):
        try:
            fx, fy, cx, cy = (float(v) for v in arg.split(","))
        except ValueError:
            raise ValueError(f"--intrinsics {arg!r}: expected four numbers fx,fy,cx,cy") from None
        value, where = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, f"--intrinsics {arg!r}"
    else:
        path = Path(arg)
        if not path.is_file():
            raise ValueError(f"--intrinsics {arg}: expected fx,fy,cx,cy or an existing JSON file")
        try:
            value = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"--intrinsics {path}: not valid JSON ({e})") from None
        where = f"--intrinsics {path}"
        if isinstance(value, dict) and not {"fx", "fy", "cx", "cy"} <= set(value):
            value = value.get("intrinsics", value.get("K", value))
    if isinstance(value, list) and len(value) == 4 and not any(isinstance(v, list) for v in value):
        value = dict(zip(("fx", "fy", "cx", "cy"), value))  # [fx, fy, cx, cy]
    if isinstance(value, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
        if missing:
            raise ValueError(f"{where}: lacks {missing} (expected fx, fy, cx, cy or a 3x3 matrix)")
        value = [[value["fx"], 0.0, value["cx"]], [0.0, value["fy"], value["cy"]], [0.0, 0.0, 1.0]]
    return check_intrinsics(value, where)


def _size(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


def _natural_key(name: str):
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def _read_mask_png(path: Path) -> np.ndarray:
    img = _read_image(path, cv2.IMREAD_UNCHANGED, "--masks")
    if img.ndim == 3:  # NOCS's masks are read as channel 2 of OpenCV's image
        img = img[:, :, 2] if img.shape[2] >= 3 else img[:, :, 0]
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"--masks {path}: expected an 8- or 16-bit PNG, got {img.dtype}")
    return img


def read_masks(arg: str, shape: tuple[int, int]) -> tuple[np.ndarray, list[int], list[str]]:
    """Masks (K, H, W) bool, their instance ids and the file each came from."""
    path = Path(arg)
    if path.is_dir():
        files = sorted((p for p in path.iterdir() if p.suffix.lower() == ".png" and p.is_file()),
                       key=lambda p: _natural_key(p.name))
        if not files:
            raise ValueError(f"--masks {path}: folder holds no .png masks")
        masks = []
        for f in files:
            m = _read_mask_png(f)
            if m.shape != shape:
                raise ValueError(f"--masks {f}: {_size(m.shape)} differs from the depth's {_size(shape)}")
            masks.append(m != 0)
        return np.stack(masks), list(range(1, len(files) + 1)), [str(f) for f in files]
    if not path.is_file():
        raise ValueError(f"--masks {arg}: expected '{DETECT}', an instance-id PNG, a folder of PNGs "
                         f"or '{SEGMENT}' (with --points)")
    img = _read_mask_png(path)
    if img.shape != shape:
        raise ValueError(f"--masks {path}: {_size(img.shape)} differs from the depth's {_size(shape)}")
    ids = [int(v) for v in np.unique(img) if int(v) not in MASK_BACKGROUND]
    if not ids:
        raise ValueError(f"--masks {path}: no instance: every pixel is background (0 or 255)")
    return np.stack([img == i for i in ids]), ids, [str(path)] * len(ids)


def parse_points(tokens: list[str] | None) -> list[tuple[int, int]]:
    if not tokens:
        raise ValueError(f"--points: --masks {SEGMENT} needs one pixel x,y per object")
    points = []
    for tok in (t for arg in tokens for t in arg.split()):
        m = re.fullmatch(r"\s*(\d+)\s*,\s*(\d+)\s*", tok)
        if not m:
            raise ValueError(f"--points {tok!r}: expected pixel coordinates x,y (column, row)")
        points.append((int(m.group(1)), int(m.group(2))))
    return points


def segment_masks(depth_mm: np.ndarray, K: np.ndarray, points: list[tuple[int, int]]):
    """One mask per --points pixel from the grasp environment's tabletop segmenter."""
    try:
        from ssp_pose.detect import mask_at_pixel, segment_tabletop
    except ImportError as e:
        raise ValueError(f"--masks {SEGMENT}: the tabletop segmenter (ssp_pose.detect) is not "
                         f"available ({e})") from None
    h, w = depth_mm.shape
    for x, y in points:
        if not (0 <= x < w and 0 <= y < h):
            raise ValueError(f"--points {x},{y}: outside the {w}x{h} image")
    labels = segment_tabletop(depth_mm.astype(np.float64) / 1000.0, K)
    masks = []
    for x, y in points:
        m = np.asarray(mask_at_pixel(labels, (x, y)), dtype=bool)
        if not m.any():
            raise ValueError(f"--points {x},{y}: no segment there (table, background or no depth)")
        masks.append(m)
    return np.stack(masks), list(range(1, len(points) + 1)), [f"segment at {x},{y}" for x, y in points]


def detect_masks(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, checkpoint: str | None,
                 classes: list[str] | None):
    """Masks, instance ids 1..N, sources, class ids and scores of the detector's instances (of
    ``--classes`` only, when given), in decreasing score."""
    from ssp_pose.detect import Detector

    keep = set(class_names(classes)) if classes else None
    det = Detector.from_checkpoint(checkpoint).detect(rgb, depth_mm, K)
    sel = [i for i, c in enumerate(det["class_ids"]) if keep is None or int(c) in keep]
    n = len(sel)
    return (det["masks"][sel].reshape((n,) + depth_mm.shape), list(range(1, n + 1)), ["detected"] * n,
            np.asarray(det["class_ids"][sel], np.int64), det["scores"][sel])


def class_names(tokens: list[str]) -> list[int]:
    """Class ids of --classes names or ids (comma- or space-separated)."""
    names = [t for arg in tokens for t in re.split(r"[,\s]+", arg.strip()) if t]
    out = []
    for tok in names:
        try:
            cat = categories.get(int(tok) if tok.isdigit() else tok.lower())
        except ValueError:
            raise ValueError(f"--classes {tok!r}: unknown class; expected one of "
                             f"{list(categories.NAMES)} or ids 1..{categories.NUM_CATEGORIES}") from None
        out.append(cat.class_id)
    return out


def parse_classes(tokens: list[str] | None, n: int, ids: list[int]) -> list[int]:
    """One class id per instance from --classes."""
    if not tokens:
        raise ValueError(f"--classes: give one class per instance ({n} instances, ids {ids}) with "
                         f"mask files or --masks {SEGMENT}")
    out = class_names(tokens)
    if len(out) != n:
        raise ValueError(f"--classes: {len(out)} given for {n} instances (ids {ids}); give one "
                         "class per instance, in increasing instance-id order")
    return out


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

def instance_record(instance_id: int, pred: dict, source: str) -> dict:
    """One poses.json entry from a :meth:`ssp_pose.Predictor.predict` result."""
    rec = {"instance_id": int(instance_id), "class": categories.get(pred["class_id"]).name,
           "class_id": int(pred["class_id"]), "valid": bool(pred["valid"]),
           "score": float(pred["score"]), "n_points": int(pred["n_pixels"]),
           "bbox": [int(v) for v in pred["bbox"]], "mask": source}
    if not pred["valid"]:
        rec.update(R=None, t_m=None, size_m=None, T_cam_obj=None)
        return rec
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pred["R"], pred["t"]
    rec.update(R=np.asarray(pred["R"]).tolist(), t_m=np.asarray(pred["t"]).tolist(),
               size_m=np.asarray(pred["size"]).tolist(), T_cam_obj=T.tolist())
    if "refine" in pred:
        rec["refine"] = pred["refine"]
    return rec


def _label_overlay(img: np.ndarray, K: np.ndarray, records: list[dict]) -> None:
    h, w = img.shape[:2]
    for rec in records:
        if not rec["valid"] or rec["t_m"][2] <= 0:
            continue
        u, v, z = K @ np.asarray(rec["t_m"])
        x, y = int(np.clip(u / z, 0, w - 1)), int(np.clip(v / z, 0, h - 1))
        scale = max(0.3, min(w, h) / 960)
        cv2.putText(img, f"{rec['instance_id']} {rec['class']}", (x, y), cv2.FONT_HERSHEY_SIMPLEX,
                    scale, (255, 255, 255), 1, cv2.LINE_AA)


#: Tints of the masks on the overlay (RGB), one per instance in turn.
MASK_TINTS = ((230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
              (70, 240, 240), (240, 50, 230))


def tint_masks(rgb: np.ndarray, masks: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """The colour image with each (H, W) mask of ``masks`` tinted in its colour and outlined."""
    img = rgb.astype(np.float32).copy()
    for k, m in enumerate(masks):
        tint = np.asarray(MASK_TINTS[k % len(MASK_TINTS)], np.float32)
        img[m] = (1 - alpha) * img[m] + alpha * tint
    img = np.clip(img, 0, 255).astype(np.uint8)
    for k, m in enumerate(masks):
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, MASK_TINTS[k % len(MASK_TINTS)], 1)
    return img


def build_outputs(rgb, K, preds: list[dict], ids: list[int], sources: list[str], meta: dict,
                  masks: np.ndarray | None = None) -> dict:
    """The bytes of poses.json, overlay.png and poses.pkl (nothing written yet)."""
    from ssp_pose.results_io import normalise_result
    from ssp_pose.infer import predictions_to_nocs
    from ssp_pose.plots import draw_pose_overlay

    records = [instance_record(i, p, s) for i, p, s in zip(ids, preds, sources)]
    result = {"gt_class_ids": np.zeros(0, np.int64), "gt_bboxes": np.zeros((0, 4), np.int32),
              "gt_RTs": np.zeros((0, 4, 4)), "gt_scales": np.zeros((0, 3)),
              "gt_handle_visibility": np.zeros(0, np.int64), **predictions_to_nocs(preds)}
    normalise_result(result, "poses.pkl")  # the scorer's own checks; stored as eval.py stores it
    valid = np.array([p["valid"] for p in preds], bool)
    base = tint_masks(rgb, masks) if masks is not None and len(masks) else rgb
    overlay = draw_pose_overlay(base, K, np.zeros((0, 4, 4)), np.zeros((0, 3)),
                                result["pred_RTs"][valid], result["pred_scales"][valid],
                                thickness=1 if min(rgb.shape[:2]) < 240 else 2)
    _label_overlay(overlay, K, records)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(overlay[:, :, ::-1]))
    if not ok:
        raise ValueError("overlay: could not encode the PNG")
    doc = {"frame": CAMERA_FRAME, **meta, "instances": records}
    return {"poses.json": (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode(),
            "overlay.png": png.tobytes(),
            "poses.pkl": nocs_io.dumps_pickle(result)}


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------

def predict(args) -> Path:
    from ssp_pose.infer import SHIPPED_CHECKPOINT, Predictor

    if args.resamples < 1:
        raise ValueError(f"--resamples must be at least 1, got {args.resamples}")
    out = Path(args.out)
    rgb = read_rgb(Path(args.rgb))
    depth = read_depth_mm(Path(args.depth))
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"--rgb {args.rgb} is {_size(rgb.shape)} but --depth {args.depth} is "
                         f"{_size(depth.shape)}: they must be registered, same size")
    if not (depth > 0).any():
        raise ValueError(f"--depth {args.depth}: no pixel has depth")
    K = parse_intrinsics(args.intrinsics)
    if args.points and args.masks != SEGMENT:
        raise ValueError(f"--points: only used with --masks {SEGMENT}")
    if args.detector and args.masks != DETECT:
        raise ValueError(f"--detector: only used with --masks {DETECT}")
    scores = None
    if args.masks == DETECT:
        if args.classes:
            class_names(args.classes)  # checked before the detector runs
        masks, ids, sources, class_ids, scores = detect_masks(rgb, depth, K, args.detector, args.classes)
        if not ids:
            warnings.warn("the detector found no object" + (f" of --classes {' '.join(args.classes)}"
                                                           if args.classes else ""), stacklevel=1)
    else:
        if args.masks == SEGMENT:
            masks, ids, sources = segment_masks(depth, K, parse_points(args.points))
        else:
            masks, ids, sources = read_masks(args.masks, depth.shape)
        class_ids = parse_classes(args.classes, len(ids), ids)
    prepare_output_dir(out, "--out")
    checkpoint = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    predictor = Predictor.from_checkpoint(checkpoint, device=args.device, seed=args.seed,
                                          num_threads=args.threads, rotation_search=args.rotation_search,
                                          resamples=args.resamples, refine=args.refine)
    preds = predictor.predict(rgb, depth, masks, class_ids, K, scores=scores)
    for i, p, s in zip(ids, preds, sources):
        if not p["valid"]:
            warnings.warn(f"instance {i} ({s}): {p['n_pixels']} mask pixels with depth, fewer than "
                          f"{predictor.min_points}: no pose (valid false, score 0)", stacklevel=1)
    meta = {"image_size": [int(depth.shape[1]), int(depth.shape[0])],
            "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
            "checkpoint": str(checkpoint), "config": predictor.config.name,
            "rotation_search": predictor.rotation_search, "resamples": args.resamples, "refine": args.refine,
            "inputs": {"rgb": str(args.rgb), "depth": str(args.depth), "masks": str(args.masks)}}
    if args.masks == DETECT:
        meta["detector"] = str(args.detector or "shipped")
    write_files(out, build_outputs(rgb, K, preds, ids, sources, meta, masks), "--out")
    for rec in json.loads((out / "poses.json").read_text())["instances"]:
        pose = ("no pose (too few depth points)" if not rec["valid"] else
                "t = [" + ", ".join(f"{v:+.3f}" for v in rec["t_m"]) + "] m, size = ["
                + ", ".join(f"{v:.3f}" for v in rec["size_m"]) + "] m")
        print(f"instance {rec['instance_id']} {rec['class']}: {pose}")
    return out


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rgb", required=True, help="8-bit colour image")
    ap.add_argument("--depth", required=True, help="uint16 PNG (mm) or float .npy (m)")
    ap.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy or a JSON file")
    ap.add_argument("--masks", default=DETECT,
                    help=f"'{DETECT}' (default), instance-id PNG, folder of PNGs, or '{SEGMENT}'")
    ap.add_argument("--points", nargs="+", default=None, help=f"x,y pixels, one per object (--masks {SEGMENT})")
    ap.add_argument("--classes", nargs="+", default=None,
                    help=f"one class name or id per instance (mask files, {SEGMENT}); the classes kept ({DETECT})")
    ap.add_argument("--detector", default=None, help=f"--masks {DETECT}: default the shipped detector")
    ap.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0, help="point sampling seed")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--rotation-search", action=argparse.BooleanOptionalAction, default=None,
                    help="search the rotation of unsure estimates (ssp_pose.search; ours, not the paper's); "
                         "default: the Predictor's (on with the pose head); --no-rotation-search: off")
    ap.add_argument("--resamples", type=int, default=1, metavar="K",
                    help="average K point draws per instance (ssp_pose.ensemble; ours, not the paper's)")
    ap.add_argument("--refine", default=DEFAULT_REFINE, choices=REFINE_MODES,
                    help=f"refine each pose on its depth points (ssp_pose.refine; default {DEFAULT_REFINE})")
    args = ap.parse_args(argv)
    try:
        out = predict(args)
    except ValueError as e:
        return fail(e)
    print(f"wrote {out / 'poses.json'}, {out / 'overlay.png'}, {out / 'poses.pkl'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
