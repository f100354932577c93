"""Result files: the per-image result pickles of the NOCS interchange (read, checked, written) and
the Mask R-CNN detection pickles that SPD and DualPoseNet evaluate from.

Result pickles of NOCS (``results_*.pkl``: the same keys plus ``image_id``, ``image_path``), SPD
and DualPoseNet (the NOCS keys, ``pred_masks`` popped) all use this same convention: scale folded
into RT, NOCS-unit sizes (NOCS: ``bbox_scales = 2 max|coord - 0.5|`` and ``diag(scales)/1000 @ R``;
DualPoseNet: ``size / ||size||`` and ``s R``), so :func:`load_results` only coerces types and
shapes. One real difference cannot be normalised: SPD (and our labels) re-centre mugs on the body
axis (``mug_meta.pkl``), NOCS's own ground truth is box-centred, so mug numbers from NOCS pickles
and from SPD-style pickles are not comparable. Missing ``gt_handle_visibility`` defaults to all
visible, as all three evaluators do (with a warning here).

Every pickle is read with the restricted unpickler of :mod:`simdata.utils.pickles` (NumPy arrays and
builtin containers only); a missing, unreadable or malformed file raises ValueError naming it.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from simdata import categories, nocs_io
from simdata.utils import pickles
from simdata.utils.atomic import atomic_write_bytes

NUM_CLASSES = categories.NUM_CATEGORIES
#: The keys every result dict holds (docs/FORMATS.md, "Results interchange").
REQUIRED_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "pred_class_ids", "pred_bboxes",
                 "pred_RTs", "pred_scales", "pred_scores")
#: Keys of NOCS's own pickles that are passed through.
EXTRA_KEYS = ("image_path", "image_id")
#: The keys of a detection pickle (SPD's ``mrcnn_results``).
DETECTION_KEYS = ("masks", "class_ids", "scores", "rois")


def _array(r: dict, key: str, shape_tail: tuple, dtype, source: str) -> np.ndarray:
    value = r[key]
    if value is None:
        raise ValueError(f"{source}: {key} is None (NOCS writes None when its alignment failed)")
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {key} cannot be read as a {np.dtype(dtype).name} array ({e})") from None
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        expected = "(N" + "".join(f", {d}" for d in shape_tail) + ")"
        raise ValueError(f"{source}: {key} must have shape {expected}, got {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{source}: {key} contains non-finite values")
    return arr


def normalise_result(r, source: str) -> dict:
    """Validate one interchange dict and return it with canonical numpy types and shapes."""
    if not isinstance(r, dict):
        raise ValueError(f"{source}: expected a dict of result arrays, got {type(r).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in r]
    if missing:
        raise ValueError(f"{source}: missing keys {missing}")
    out = {
        "gt_class_ids": _array(r, "gt_class_ids", (), np.int64, source),
        "gt_RTs": _array(r, "gt_RTs", (4, 4), np.float64, source),
        "gt_scales": _array(r, "gt_scales", (3,), np.float64, source),
        "pred_class_ids": _array(r, "pred_class_ids", (), np.int64, source),
        "pred_bboxes": _array(r, "pred_bboxes", (4,), np.float64, source),
        "pred_RTs": _array(r, "pred_RTs", (4, 4), np.float64, source),
        "pred_scales": _array(r, "pred_scales", (3,), np.float64, source),
        "pred_scores": _array(r, "pred_scores", (), np.float64, source),
    }
    hv_key = "gt_handle_visibility" if "gt_handle_visibility" in r else (
        "handle_visibility" if "handle_visibility" in r else None)
    if hv_key is None:
        warnings.warn(f"{source}: no gt_handle_visibility; assuming every handle visible "
                      "(as the NOCS, SPD and DualPoseNet evaluators do)", stacklevel=3)
        out["gt_handle_visibility"] = np.ones(len(out["gt_class_ids"]), dtype=np.int64)
    else:
        out["gt_handle_visibility"] = _array(r, hv_key, (), np.int64, source)
    if "gt_bboxes" in r and r["gt_bboxes"] is not None:
        out["gt_bboxes"] = _array(r, "gt_bboxes", (4,), np.float64, source)
    n_gt, n_pred = len(out["gt_class_ids"]), len(out["pred_class_ids"])
    for key in ("gt_RTs", "gt_scales", "gt_handle_visibility") + (("gt_bboxes",) if "gt_bboxes" in out else ()):
        if len(out[key]) != n_gt:
            raise ValueError(f"{source}: {key} has {len(out[key])} rows, gt_class_ids has {n_gt}")
    for key in ("pred_bboxes", "pred_RTs", "pred_scales", "pred_scores"):
        if len(out[key]) != n_pred:
            raise ValueError(f"{source}: {key} has {len(out[key])} rows, pred_class_ids has {n_pred}")
    for key in ("gt_class_ids", "pred_class_ids"):
        bad = sorted(set(out[key].tolist()) - set(range(NUM_CLASSES + 1)))
        if bad:
            raise ValueError(f"{source}: {key} has ids {bad} outside 0..{NUM_CLASSES}")
    zero_rows = np.flatnonzero(np.all(out["pred_bboxes"] == 0, axis=1))
    if len(zero_rows):
        raise ValueError(f"{source}: pred_bboxes rows {zero_rows.tolist()} are all zeros (the NOCS "
                         "code's trim_zeros asserts on them); give each prediction its 2D box")
    for key in ("gt_RTs", "pred_RTs"):
        bad = np.flatnonzero(~np.all(np.abs(out[key][:, 3] - (0, 0, 0, 1)) <= 1e-6, axis=1))
        if len(bad):
            raise ValueError(f"{source}: {key} rows {bad.tolist()} do not end in [0, 0, 0, 1]")
    for key in EXTRA_KEYS:
        if key in r:
            out[key] = r[key]
    return out


def save_result(path, result: dict) -> Path:
    """Validate one per-image result dict and pickle it atomically to ``path``.

    Name files ``results_<anything>.pkl`` so :func:`load_results` finds them in a folder (the NOCS,
    SPD and DualPoseNet naming). Raises ValueError on a malformed dict."""
    clean = normalise_result(result, str(path))
    # protocol 3, numpy.core names: NumPy 1.x loaders read it
    return atomic_write_bytes(path, nocs_io.dumps_pickle(clean))


def _result_files(folder_or_files) -> list[Path]:
    items = [folder_or_files] if isinstance(folder_or_files, (str, os.PathLike)) else list(folder_or_files)
    if not items:
        raise ValueError("folder_or_files: nothing given")
    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("results_*.pkl"))
            if not found:
                raise ValueError(f"{p}: folder holds no results_*.pkl files")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"{p}: no such result file or folder")
    return files


def load_results(folder_or_files) -> list[dict]:
    """Read per-image result pickles (ours, NOCS's, SPD's, DualPoseNet's) into interchange dicts.

    ``folder_or_files``: a folder (all its ``results_*.pkl``, sorted), a file, or a list of
    either. A pickle holds one dict or a list of dicts (both occur publicly). Every dict is
    validated and coerced (see the module docstring); a missing, unreadable or malformed file
    raises ValueError naming the file. Files are read with the restricted unpickler of
    :mod:`simdata.utils.pickles` (NumPy arrays and builtin containers only): a pickle that names
    any other global, one that could run code, is refused with an error naming the file.
    """
    out: list[dict] = []
    for path in _result_files(folder_or_files):
        obj = pickles.load(path)
        if isinstance(obj, dict):
            out.append(normalise_result(obj, str(path)))
        elif isinstance(obj, list):
            out += [normalise_result(r, f"{path}[{k}]") for k, r in enumerate(obj)]
        else:
            raise ValueError(f"{path}: expected a dict or a list of dicts, got {type(obj).__name__}")
    return out


def read_detections(path: Path, shape: tuple[int, int]) -> dict:
    """Read and check one SPD / DualPoseNet Mask R-CNN pickle: masks (K, H, W) bool, class_ids
    (K,), scores (K,), rois (K, 4)."""
    det = nocs_io.read_pickle(path)
    if not isinstance(det, dict):
        raise ValueError(f"{path}: expected a dict of detections, got {type(det).__name__}")
    missing = [k for k in DETECTION_KEYS if k not in det]
    if missing:
        raise ValueError(f"{path}: detection file lacks keys {missing} (expected {list(DETECTION_KEYS)})")
    ids = np.asarray(det["class_ids"]).reshape(-1)
    k = len(ids)
    masks = np.asarray(det["masks"])
    if masks.size == 0:
        masks = np.zeros(shape + (0,), dtype=bool)
    if masks.shape != shape + (k,):
        raise ValueError(f"{path}: 'masks' must be (H, W, K) = {shape + (k,)}, got {masks.shape}")
    if masks.dtype != bool:
        if not np.isin(masks, (0, 1)).all():
            raise ValueError(f"{path}: 'masks' must be bool or 0/1, got {masks.dtype} values")
        masks = masks.astype(bool)
    scores = np.asarray(det["scores"], dtype=np.float64).reshape(-1)
    rois = np.asarray(det["rois"], dtype=np.int64).reshape(-1, 4) if k else np.zeros((0, 4), np.int64)
    if scores.shape != (k,) or rois.shape != (k, 4):
        raise ValueError(f"{path}: {k} class_ids but scores {scores.shape} and rois {rois.shape}")
    bad = sorted(set(ids.tolist()) - set(categories.BY_ID))
    if bad:
        raise ValueError(f"{path}: class ids {bad} are not object classes 1..{categories.NUM_CATEGORIES}")
    return {"masks": np.ascontiguousarray(np.moveaxis(masks, -1, 0)), "class_ids": ids.astype(np.int64),
            "scores": scores, "rois": rois}


def detections_to_file(det: dict) -> dict:
    """Detections as :class:`ssp_pose.detect.Detector` returns them (masks (K, H, W)) in the
    Mask R-CNN pickle layout that :func:`read_detections` reads: masks (H, W, K) bool, class_ids
    (K,) int64, scores (K,) float64, rois (K, 4) int64 [y1, x1, y2, x2]."""
    return {"masks": np.ascontiguousarray(np.moveaxis(np.asarray(det["masks"], bool), 0, -1)),
            "class_ids": np.asarray(det["class_ids"], np.int64),
            "scores": np.asarray(det["scores"], np.float64),
            "rois": np.asarray(det["rois"], np.int64).reshape(-1, 4)}
