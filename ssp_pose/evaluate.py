"""NOCS-protocol evaluation: 3D-IoU mAP and degree/cm pose mAP of category-level 9-DoF poses.

A re-implementation (own code, same arithmetic) of the evaluation that NOCS, SPD, SGPA, GPV-Pose and
DualPoseNet report: hughw19/NOCS_CVPR2019 ``utils.py`` (``compute_3d_iou_new``,
``compute_3d_matches``, ``compute_RT_degree_cm_symmetry``, ``compute_match_from_degree_cm``,
``compute_ap_from_matches_scores``, ``compute_degree_cm_mAP``) and SPD's copy
(mentian/object-deformnet ``lib/utils.py``: ``compute_mAP``, called from ``evaluate.py``).

Inputs follow the results interchange of docs/FORMATS.md: one dict per image with
``gt_class_ids (G,)``, ``gt_RTs (G, 4, 4)``, ``gt_scales (G, 3)``, ``gt_handle_visibility (G,)``,
``pred_class_ids (P,)``, ``pred_bboxes (P, 4)``, ``pred_RTs (P, 4, 4)``, ``pred_scales (P, 3)``,
``pred_scores (P,)``. An RT is camera-from-object with the scale folded in, ``[[s R, t], [0, 1]]``
(t in metres); scales are box extents in NOCS units, so the metric box is ``get_3d_bbox(scales)``
transformed by RT. Class ids 1..6 follow :mod:`simdata.categories`; id 0 (background) is ignored,
as the published loops over ``range(1, 7)`` ignore it.

Protocol, as the published code does it (checked line by line):

* 3D IoU of the two transformed boxes. For bottle, bowl, can and for a mug whose handle is not
  visible, the maximum over 20 rotations of the *prediction* about its own y axis
  (``pred_RT @ R_y(2 pi i / 20)``, i = 0..19; the GT's handle visibility decides). The published
  code takes the extrema of the (3, 8) transformed corners along axis 0, i.e. per corner over x, y,
  z (NOCS issue #47), and multiplies the eight resulting "extents": ``iou_mode="nocs"``, the
  default, reproduces that for comparability; ``iou_mode="per_axis"`` takes the extrema over the
  corners for each axis (the camera-frame axis-aligned boxes of the two transformed boxes, as
  Wild6D does). IoUs are stored as float32, as the published overlaps matrix is.
* IoU matching per class and image: predictions by descending score; each takes, by descending
  IoU, the first unmatched GT whose IoU is strictly above the threshold, and stops at the first
  unmatched GT below it. IoU thresholds ``np.linspace(0, 1, 101)``.
* Pose: only the predictions and GTs matched at IoU 0.1 count (``use_matches_for_pose=True``), so
  missed detections do not lower pose mAP. Errors: R = RT[:3, :3] / cbrt(det); for y-symmetric
  cases the angle between the two y axes, else ``arccos((tr(R1 R2^T) - 1) / 2)``; translation
  ``||t1 - t2||`` in cm. Each prediction (in score order) takes the unmatched GT with the smallest
  deg + cm whose errors are within both thresholds (inclusive). Degree thresholds
  ``np.linspace(0, 60, 61)`` and shift thresholds ``np.linspace(0, 10, 21)`` cm, each with the
  published extra entry appended (360 deg, 100 cm), which makes the rotation-only and
  translation-only curves: ``pose_aps`` is ``(7, 62, 22)``.
* AP: VOC all-point (precision envelope, summed over recall steps), recall in float32 as published.
* The published NOCS code does not clip the arccos argument: an argument just outside [-1, 1]
  gives NaN, and a NaN error passes every threshold test (``NaN > thr`` is False). We reproduce
  that by default (``nan_error="pass"``, ``clip_arccos=False``); SPD's copy clips (pass
  ``clip_arccos=True`` to match SPD); ``nan_error="fail"`` makes NaN errors fail instead.
  ``Metrics.n_nan_errors`` counts them, so they never pass unseen.

Where we deviate (deliberately, and labelled):

* A class with no ground truth is *absent*: its AP rows are NaN, ``summary()`` reports it as None
  (``"absent"`` in JSON) and every mean is over the classes with ground truth, listed in
  ``summary()["classes"]``. The published code instead averages all six: a class with neither GT
  nor predictions counts as AP 0, one with predictions but no GT gives NaN and a NaN mean.
* Ties in scores (all 1 with GT masks) are ranked by a stable argsort reversed (later entries
  first), which is what the published ``np.argsort(scores)[::-1]`` gives for up to 16 entries; for
  larger tie groups its order depends on NumPy's sort implementation, and so does its AP.
* The published ``trim_zeros`` *asserts* that no ``pred_bboxes`` row is all zeros (it does not drop
  them); we raise ValueError naming the file instead.
* Inputs with non-finite RTs or scales, or RTs whose last row is not [0, 0, 0, 1], are rejected
  (the published code prints and calls ``exit()`` for the latter).

Result files (reading, checking and writing the per-image pickles of ours, NOCS, SPD and
DualPoseNet) are :mod:`ssp_pose.results_io`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from simdata import categories
from simdata.utils.atomic import atomic_write_json
from simdata.utils.checks import check_array, check_choice
from ssp_pose.results_io import normalise_result

#: Evaluated categories, row order of the AP arrays (row k = class id k + 1; row 6 = mean).
CLASS_NAMES: tuple[str, ...] = categories.NAMES
NUM_CLASSES = len(CLASS_NAMES)
MEAN_ROW = NUM_CLASSES

IOU_MODES = ("nocs", "per_axis")
NAN_ERROR_POLICIES = ("pass", "fail")

IOU_THRESHOLDS = np.linspace(0, 1, 101)
#: (62,) degrees: 0..60 by 1, then the published sentinel 360 (= rotation ignored).
DEGREE_THRESHOLDS = np.append(np.linspace(0, 60, 61), 360.0)
#: (22,) centimetres: 0..10 by 0.5, then the published sentinel 100 (= translation ignored).
SHIFT_THRESHOLDS_CM = np.append(np.linspace(0, 10, 21), 100.0)
IOU_POSE_THRESHOLD = 0.1
N_SYMMETRY_ROTATIONS = 20

#: Summary metric -> ("iou", threshold) or ("pose", degrees, cm), in the order papers print them.
SUMMARY_METRICS: dict[str, tuple] = {
    "IoU25": ("iou", 0.25),
    "IoU50": ("iou", 0.50),
    "IoU75": ("iou", 0.75),
    "5deg2cm": ("pose", 5, 2),
    "5deg5cm": ("pose", 5, 5),
    "10deg2cm": ("pose", 10, 2),
    "10deg5cm": ("pose", 10, 5),
    "10deg10cm": ("pose", 10, 10),
}

# --------------------------------------------------------------------------------------------
# Boxes and single-pair errors
# --------------------------------------------------------------------------------------------

def _class_name(class_name) -> str:
    return categories.get(class_name.item() if isinstance(class_name, np.generic) else class_name).name


def _as_rt(rt, name: str) -> np.ndarray:
    return check_array(rt, name, (4, 4), finite=False)


def _as_size(size, name: str) -> np.ndarray:
    return check_array(size, name, (3,), finite=False)


def get_3d_bbox(size, shift=0.0) -> np.ndarray:
    """The 8 corners of a box of extents ``size`` centred at ``shift``: (3, 8), columns are corners.

    ``size`` is a scalar or (3,) (x, y, z extents); ``shift`` a scalar or (3,). Corner order is the
    published one (y = +size/2 for corners 0..3, x sign + + - - and z sign + - + - within each
    half); the ``"nocs"`` IoU depends on it, because it pairs corners by index.
    """
    size = np.asarray(size, dtype=np.float64)
    if size.ndim == 0:
        size = np.full(3, float(size))
    if size.shape != (3,):
        raise ValueError(f"size: expected a scalar or (3,), got shape {size.shape}")
    h = size / 2
    signs = np.array([[+1, +1, +1], [+1, +1, -1], [-1, +1, +1], [-1, +1, -1],
                      [+1, -1, +1], [+1, -1, -1], [-1, -1, +1], [-1, -1, -1]], dtype=np.float64)
    return (signs * h + np.asarray(shift, dtype=np.float64)).T


def transform_coordinates_3d(coordinates: np.ndarray, RT: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (3, N) points, with the homogeneous divide; returns (3, N)."""
    coordinates = check_array(coordinates, "coordinates", (3, None), finite=False)
    hom = np.vstack([coordinates, np.ones((1, coordinates.shape[1]))])
    out = _as_rt(RT, "RT") @ hom
    return out[:3] / out[3]


