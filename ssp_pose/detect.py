"""Instance detection from RGB-D alone: the tabletop segmenter's class-agnostic regions, then a
small CNN that names each region's category (or "not one of the six") and scores it.

Frames and units: ``depth_m`` (H, W) metres, 0 = no measurement; ``K`` the (3, 3) pinhole
intrinsics (OpenCV camera frame: x right, y down, z forward); pixels (u, v) = (column, row).

Regions (:func:`segment_regions`, scipy only):

1. back-project every valid pixel; fit the dominant plane by RANSAC (3-point hypotheses, inliers
   within ``plane_threshold_m``), refined by least squares on its inliers, its normal turned
   toward the camera;
2. keep the pixels between ``min_height_m`` and ``max_height_m`` above that plane;
3. join 8-neighbours whose depths differ by less than ``depth_jump_m`` plus three pixel
   footprints (a surface seen obliquely), and label the connected regions (``scipy.sparse.csgraph``):
   one object in front of another is cut apart, a hollow object's rim and inside stay one;
   regions under ``min_pixels`` are dropped;
4. what a region encloses is that region's: a mug's or bowl's inside floor stands a few
   millimetres above the table (under ``min_height_m``) yet belongs to the object, and so do its
   inside walls (seen from straight above, cut off the rim by their depth jump) and the pixels
   the sensor lost inside it; regions then grow a few pixels into the pixels without depth
   around them (the sensor drops grazing surfaces at silhouettes).

Candidates (:func:`candidate_masks`): every region and the union of every two neighbouring
regions (a mug seen into its opening comes apart into rim and inside at their depth jump).

Classes (:class:`Detector`): each candidate's RGB-D crop (:func:`region_crop`: colour, depth relative
to the region's median, the region's mask, at ``CROP`` x ``CROP`` pixels) and a few metric
features of its points (:func:`region_features`: extents, height above the table, distance) go
through the classifier (:func:`build_classifier`); class 0 is "not one of the six" (distractors,
fragments, merged objects). The score of a candidate is its class's softmax probability times the
predicted mask IoU (a second head, trained on each candidate's IoU with its object); candidates
are taken greedily by score, none sharing a region with one taken before
(:func:`detections_from_probs`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from simdata.camera import check_intrinsics
from ssp_pose.refine import fit_table_plane


#: Neighbouring pixels on one surface may differ in depth by this many pixel footprints (z / fx):
#: a surface seen at up to ~70 degrees from its normal stays one region.
GRAZING_FACTOR = 3.0
#: Pixels nearer the table plane than this (metres) are the table's: above the sensor's noise at
#: a metre, below most objects' bottoms seen from the side (chosen on the val split: 8 mm lost
#: the lower parts of toppled mugs).
MIN_HEIGHT_M = 0.005
#: Regions this close (pixels) are neighbours: their union is a candidate too.
NEIGHBOUR_PX = 2
#: Pixels a region grows into the no-depth pixels around it.
GROW_PX = 3
#: The shipped detector (``scripts/train_detector.py``; card: checkpoints/DETECTOR_CARD.md).
SHIPPED_DETECTOR = Path(__file__).resolve().parent / "checkpoints" / "detector.pt"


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


def _dot3(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """p (..., 3) . n (3,), elementwise (no BLAS threads)."""
    return p[..., 0] * n[0] + p[..., 1] * n[1] + p[..., 2] * n[2]


@dataclass
class Regions:
    """A tabletop segmentation: ``labels`` (H, W) int32 (0 = table / background, 1..N regions),
    ``points`` (H, W, 3) camera-frame metres (0 where no depth), ``height_m`` (H, W) above the
    table plane (n . p + d, ``plane`` = (n, d))."""

    labels: np.ndarray
    points: np.ndarray
    height_m: np.ndarray
    plane: tuple[np.ndarray, float]


def segment_regions(depth_m: np.ndarray, K: np.ndarray, plane_threshold_m: float = 0.006,
                    min_height_m: float = MIN_HEIGHT_M, max_height_m: float = 0.6, depth_jump_m: float = 0.01,
                    min_pixels: int | None = None, ransac_iterations: int = 200, seed: int = 0,
                    grow_px: int = GROW_PX) -> Regions:
    """Segment the objects standing on the table (steps 1-4 of the module docstring).

    Args:
        depth_m: (H, W) depth in metres, 0 (or NaN) = no measurement.
        K: (3, 3) intrinsics.
        min_pixels: smallest region kept (default: 0.02 % of the image, at least 8 pixels).
        grow_px: how far a region grows into the pixels without depth around it.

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
    height = np.where(valid, _dot3(pts, n) + off, 0.0)  # > 0 toward the camera: above the table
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
    labels = _fill_enclosed(labels)
    labels = _grow_into(labels, ~valid, grow_px)
    # renumber 1..N in raster order
    uniq, first = np.unique(labels.ravel(), return_index=True)
    order = [lab for _, lab in sorted(zip(first, uniq)) if lab != 0]
    lut = np.zeros(labels.max() + 1, np.int32)
    lut[order] = np.arange(1, len(order) + 1)
    return Regions(lut[labels].astype(np.int32), pts, height, (n, off))


