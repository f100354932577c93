"""Tabletop segmentation from a depth image alone: the table plane by RANSAC, then the connected
regions of what stands on it.

No simulator masks: a robot has a depth camera and a person who points at the object. The task
names its target by one pixel inside it (``obs["target_pixel"]``) and its category;
:func:`mask_at_pixel` turns that pixel into the target's mask.

Frames and units: ``depth_m`` (H, W) metres, 0 = no measurement; ``K`` the (3, 3) pinhole
intrinsics (OpenCV camera frame: x right, y down, z forward); pixels (u, v) = (column, row).

The steps (scipy only):

1. back-project every valid pixel; fit the dominant plane by RANSAC (3-point hypotheses, inliers
   within ``plane_threshold_m``), refined by least squares on its inliers, its normal turned
   toward the camera;
2. keep the pixels between ``min_height_m`` and ``max_height_m`` above that plane;
3. join 8-neighbours whose depths differ by less than ``depth_jump_m`` plus three pixel
   footprints (a surface seen obliquely), and label the connected regions (``scipy.sparse.csgraph``):
   one object in front of another is cut apart, a hollow object's rim and inside stay one;
   regions under ``min_pixels`` are dropped.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from simdata.camera import check_intrinsics
from ssp_pose.refine import fit_table_plane


#: Neighbouring pixels on one surface may differ in depth by this many pixel footprints (z / fx):
#: a surface seen at up to ~70 degrees from its normal stays one region.
GRAZING_FACTOR = 3.0


def _check_depth(depth_m) -> np.ndarray:
    d = np.asarray(depth_m)
    if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
        raise ValueError(f"depth_m must be an (H, W) image, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.number):
        raise ValueError(f"depth_m must be numeric (metres), got dtype {d.dtype}")
    d = d.astype(np.float64)
    if np.any(np.isinf(d)):
        raise ValueError("depth_m holds inf values (use 0 or NaN for no measurement)")
    return np.where(np.isfinite(d) & (d > 0), d, 0.0)


def segment_tabletop(depth_m: np.ndarray, K: np.ndarray, plane_threshold_m: float = 0.006,
                     min_height_m: float = 0.008, max_height_m: float = 0.6, depth_jump_m: float = 0.01,
                     min_pixels: int | None = None, ransac_iterations: int = 200, seed: int = 0) -> np.ndarray:
    """Label the objects standing on the table in a depth image.

    Args:
        depth_m: (H, W) depth in metres, 0 (or NaN) = no measurement.
        K: (3, 3) intrinsics.
        min_pixels: smallest region kept (default: 0.02 % of the image, at least 8 pixels).

    Returns:
        (H, W) int32 labels: 0 = table / background / no depth, 1..N = regions, numbered in
        raster order of their first pixel.

    Raises:
        ValueError: bad shapes, dtypes or intrinsics, or fewer than 3 valid depth pixels.
    """
    d = _check_depth(depth_m)
    K = check_intrinsics(K)
    H, W = d.shape
    valid = d > 0
    if np.count_nonzero(valid) < 3:
        raise ValueError("depth_m has fewer than 3 valid pixels: no table plane to find")
    v, u = np.mgrid[0:H, 0:W]
    pts = np.stack([(u - K[0, 2]) * d / K[0, 0], (v - K[1, 2]) * d / K[1, 1], d], axis=-1)
    n, off = fit_table_plane(pts[valid], plane_threshold_m, ransac_iterations, seed)
    height = pts @ n + off  # > 0 toward the camera: above the table
    fg = valid & (height > min_height_m) & (height < max_height_m)
    # 8-connected regions whose neighbours' depths differ by less than the jump: a nearer object in
    # front of a farther one is cut apart, a mug's rim stays joined to its inside through its walls
    jump = depth_jump_m + GRAZING_FACTOR * d / K[0, 0]
    idx = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, H - dv), slice(max(0, -du), W - max(0, du)))
        b = (slice(dv, H), slice(max(0, du), W - max(0, -du) if du < 0 else W))
        ok = fg[a] & fg[b] & (np.abs(d[a] - d[b]) < np.minimum(jump[a], jump[b]))
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(H * W, H * W))
    _, comp = csgraph.connected_components(graph, directed=False)
    comp = comp.reshape(H, W)
    if min_pixels is None:
        min_pixels = max(8, int(round(0.0002 * H * W)))
    sizes = np.bincount(comp[fg], minlength=H * W)
    keep = fg & (sizes[comp] >= min_pixels)
    labels = np.where(keep, comp + 1, 0)
    # renumber 1..N in raster order
    uniq, first = np.unique(labels.ravel(), return_index=True)
    order = [lab for _, lab in sorted(zip(first, uniq)) if lab != 0]
    lut = np.zeros(labels.max() + 1, np.int32)
    lut[order] = np.arange(1, len(order) + 1)
    return lut[labels].astype(np.int32)


def mask_at_pixel(labels: np.ndarray, pixel_uv, max_distance_px: float = 5.0) -> np.ndarray:
    """The (H, W) bool mask of the region under pixel ``pixel_uv`` = (u, v) (column, row).

    A pixel on a region's border or just beside it (within ``max_distance_px``) selects the nearest
    region; farther from every region the mask is empty.

    Raises:
        ValueError: ``labels`` not a 2-D integer image, or the pixel not two finite numbers inside it.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be an (H, W) integer image, got shape {labels.shape}, dtype {labels.dtype}")
    uv = np.asarray(pixel_uv, dtype=np.float64).reshape(-1)
    if uv.shape != (2,) or not np.all(np.isfinite(uv)):
        raise ValueError(f"pixel_uv must be two finite numbers (u, v), got {np.asarray(pixel_uv).tolist()}")
    u, v = (int(round(x)) for x in uv)
    H, W = labels.shape
    if not (0 <= u < W and 0 <= v < H):
        raise ValueError(f"pixel_uv {(u, v)} lies outside the {W} x {H} image")
    lab = labels[v, u]
    if lab == 0:
        r = int(np.ceil(max_distance_px))
        y0, y1, x0, x1 = max(0, v - r), min(H, v + r + 1), max(0, u - r), min(W, u + r + 1)
        yy, xx = np.nonzero(labels[y0:y1, x0:x1])
        if len(yy) == 0:
            return np.zeros((H, W), bool)
        dist = np.hypot(yy + y0 - v, xx + x0 - u)
        k = int(np.argmin(dist))
        if dist[k] > max_distance_px:
            return np.zeros((H, W), bool)
        lab = labels[yy[k] + y0, xx[k] + x0]
    return labels == lab