def _y_rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], dtype=np.float64)


def _box_iou(RT1, RT2, scales1, scales2, mode: str) -> float:
    c1 = transform_coordinates_3d(get_3d_bbox(scales1), RT1)
    c2 = transform_coordinates_3d(get_3d_bbox(scales2), RT2)
    # "nocs": extrema over x, y, z of each corner -> 8 numbers (the published axis=0 bug);
    # "per_axis": extrema over the 8 corners of each axis -> the axis-aligned box.
    axis = 0 if mode == "nocs" else 1
    hi1, lo1 = c1.max(axis=axis), c1.min(axis=axis)
    hi2, lo2 = c2.max(axis=axis), c2.min(axis=axis)
    extent = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = 0.0 if extent.min() < 0 else float(np.prod(extent))
    union = float(np.prod(hi1 - lo1)) + float(np.prod(hi2 - lo2)) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.float64(inter) / np.float64(union))


def compute_3d_iou(RT1, RT2, scales1, scales2, handle_visible, class_name, mode: str = "nocs") -> float:
    """3D IoU of box 1 (the prediction) and box 2 (the ground truth), NOCS protocol.

    RT1, RT2: (4, 4) camera-from-object with the scale folded in; scales1, scales2: (3,) NOCS-unit
    extents. ``class_name``: name or id of the (common) class; ``handle_visible``: the GT mug's
    handle visibility. For y-symmetric cases (bottle, bowl, can; mug with handle hidden) the
    maximum over 20 rotations of box 1 about its own y axis. ``mode``: ``"nocs"`` (published,
    extrema along the wrong axis) or ``"per_axis"`` (axis-aligned boxes in the camera frame).
    A degenerate union gives NaN (as published; NaN never wins the max and never matches).
    """
    check_choice(mode, "iou_mode", IOU_MODES)
    RT1, RT2 = _as_rt(RT1, "RT1"), _as_rt(RT2, "RT2")
    scales1, scales2 = _as_size(scales1, "scales1"), _as_size(scales2, "scales2")
    symmetric = categories.is_y_symmetric(_class_name(class_name), bool(handle_visible))
    return _symmetric_box_iou(RT1, RT2, scales1, scales2, symmetric, mode)