def segment_tabletop(depth_m: np.ndarray, K: np.ndarray, **kwargs) -> np.ndarray:
    """Label the objects standing on the table in a depth image (:func:`segment_regions`'s labels).

    Returns:
        (H, W) int32 labels: 0 = table / background / no depth, 1..N = regions, numbered in
        raster order of their first pixel.
    """
    return segment_regions(depth_m, K, **kwargs).labels


def _fill_enclosed(labels: np.ndarray) -> np.ndarray:
    """Give everything a region encloses to that region (larger regions first): a cavity's floor
    under the table threshold, the lower inside walls that a view from straight above cuts off the
    rim by their depth jump, the sensor's dropouts inside an object."""
    out = labels.copy()
    ids, sizes = np.unique(labels[labels > 0], return_counts=True)
    for q in ids[np.argsort(-sizes, kind="stable")]:
        m = out == q
        if not m.any():
            continue  # taken by an enclosing region
        ys, xs = np.nonzero(m)
        win = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        inside = ndimage.binary_fill_holes(m[win]) & ~m[win]
        if inside.any():
            out[win][inside] = q
    return out


def _grow_into(labels: np.ndarray, allowed: np.ndarray, steps: int) -> np.ndarray:
    """Grow the regions ``steps`` pixels (8-neighbours) into the ``allowed`` unlabelled pixels."""
    out = labels.copy()
    for _ in range(steps):
        grown = ndimage.grey_dilation(out, size=(3, 3))
        take = (out == 0) & allowed & (grown > 0)
        if not take.any():
            break
        out[take] = grown[take]
    return out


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


# --------------------------------------------------------------------------------------------
# Region crops and features
# --------------------------------------------------------------------------------------------

#: Side of a region's crop (pixels) and the margin around its box (share of the box's side).
CROP = 64
CROP_MARGIN = 0.15
#: Depth channel: (depth - the region's median) / DEPTH_SCALE_M, clipped to +-2.
DEPTH_SCALE_M = 0.1
#: Channels of a crop: colour (3), relative depth, depth valid, region mask.
CROP_CHANNELS = 6
#: Metric features of a region's points (:func:`region_features`).
NUM_FEATURES = 7


def region_box(mask: np.ndarray) -> np.ndarray:
    """[y1, x1, y2, x2] of a (H, W) bool mask (the NOCS ``rois`` convention, y2/x2 exclusive)."""
    ys, xs = np.nonzero(mask)
    return np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], np.int64)


