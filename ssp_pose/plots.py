"""Figures of the NOCS-protocol evaluation: AP-vs-threshold curves and pose overlays.

* :func:`plot_precision_curves`: the three panels of NOCS/SPD (and the SSP-Pose paper's Fig. 4):
  AP against the 3D-IoU threshold, the rotation threshold (translation ignored: the 100 cm
  sentinel) and the translation threshold (rotation ignored: the 360 deg sentinel); one line per
  class with ground truth, plus the mean (dashed). Written as PNG with matplotlib's Agg canvas
  (``matplotlib.figure.Figure`` directly: no pyplot, no global backend switch).
* :func:`draw_pose_overlay`: GT and predicted 3D boxes and object axes projected with K onto an
  RGB image, in the published drawing style (bottom face darker, pillars mid, top face full
  colour; axes x red, y green, z blue, of length 0.3 in NOCS units).

Poses are camera-from-object 4x4 with the scale folded in and sizes in NOCS units, as in
:mod:`ssp_pose.evaluate`; the camera frame is OpenCV's (x right, y down, z forward).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from simdata.utils.atomic import atomic_savefig
from simdata.utils.checks import check_array, check_shape
from ssp_pose.evaluate import CLASS_NAMES, MEAN_ROW, Metrics, get_3d_bbox, transform_coordinates_3d

#: Box edges as corner-index pairs of :func:`ssp_pose.evaluate.get_3d_bbox`.
BOTTOM_EDGES = ((4, 5), (5, 7), (7, 6), (6, 4))
PILLAR_EDGES = ((0, 4), (1, 5), (2, 6), (3, 7))
TOP_EDGES = ((0, 1), (1, 3), (3, 2), (2, 0))
AXIS_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x, y, z in RGB
_CLASS_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:pink", "tab:olive", "tab:purple")


def plot_precision_curves(metrics: Metrics, path, title: str | None = None, dpi: int = 120) -> Path:
    """Write the AP-vs-threshold figure (3D IoU, rotation, translation) of ``metrics`` as PNG.

    Absent classes (no ground truth) are left out; the legend names the classes the mean covers.
    Returns the path written (atomically)."""
    if not isinstance(metrics, Metrics):
        raise ValueError(f"metrics: expected a Metrics, got {type(metrics).__name__}")
    n_deg = len(metrics.degree_thresholds) - 1  # drop the 360 deg sentinel
    n_cm = len(metrics.shift_thresholds_cm) - 1  # drop the 100 cm sentinel
    fig = Figure(figsize=(10, 3.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3, sharey=True)
    panels = (
        (axes[0], "3D IoU", "IoU threshold (%)", 100 * metrics.iou_thresholds,
         lambda row: metrics.iou_aps[row], (0, 100)),
        (axes[1], "Rotation", "rotation threshold (deg)", metrics.degree_thresholds[:n_deg],
         lambda row: metrics.pose_aps[row, :n_deg, -1], (0, 60)),
        (axes[2], "Translation", "translation threshold (cm)", metrics.shift_thresholds_cm[:n_cm],
         lambda row: metrics.pose_aps[row, -1, :n_cm], (0, 10)),
    )
    for ax, name, xlabel, x, curve, xlim in panels:
        for k, cls in enumerate(CLASS_NAMES):
            if cls in metrics.classes:
                ax.plot(x, 100 * curve(k), color=_CLASS_COLORS[k], label=cls)
        if metrics.classes:
            ax.plot(x, 100 * curve(MEAN_ROW), color="black", linestyle="--", label="mean")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_xlim(*xlim)
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.4)
    axes[0].set_ylabel("AP (%)")
    if metrics.classes:
        axes[2].legend(loc="lower right", fontsize="small")
    else:
        axes[1].text(30, 50, "no class has ground truth", ha="center")
    suffix = f" [{metrics.iou_mode} IoU]"
    fig.suptitle((title or "NOCS-protocol AP") + suffix, fontsize=11)
    fig.tight_layout()
    return atomic_savefig(path, fig, dpi=dpi)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of (3, N) camera-frame points with intrinsics K (3, 3): (N, 2) pixels."""
    points_cam = check_array(points_cam, "points_cam", (3, None), finite=False)
    uvw = check_array(K, "K", (3, 3), finite=False) @ points_cam
    return (uvw[:2] / uvw[2]).T


def _check_poses(RTs, scales, name: str) -> tuple[np.ndarray, np.ndarray]:
    RTs = np.asarray(RTs, dtype=np.float64).reshape(-1, 4, 4) if np.size(RTs) else np.zeros((0, 4, 4))
    scales = np.asarray(scales, dtype=np.float64).reshape(-1, 3) if np.size(scales) else np.zeros((0, 3))
    if len(RTs) != len(scales):
        raise ValueError(f"{name}: {len(RTs)} RTs but {len(scales)} scales")
    return RTs, scales


def _pt(uv) -> tuple[int, int]:
    return int(round(float(uv[0]))), int(round(float(uv[1])))


def _draw_one(img, K, RT, size, color, thickness, draw_axes, axis_length) -> bool:
    corners = transform_coordinates_3d(get_3d_bbox(size), RT)
    axes = transform_coordinates_3d(axis_length * np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), RT)
    if corners[2].min() <= 1e-6 or (draw_axes and axes[2].min() <= 1e-6):
        return False  # behind the camera: not projectable
    uv = project_points(corners, K)
    color = tuple(int(c) for c in color)
    for shade, edges in ((0.3, BOTTOM_EDGES), (0.6, PILLAR_EDGES), (1.0, TOP_EDGES)):
        c = tuple(int(v * shade) for v in color)
        for i, j in edges:
            cv2.line(img, _pt(uv[i]), _pt(uv[j]), c, thickness)
    if draw_axes:
        a = project_points(axes, K)
        for k in range(3):
            cv2.line(img, _pt(a[0]), _pt(a[k + 1]), AXIS_COLORS[k], thickness)
    return True


def draw_pose_overlay(rgb, K, gt_RTs, gt_scales, pred_RTs, pred_scales,
                      gt_color=(0, 255, 0), pred_color=(255, 0, 0), thickness: int = 2,
                      draw_axes: bool = True, axis_length: float = 0.3) -> np.ndarray:
    """Draw GT and predicted 3D boxes (and object axes) on a copy of an RGB image.

    rgb: (H, W, 3) uint8. K: (3, 3) intrinsics. gt_RTs / pred_RTs: (N, 4, 4) scale-folded poses,
    gt_scales / pred_scales: (N, 3) NOCS-unit sizes (either set may be empty). Predictions are
    drawn over the ground truth. ``axis_length`` is in NOCS units (0.3, as published). An instance
    with a point at or behind the camera plane is skipped with a warning. Returns the new image.
    """
    img = check_shape(np.asarray(rgb), "rgb", ("H", "W", 3))
    if img.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {img.dtype}")
    K = check_array(K, "K", (3, 3))
    out = np.ascontiguousarray(img.copy())
    for name, RTs, scales, color in (("gt", gt_RTs, gt_scales, gt_color),
                                     ("pred", pred_RTs, pred_scales, pred_color)):
        RTs, scales = _check_poses(RTs, scales, name)
        for k in range(len(RTs)):
            if not _draw_one(out, K, RTs[k], scales[k], color, thickness, draw_axes, axis_length):
                warnings.warn(f"draw_pose_overlay: {name} instance {k} is behind the camera; skipped",
                              stacklevel=2)
    return out