def _symmetric_box_iou(RT1, RT2, scales1, scales2, symmetric: bool, mode: str) -> float:
    if not symmetric:
        return _box_iou(RT1, RT2, scales1, scales2, mode)
    best = 0.0
    for i in range(N_SYMMETRY_ROTATIONS):
        iou = _box_iou(RT1 @ _y_rotation(2 * math.pi * i / N_SYMMETRY_ROTATIONS), RT2,
                       scales1, scales2, mode)
        if iou > best:  # Python's max(best, iou), as published: NaN never replaces
            best = iou
    return best


def _check_last_row(rt: np.ndarray, name: str) -> None:
    if not np.allclose(rt[3], (0.0, 0.0, 0.0, 1.0), rtol=0, atol=1e-6):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {rt[3].tolist()}")


def rotation_translation_error(RT1, RT2, class_name, handle_visible=True,
                               clip: bool = False) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (cm) between two scale-folded 4x4 poses.

    R = RT[:3, :3] / cbrt(det). For y-symmetric cases (bottle, bowl, can; mug with handle hidden)
    the angle between the y axes R[:, 1], else ``arccos((tr(R1 R2^T) - 1) / 2)``. With
    ``clip=False`` (published NOCS) the arccos argument is not clipped, so an argument a rounding
    error outside [-1, 1], or a non-orthogonal R (anisotropic scale folded into RT), gives NaN;
    ``clip=True`` clips as SPD does. The translation error is ``100 ||t1 - t2||``.
    """
    RT1, RT2 = _as_rt(RT1, "RT1"), _as_rt(RT2, "RT2")
    _check_last_row(RT1, "RT1")
    _check_last_row(RT2, "RT2")
    with np.errstate(divide="ignore", invalid="ignore"):
        R1 = RT1[:3, :3] / np.cbrt(np.linalg.det(RT1[:3, :3]))
        R2 = RT2[:3, :3] / np.cbrt(np.linalg.det(RT2[:3, :3]))
        if categories.is_y_symmetric(_class_name(class_name), bool(handle_visible)):
            y1, y2 = R1[:, 1], R2[:, 1]
            cos = y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2))
        else:
            cos = (np.trace(R1 @ R2.T) - 1) / 2
        if clip:
            cos = np.clip(cos, -1.0, 1.0)
        theta = np.arccos(cos) * (180 / np.pi)
    shift = np.linalg.norm(RT1[:3, 3] - RT2[:3, 3]) * 100
    return float(theta), float(shift)


# --------------------------------------------------------------------------------------------
# Matching and AP
# --------------------------------------------------------------------------------------------

def _descending(scores: np.ndarray) -> np.ndarray:
    # np.argsort(scores)[::-1] as published, made deterministic for ties (see module docstring).
    return np.argsort(np.asarray(scores), kind="stable")[::-1]


def compute_3d_matches(gt_class_ids, gt_RTs, gt_scales, gt_handle_visibility,
                       pred_class_ids, pred_RTs, pred_scales, pred_scores,
                       iou_thresholds=IOU_THRESHOLDS, mode: str = "nocs"):
    """Greedy 3D-IoU matching of predictions to ground truths, for every IoU threshold at once.

    Args: ``gt_class_ids (G,)``, ``gt_RTs (G, 4, 4)``, ``gt_scales (G, 3)``,
    ``gt_handle_visibility (G,)``, ``pred_class_ids (P,)``, ``pred_RTs (P, 4, 4)``,
    ``pred_scales (P, 3)``, ``pred_scores (P,)``, ``iou_thresholds (T,)``.
    Returns ``gt_matches (T, G)`` (index into the score-sorted predictions or -1),
    ``pred_matches (T, P)`` (GT index per score-sorted prediction or -1), ``overlaps (P, G)``
    float32 IoUs (score-sorted rows) and ``order (P,)``: prediction indices by descending score.
    """
    check_choice(mode, "iou_mode", IOU_MODES)
    gt_class_ids = np.asarray(gt_class_ids).reshape(-1)
    pred_class_ids = np.asarray(pred_class_ids).reshape(-1)
    gt_hv = np.asarray(gt_handle_visibility).reshape(-1)
    thresholds = np.asarray(iou_thresholds, dtype=np.float64).reshape(-1)
    n_pred, n_gt, n_thr = len(pred_class_ids), len(gt_class_ids), len(thresholds)
    order = _descending(pred_scores) if n_pred else np.zeros(0, dtype=np.int64)
    overlaps = np.zeros((n_pred, n_gt), dtype=np.float32)
    for a, i in enumerate(order):
        for j in range(n_gt):
            # Published: the symmetry search needs both classes equal (and y-symmetric).
            symmetric = (int(pred_class_ids[i]) == int(gt_class_ids[j])
                         and categories.is_y_symmetric(int(gt_class_ids[j]), bool(gt_hv[j])))
            overlaps[a, j] = _symmetric_box_iou(
                _as_rt(pred_RTs[i], "pred_RTs[i]"), _as_rt(gt_RTs[j], "gt_RTs[j]"),
                _as_size(pred_scales[i], "pred_scales[i]"), _as_size(gt_scales[j], "gt_scales[j]"),
                symmetric, mode)
    gt_matches = -np.ones((n_thr, n_gt), dtype=np.int64)
    pred_matches = -np.ones((n_thr, n_pred), dtype=np.int64)
    rows = np.arange(n_thr)
    for a in range(n_pred):
        if n_gt == 0:
            break
        ixs = np.argsort(overlaps[a], kind="stable")[::-1]
        iou = overlaps[a, ixs].astype(np.float64)
        same = pred_class_ids[order[a]] == gt_class_ids[ixs]
        unmatched = gt_matches[:, ixs] < 0
        below = iou[None] < thresholds[:, None]
        above = iou[None] > thresholds[:, None]
        # Published loop: skip matched GTs; stop at the first unmatched GT below the threshold
        # (whatever its class); take it if strictly above and of the same class; else go on.
        stop = unmatched & (below | (above & same[None]))
        first = stop.argmax(axis=1)
        take = stop[rows, first] & above[rows, first]
        for t in np.flatnonzero(take):
            j = ixs[first[t]]
            gt_matches[t, j] = a
            pred_matches[t, a] = j
    return gt_matches, pred_matches, overlaps, order


def compute_rt_overlaps(gt_class_ids, gt_RTs, gt_handle_visibility, pred_RTs,
                        clip: bool = False) -> np.ndarray:
    """(P, G, 2) rotation (deg) and translation (cm) errors of every prediction-GT pair.

    The symmetry rule uses each GT's class and handle visibility, as published."""
    gt_class_ids = np.asarray(gt_class_ids).reshape(-1)
    gt_hv = np.asarray(gt_handle_visibility).reshape(-1)
    out = np.zeros((len(pred_RTs), len(gt_class_ids), 2))
    for i in range(len(pred_RTs)):
        for j in range(len(gt_class_ids)):
            out[i, j] = rotation_translation_error(pred_RTs[i], gt_RTs[j], int(gt_class_ids[j]),
                                                   gt_hv[j], clip=clip)
    return out