def region_crop(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The (CROP_CHANNELS, CROP, CROP) float32 input of one region: a square window around its box
    (``CROP_MARGIN`` on each side), colour in [0, 1], depth relative to the region's median depth
    (``DEPTH_SCALE_M`` units, clipped to +-2, 0 without depth), depth validity, the region's mask."""
    import cv2

    H, W = mask.shape
    y1, x1, y2, x2 = region_box(mask)
    side = max(y2 - y1, x2 - x1) * (1 + 2 * CROP_MARGIN)
    cy, cx = (y1 + y2) / 2, (x1 + x2) / 2
    # an affine warp of the window (padding outside the image with zeros)
    s = CROP / side
    M = np.array([[s, 0, CROP / 2 - s * cx], [0, s, CROP / 2 - s * cy]], np.float32)
    flags = dict(dsize=(CROP, CROP), borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    col = cv2.warpAffine(np.ascontiguousarray(rgb), M, flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                         **flags).astype(np.float32) / 255.0
    win_d, win_m = depth_m[y1:y2, x1:x2], mask[y1:y2, x1:x2]
    seen = win_d[win_m & (win_d > 0)]
    med = float(np.median(seen)) if len(seen) else 0.0
    d = cv2.warpAffine(depth_m.astype(np.float32), M, flags=cv2.INTER_NEAREST, **flags)
    ok = d > 0
    rel = np.where(ok, np.clip((d - med) / DEPTH_SCALE_M, -2, 2), 0).astype(np.float32)
    m = cv2.warpAffine(mask.astype(np.float32), M, flags=cv2.INTER_LINEAR, **flags)
    return np.concatenate([col.transpose(2, 0, 1), rel[None], ok[None].astype(np.float32), m[None]], 0)


def region_features(regions: Regions, mask: np.ndarray) -> np.ndarray:
    """(NUM_FEATURES,) float32 metric features of a region: its points' extents along their three
    principal axes (5-95 % spread, metres), their highest and median height above the table,
    their median distance to the camera (metres) and log10 of its pixel count."""
    y1, x1, y2, x2 = region_box(mask)
    win = (slice(y1, y2), slice(x1, x2))
    sel = mask[win] & (regions.points[win][..., 2] > 0)
    pts = regions.points[win][sel]
    if len(pts) < 3:
        ext, top, mid, dist = np.zeros(3), 0.0, 0.0, 0.0
    else:
        c = pts - np.median(pts, 0)
        axes = np.linalg.svd(c[:: max(1, len(c) // 2000)], full_matrices=False)[2]
        proj = c @ axes.T
        ext = np.percentile(proj, 95, 0) - np.percentile(proj, 5, 0)
        h = regions.height_m[win][sel]
        top, mid, dist = np.percentile(h, 98), np.median(h), np.median(pts[:, 2])
    return np.array([*ext, top, mid, dist, np.log10(max(1, mask[win].sum()))], np.float32)


def candidate_masks(labels: np.ndarray) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """The candidate instance masks of a segmentation: every region, and the union of every two
    neighbouring regions (within ``NEIGHBOUR_PX``; what the union encloses included): a mug seen
    into its opening, cut into rim and inside by their depth jump, is one object again.

    Returns:
        masks (M, H, W) bool and, per candidate, the region labels it is made of.
    """
    n = int(labels.max())
    H, W = labels.shape
    parts: list[tuple[int, ...]] = [(i,) for i in range(1, n + 1)]
    masks = [labels == i for i in range(1, n + 1)]
    r = NEIGHBOUR_PX
    for i in range(1, n + 1):
        ys, xs = np.nonzero(masks[i - 1])
        win = (slice(max(0, ys.min() - r), min(H, ys.max() + r + 1)),
               slice(max(0, xs.min() - r), min(W, xs.max() + r + 1)))
        near = ndimage.binary_dilation(masks[i - 1][win], np.ones((2 * r + 1, 2 * r + 1), bool))
        for j in np.unique(labels[win][near]):
            if j > i:
                union = masks[i - 1] | masks[j - 1]
                ys2, xs2 = np.nonzero(union)
                w2 = (slice(ys2.min(), ys2.max() + 1), slice(xs2.min(), xs2.max() + 1))
                union[w2] |= ndimage.binary_fill_holes(union[w2])
                masks.append(union)
                parts.append((i, int(j)))
    return (np.stack(masks) if masks else np.zeros((0, H, W), bool)), parts


def candidates_code() -> str:
    """The source of everything that makes a frame's candidates and their inputs, and its
    constants: what a cache of region samples must have been built with."""
    import inspect

    funcs = (_check_depth, _dot3, fit_table_plane, segment_regions, _fill_enclosed, _grow_into, candidate_masks,
             region_box, region_crop, region_features, region_inputs)
    consts = (GRAZING_FACTOR, MIN_HEIGHT_M, NEIGHBOUR_PX, GROW_PX, CROP, CROP_MARGIN, DEPTH_SCALE_M)
    return "".join(inspect.getsource(f) for f in funcs) + repr(consts)


def region_inputs(rgb: np.ndarray, depth_m: np.ndarray, regions: Regions):
    """Crops (M, CROP_CHANNELS, CROP, CROP), features (M, NUM_FEATURES), masks (M, H, W) and parts
    (:func:`candidate_masks`) of every candidate of ``regions``."""
    masks, parts = candidate_masks(regions.labels)
    n = len(masks)
    crops = np.stack([region_crop(rgb, depth_m, m) for m in masks]) if n else \
        np.zeros((0, CROP_CHANNELS, CROP, CROP), np.float32)
    feats = np.stack([region_features(regions, m) for m in masks]) if n else \
        np.zeros((0, NUM_FEATURES), np.float32)
    return crops, feats, masks, parts


# --------------------------------------------------------------------------------------------
# The classifier
# --------------------------------------------------------------------------------------------

#: Feature normalisation (metres, log pixels): typical value and spread of each feature.
FEATURE_MEAN = (0.12, 0.08, 0.04, 0.12, 0.05, 0.6, 3.5)
FEATURE_STD = (0.08, 0.05, 0.03, 0.08, 0.04, 0.2, 0.5)


def _torch():
    import torch
    return torch


def build_classifier(width: int = 32):
    """:class:`RegionClassifier`: the (B, CROP_CHANNELS, CROP, CROP) crop averaged down 2x, four
    stride-2 3x3 conv blocks (width, 2w, 4w, 4w channels; BatchNorm, ReLU), global average pooling, the
    normalised metric features concatenated, one hidden layer, then ``1 + NUM_CATEGORIES`` class
    logits (0 = not one of the six) and one mask-IoU logit. Returns ``(B, 7)``, ``(B,)``."""
    torch = _torch()
    nn = torch.nn
    from simdata.categories import NUM_CATEGORIES

    class RegionClassifier(nn.Module):
        def __init__(self):
            super().__init__()
            chans = [CROP_CHANNELS, width, 2 * width, 4 * width, 4 * width]
            layers = []
            for a, b in zip(chans[:-1], chans[1:]):
                layers += [nn.Conv2d(a, b, 3, 2, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True),
                           nn.Conv2d(b, b, 3, 1, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True)]
            # the crop is averaged down 2x first: on this CPU the classifier's work is the budget
            self.encoder = nn.Sequential(nn.AvgPool2d(2), *layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.register_buffer("feat_mean", torch.tensor(FEATURE_MEAN))
            self.register_buffer("feat_std", torch.tensor(FEATURE_STD))
            self.head = nn.Sequential(nn.Linear(chans[-1] + NUM_FEATURES, 128), nn.ReLU(inplace=True),
                                      nn.Dropout(0.2), nn.Linear(128, 1 + NUM_CATEGORIES + 1))
            self.width = width

        def forward(self, crops, feats):
            f = (feats - self.feat_mean) / self.feat_std
            out = self.head(torch.cat([self.encoder(crops), f], 1))
            return out[:, :-1], out[:, -1]

    return RegionClassifier()


class Detector:
    """Instances of the six categories in one RGB-D frame.

    ``detect(rgb, depth_mm, K)`` returns a dict: ``masks`` (N, H, W) bool, ``class_ids`` (N,)
    int64 in 1..6, ``scores`` (N,) float64 in (0, 1], ``rois`` (N, 4) int64 [y1, x1, y2, x2],
    ordered by decreasing score; regions the classifier calls "not one of the six", or that score
    under ``min_score``, are left out.

    Args:
        model: a :func:`build_classifier` network (eval mode is set here).
        min_score: the lowest score reported.
        num_threads: torch CPU threads (None: torch's default).
    """

    def __init__(self, model, min_score: float = 0.05, num_threads: int | None = None):
        if not (0 <= min_score < 1):
            raise ValueError(f"min_score must be in [0, 1), got {min_score!r}")
        self.model = model.eval()
        self.min_score = float(min_score)
        self.num_threads = num_threads

    @classmethod
    def from_checkpoint(cls, path=None, **kwargs) -> "Detector":
        """Load ``{"width", "model"}`` (weights only); ``path`` None: the shipped detector."""
        torch = _torch()
        path = Path(path) if path is not None else SHIPPED_DETECTOR
        if not path.is_file():
            raise ValueError(f"{path}: detector checkpoint not found")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            model = build_classifier(int(ckpt["width"]))
            model.load_state_dict({k: v.float() for k, v in ckpt["model"].items()})
        except Exception as e:  # a truncated file, another checkpoint kind
            raise ValueError(f"{path}: not a detector checkpoint ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from None
        return cls(model, **kwargs)

    def classify(self, crops: np.ndarray, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Class probabilities (N, 7) and predicted mask IoUs (N,) of region inputs."""
        torch = _torch()
        if len(crops) == 0:
            return np.zeros((0, 7)), np.zeros(0)
        prev = torch.get_num_threads()
        if self.num_threads:
            torch.set_num_threads(self.num_threads)
        try:
            with torch.inference_mode():
                logits, iou = self.model(torch.from_numpy(np.ascontiguousarray(crops, np.float32)),
                                         torch.from_numpy(np.ascontiguousarray(feats, np.float32)))
        finally:
            torch.set_num_threads(prev)
        return torch.softmax(logits, 1).double().numpy(), torch.sigmoid(iou).double().numpy()

    def detect(self, rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, return_labels: bool = False):
        """Detect the instances of one frame (see the class docstring). ``rgb`` (H, W, 3) uint8,
        ``depth_mm`` (H, W) millimetres (0 = no depth), ``K`` (3, 3). With ``return_labels`` also
        the segmenter's (H, W) region labels (every region, of the six categories or not)."""
        rgb = np.asarray(rgb)
        depth_m = np.asarray(depth_mm, dtype=np.float64) / 1000.0
        if rgb.shape != depth_m.shape + (3,):
            raise ValueError(f"rgb {rgb.shape} and depth {depth_m.shape} differ in size (rgb must be (H, W, 3))")
        regions = segment_regions(depth_m, K)
        crops, feats, masks, parts = region_inputs(rgb, depth_m, regions)
        probs, iou = self.classify(crops, feats)
        det = detections_from_probs(masks, probs, iou, self.min_score, parts)
        return (det, regions.labels) if return_labels else det


def detections_from_probs(masks: np.ndarray, probs: np.ndarray, iou: np.ndarray, min_score: float,
                          parts: list[tuple[int, ...]] | None = None) -> dict:
    """The detection dict of :meth:`Detector.detect` from candidate masks (M, H, W), class
    probabilities (M, 7), predicted IoUs (M,) and the regions each candidate is made of
    (``parts``; None: disjoint candidates). A candidate whose likeliest class is an object class
    scores that class's probability times its IoU; these are taken greedily by score, each only
    if none of its regions is taken yet, down to ``min_score``. Candidates likeliest "not one of
    the six" take nothing: a union of two objects leaves its parts free."""
    H, W = masks.shape[1:]
    m = len(probs)
    parts = [(k,) for k in range(m)] if parts is None else parts
    cls = np.argmax(probs, 1) if m else np.zeros(0, np.int64)
    score = probs[np.arange(m), cls] * iou if m else np.zeros(0)
    taken, keep = set(), []
    for k in np.argsort(-score, kind="stable"):
        if cls[k] > 0 and score[k] >= min_score and taken.isdisjoint(parts[k]):
            taken.update(parts[k])
            keep.append(int(k))
    keep = np.array(keep, np.int64)
    return {"masks": masks[keep].astype(bool).reshape(len(keep), H, W),
            "class_ids": cls[keep].astype(np.int64), "scores": score[keep].astype(np.float64),
            "rois": np.stack([region_box(mk) for mk in masks[keep]]) if len(keep) else np.zeros((0, 4), np.int64)}