def compute_rt_matches(overlaps, pred_class_ids, gt_class_ids,
                       degree_thresholds=DEGREE_THRESHOLDS, shift_thresholds_cm=SHIFT_THRESHOLDS_CM,
                       nan_error: str = "pass"):
    """Greedy degree/cm matching for every (degree, shift) threshold pair at once.

    ``overlaps (P, G, 2)`` from :func:`compute_rt_overlaps`, predictions in score order. Each
    prediction takes the unmatched same-class GT with the smallest deg + cm whose errors are
    within both thresholds (inclusive). ``nan_error="pass"`` reproduces the published behaviour
    (a NaN error is never "above" a threshold, so it passes); ``"fail"`` treats NaN as infinite.
    Returns ``gt_matches (D, S, G)`` and ``pred_matches (D, S, P)`` (indices or -1).
    """
    check_choice(nan_error, "nan_error", NAN_ERROR_POLICIES)
    overlaps = np.asarray(overlaps, dtype=np.float64)
    pred_class_ids = np.asarray(pred_class_ids).reshape(-1)
    gt_class_ids = np.asarray(gt_class_ids).reshape(-1)
    deg_thr = np.asarray(degree_thresholds, dtype=np.float64).reshape(-1)
    cm_thr = np.asarray(shift_thresholds_cm, dtype=np.float64).reshape(-1)
    n_pred, n_gt = len(pred_class_ids), len(gt_class_ids)
    gt_matches = -np.ones((len(deg_thr), len(cm_thr), n_gt), dtype=np.int64)
    pred_matches = -np.ones((len(deg_thr), len(cm_thr), n_pred), dtype=np.int64)
    if n_pred == 0 or n_gt == 0:
        return gt_matches, pred_matches
    if overlaps.shape != (n_pred, n_gt, 2):
        raise ValueError(f"overlaps: expected shape {(n_pred, n_gt, 2)}, got {overlaps.shape}")
    if nan_error == "fail":
        overlaps = np.where(np.isnan(overlaps), np.inf, overlaps)
    for i in range(n_pred):
        ixs = np.argsort(overlaps[i].sum(axis=-1), kind="stable")  # NaN sums sort last
        deg, cm = overlaps[i, ixs, 0], overlaps[i, ixs, 1]
        ok_deg = ~(deg[None] > deg_thr[:, None])  # (D, G); "not above" lets NaN through
        ok_cm = ~(cm[None] > cm_thr[:, None])  # (S, G)
        same = pred_class_ids[i] == gt_class_ids[ixs]
        cand = ok_deg[:, None] & ok_cm[None] & same & (gt_matches[:, :, ixs] < 0)
        first = cand.argmax(axis=-1)
        d_idx, s_idx = np.nonzero(np.take_along_axis(cand, first[..., None], -1)[..., 0])
        j = ixs[first[d_idx, s_idx]]
        gt_matches[d_idx, s_idx, j] = i
        pred_matches[d_idx, s_idx, i] = j
    return gt_matches, pred_matches


def voc_ap(precisions, recalls) -> float:
    """VOC all-point AP from per-rank precisions and recalls (both (N,), ranks by descending score).

    Pads precision with 0 at both ends and recall with 0 and 1, takes the running maximum of
    precision from the right (the envelope) and sums ``(r_k - r_{k-1}) p_k`` over the recall steps.
    """
    p = np.concatenate([[0.0], np.asarray(precisions, dtype=np.float64).reshape(-1), [0.0]])
    r = np.concatenate([[0.0], np.asarray(recalls, dtype=np.float64).reshape(-1), [1.0]])
    if len(p) != len(r):
        raise ValueError(f"precisions and recalls differ in length: {len(p) - 2} vs {len(r) - 2}")
    p = np.maximum.accumulate(p[::-1])[::-1]
    idx = np.flatnonzero(r[:-1] != r[1:]) + 1
    return float(np.sum((r[idx] - r[idx - 1]) * p[idx]))


def _aps_from_matches(matched: np.ndarray, scores: np.ndarray, n_gt: int) -> np.ndarray:
    """AP of each row of ``matched (K, N)`` (bool, per prediction) ranked by ``scores (N,)``."""
    k, n = matched.shape
    if n == 0:
        return np.zeros(k)  # published: no predictions -> AP 0 (also when n_gt == 0)
    if n_gt == 0:
        return np.full(k, np.nan)  # published: 0/0 recalls -> NaN
    tp = np.cumsum(matched[:, _descending(scores)], axis=1)
    precisions = tp / np.arange(1, n + 1)
    recalls = tp.astype(np.float32) / n_gt  # float32, as published
    p = np.concatenate([np.zeros((k, 1)), precisions, np.zeros((k, 1))], axis=1)
    r = np.concatenate([np.zeros((k, 1)), recalls.astype(np.float64), np.ones((k, 1))], axis=1)
    p = np.maximum.accumulate(p[:, ::-1], axis=1)[:, ::-1]
    step = r[:, 1:] - r[:, :-1]
    return np.where(step != 0, step * p[:, 1:], 0.0).sum(axis=1)


def ap_from_matches(pred_matched, pred_scores, n_gt: int) -> float:
    """AP of predictions flagged TP/FP (``pred_matched (N,)`` bool) ranked by ``pred_scores (N,)``
    against ``n_gt`` ground truths (published ``compute_ap_from_matches_scores``)."""
    m = np.asarray(pred_matched, dtype=bool).reshape(1, -1)
    s = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
    if m.shape[1] != len(s):
        raise ValueError(f"pred_matched and pred_scores differ in length: {m.shape[1]} vs {len(s)}")
    return float(_aps_from_matches(m, s, int(n_gt))[0])


# --------------------------------------------------------------------------------------------
# Whole-dataset evaluation
# --------------------------------------------------------------------------------------------

def _threshold_index(values: np.ndarray, value: float) -> int:
    idx = np.flatnonzero(np.abs(values - value) < 1e-9)
    if len(idx) != 1:
        raise ValueError(f"threshold {value} is not on the grid {values.tolist()}")
    return int(idx[0])


def _none_if_nan(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


@dataclass
class Metrics:
    """NOCS-protocol APs. Rows 0..5 are the classes of :data:`CLASS_NAMES` (id = row + 1), row 6
    the mean over the classes with ground truth. AP values are fractions in [0, 1]; an absent
    class's rows are NaN (and reported absent by :meth:`summary`).

    iou_aps: (7, 101) over :data:`IOU_THRESHOLDS`. pose_aps: (7, 62, 22) over
    :data:`DEGREE_THRESHOLDS` x :data:`SHIFT_THRESHOLDS_CM` (last entries 360 deg / 100 cm).
    """

    iou_aps: np.ndarray
    pose_aps: np.ndarray
    n_gt: dict[str, int]
    n_pred: dict[str, int]
    n_images: int
    iou_mode: str
    nan_error: str
    clip_arccos: bool
    n_nan_errors: int
    iou_thresholds: np.ndarray = field(default_factory=lambda: IOU_THRESHOLDS.copy())
    degree_thresholds: np.ndarray = field(default_factory=lambda: DEGREE_THRESHOLDS.copy())
    shift_thresholds_cm: np.ndarray = field(default_factory=lambda: SHIFT_THRESHOLDS_CM.copy())

    @property
    def classes(self) -> list[str]:
        """Classes with ground truth: the classes every mean covers."""
        return [c for c in CLASS_NAMES if self.n_gt[c] > 0]

    @property
    def absent(self) -> list[str]:
        return [c for c in CLASS_NAMES if self.n_gt[c] == 0]

    def value(self, metric: str, class_name: str | None = None) -> float | None:
        """One summary metric in percent for a class (or the mean when None); None if absent."""
        check_choice(metric, "metric", SUMMARY_METRICS)
        row = MEAN_ROW if class_name is None else CLASS_NAMES.index(_class_name(class_name))
        spec = SUMMARY_METRICS[metric]
        if spec[0] == "iou":
            ap = self.iou_aps[row, _threshold_index(self.iou_thresholds, spec[1])]
        else:
            ap = self.pose_aps[row, _threshold_index(self.degree_thresholds, spec[1]),
                               _threshold_index(self.shift_thresholds_cm, spec[2])]
        return _none_if_nan(100.0 * ap)

    def summary(self) -> dict:
        """Percent values: the mean under each metric key, ``per_class`` (None if absent),
        ``classes`` (the classes every mean covers), ``absent``, counts and the options used."""
        out: dict = {m: self.value(m) for m in SUMMARY_METRICS}
        out["per_class"] = {c: ({m: self.value(m, c) for m in SUMMARY_METRICS} if self.n_gt[c] else None)
                            for c in CLASS_NAMES}
        out["classes"] = self.classes
        out["absent"] = self.absent
        out["mean_over"] = "classes with ground truth (see 'classes')"
        out["n_images"] = self.n_images
        out["n_gt"] = dict(self.n_gt)
        out["n_pred"] = dict(self.n_pred)
        out["iou_mode"] = self.iou_mode
        out["nan_error"] = self.nan_error
        out["clip_arccos"] = self.clip_arccos
        out["n_nan_errors"] = self.n_nan_errors
        return out


def ground_truth_from_label(label: dict, where: str) -> dict:
    """The ``gt_*`` arrays of a result file from an SPD label (test labels: poses, size,
    handle_visibility; poses rebuilt from scales / rotations / translations if absent).
    ``where`` names the label file in errors.

    The label is checked before anything is predicted for its frame, so a bad label is reported
    as the label's fault: non-finite poses, scales or sizes, class ids outside 1..6 and fields of
    the wrong shape raise ValueError naming ``where``, the field and the instances concerned."""
    n = len(label["instance_ids"])
    if "size" not in label:
        raise ValueError(f"{where}: label has no 'size' (NOCS-unit extents); SPD's test labels "
                         "and every label our generator writes have it")

    def take(key, tail, dtype=np.float64, value=None):
        value = label[key] if value is None else value
        try:
            return np.asarray(value, dtype=dtype).reshape((n,) + tail)
        except (TypeError, ValueError):
            got = f"shape {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
            raise ValueError(f"{where}: label[{key!r}] must hold {n} numeric entries of shape {tail}, "
                             f"got {got}") from None

    if "poses" in label:
        poses = take("poses", (4, 4))
        pose_keys = "poses"
    else:
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, :3] = take("scales", (1, 1)) * take("rotations", (3, 3))
        poses[:, :3, 3] = take("translations", (3,))
        pose_keys = "scales / rotations / translations"
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
    if len(bad):
        raise ValueError(f"{where}: the {pose_keys} of instance(s) "
                         f"{[label['instance_ids'][i] for i in bad]} hold NaN or inf")
    class_ids = take("class_ids", (), np.int64)
    unknown = sorted(set(class_ids.tolist()) - set(range(1, NUM_CLASSES + 1)))
    if unknown:
        raise ValueError(f"{where}: label class ids {unknown} are not object classes 1..{NUM_CLASSES}")
    sizes = take("size", (3,))
    bad = np.flatnonzero(~(np.isfinite(sizes) & (sizes > 0)).all(axis=1))
    if len(bad):
        raise ValueError(f"{where}: the size of instance(s) {[label['instance_ids'][i] for i in bad]} "
                         "is not finite and positive")
    return {
        "gt_class_ids": class_ids,
        "gt_bboxes": take("bboxes", (4,), np.int32),
        "gt_RTs": poses,
        "gt_scales": sizes,
        "gt_handle_visibility": take("handle_visibility", (), np.int64,
                                      label.get("handle_visibility", np.ones(n))),
    }


def evaluate(results: Sequence[dict], iou_mode: str = "nocs", nan_error: str = "pass",
             clip_arccos: bool = False) -> Metrics:
    """NOCS-protocol 3D-IoU and degree/cm APs of a list of per-image result dicts.

    ``results``: interchange dicts (see the module docstring; :func:`ssp_pose.results_io.load_results` reads them).
    ``iou_mode``: ``"nocs"`` (published, default) or ``"per_axis"``. ``nan_error``: ``"pass"``
    (published, default) or ``"fail"``. ``clip_arccos``: False as NOCS, True as SPD.
    """
    check_choice(iou_mode, "iou_mode", IOU_MODES)
    check_choice(nan_error, "nan_error", NAN_ERROR_POLICIES)
    if isinstance(results, dict):
        raise ValueError("results: expected a list of per-image dicts, got one dict")
    results = [normalise_result(r, f"results[{k}]") for k, r in enumerate(results)]
    if not results:
        raise ValueError("results: empty list")
    pose_t = _threshold_index(IOU_THRESHOLDS, IOU_POSE_THRESHOLD)
    n_d, n_s = len(DEGREE_THRESHOLDS), len(SHIFT_THRESHOLDS_CM)
    acc = {c: {"iou_m": [], "iou_s": [], "n_gt": 0, "pose_m": [], "pose_s": [], "pose_n_gt": 0,
               "n_pred": 0} for c in range(1, NUM_CLASSES + 1)}
    n_nan = 0
    for r in results:
        for c in range(1, NUM_CLASSES + 1):
            g = r["gt_class_ids"] == c
            p = r["pred_class_ids"] == c
            if not g.any() and not p.any():
                continue
            gt_ids, gt_RTs, gt_scales = r["gt_class_ids"][g], r["gt_RTs"][g], r["gt_scales"][g]
            # The published code uses handle visibility for mugs only (ones elsewhere).
            gt_hv = r["gt_handle_visibility"][g] if CLASS_NAMES[c - 1] == "mug" else np.ones(g.sum(), int)
            scores = r["pred_scores"][p]
            gm, pm, _, order = compute_3d_matches(
                gt_ids, gt_RTs, gt_scales, gt_hv, r["pred_class_ids"][p], r["pred_RTs"][p],
                r["pred_scales"][p], scores, IOU_THRESHOLDS, iou_mode)
            a = acc[c]
            a["iou_m"].append(pm >= 0)
            a["iou_s"].append(scores[order])
            a["n_gt"] += int(g.sum())
            a["n_pred"] += int(p.sum())
            # Pose metrics on the pairs matched at IoU 0.1 only.
            keep_p, keep_g = pm[pose_t] >= 0, gm[pose_t] >= 0
            pred_RTs = r["pred_RTs"][p][order][keep_p]
            errors = compute_rt_overlaps(gt_ids[keep_g], gt_RTs[keep_g], gt_hv[keep_g], pred_RTs,
                                         clip=clip_arccos)
            n_nan += int(np.isnan(errors).any(axis=-1).sum())
            _, pose_pm = compute_rt_matches(errors, np.full(len(pred_RTs), c), gt_ids[keep_g],
                                            DEGREE_THRESHOLDS, SHIFT_THRESHOLDS_CM, nan_error)
            a["pose_m"].append(pose_pm >= 0)
            a["pose_s"].append(scores[order][keep_p])
            a["pose_n_gt"] += int(keep_g.sum())

    iou_aps = np.full((NUM_CLASSES + 1, len(IOU_THRESHOLDS)), np.nan)
    pose_aps = np.full((NUM_CLASSES + 1, n_d, n_s), np.nan)
    for c in range(1, NUM_CLASSES + 1):
        a = acc[c]
        if a["n_gt"] == 0:
            continue  # absent: rows stay NaN, summary says "absent"
        iou_m = np.concatenate(a["iou_m"], axis=1) if a["iou_m"] else np.zeros((len(IOU_THRESHOLDS), 0), bool)
        iou_aps[c - 1] = _aps_from_matches(iou_m, np.concatenate(a["iou_s"]), a["n_gt"])
        pose_m = (np.concatenate(a["pose_m"], axis=-1) if a["pose_m"] else np.zeros((n_d, n_s, 0), bool))
        pose_aps[c - 1] = _aps_from_matches(pose_m.reshape(n_d * n_s, -1), np.concatenate(a["pose_s"]),
                                            a["pose_n_gt"]).reshape(n_d, n_s)
    present = [c - 1 for c in range(1, NUM_CLASSES + 1) if acc[c]["n_gt"] > 0]
    if present:
        iou_aps[MEAN_ROW] = iou_aps[present].mean(axis=0)
        pose_aps[MEAN_ROW] = pose_aps[present].mean(axis=0)
    return Metrics(
        iou_aps=iou_aps, pose_aps=pose_aps,
        n_gt={CLASS_NAMES[c - 1]: acc[c]["n_gt"] for c in acc},
        n_pred={CLASS_NAMES[c - 1]: acc[c]["n_pred"] for c in acc},
        n_images=len(results), iou_mode=iou_mode, nan_error=nan_error,
        clip_arccos=bool(clip_arccos), n_nan_errors=n_nan)


# --------------------------------------------------------------------------------------------
# Metrics JSON
# --------------------------------------------------------------------------------------------

def _nan_to_none(x):
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _json_rows(aps: np.ndarray, absent: list[str]) -> dict:
    rows = {name: ("absent" if name in absent else _nan_to_none(aps[k].tolist()))
            for k, name in enumerate(CLASS_NAMES)}
    rows["mean"] = _nan_to_none(aps[MEAN_ROW].tolist())
    return rows


def metrics_to_dict(metrics: Metrics) -> dict:
    """JSON-ready dict: the summary (absent classes as ``"absent"``), thresholds and AP arrays
    (fractions; ``iou_aps[class]`` over IoU thresholds, ``pose_aps[class][degree][shift]``)."""
    summary = metrics.summary()
    summary["per_class"] = {c: ("absent" if v is None else v) for c, v in summary["per_class"].items()}
    return {
        "summary": summary,
        "iou_thresholds": metrics.iou_thresholds.tolist(),
        "degree_thresholds": metrics.degree_thresholds.tolist(),
        "shift_thresholds_cm": metrics.shift_thresholds_cm.tolist(),
        "iou_aps": _json_rows(metrics.iou_aps, metrics.absent),
        "pose_aps": _json_rows(metrics.pose_aps, metrics.absent),
    }


def write_metrics_json(path, metrics: Metrics) -> Path:
    """Write :func:`metrics_to_dict` as JSON atomically (strict JSON: no NaN tokens)."""
    if not isinstance(metrics, Metrics):
        raise ValueError(f"metrics: expected a Metrics, got {type(metrics).__name__}")
    return atomic_write_json(path, metrics_to_dict(metrics), indent=1, allow_nan=False)
