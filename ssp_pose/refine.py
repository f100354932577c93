"""Depth refinement of a category-level pose: fit the category prior to the instance's own depth
points (ours, not the paper's; ``Predictor(..., refine="icp")``).

A category-level estimate is often a centimetre, a few degrees or a fifth of the size off; the
depth image the network saw holds the evidence to do better. :func:`refine_pose` fits the shipped
category prior (``simdata.prior``), scaled to the estimated box, to the instance's observed points
by a robust ICP over a small pose correction and a per-axis log-scale (x and z tied for
y-symmetric categories), all in the camera frame (OpenCV: x right, y down, z forward, metres):

* correspondences: each observed point to its nearest model point (the right direction for a
  partial view: the model's hidden side is never asked to match anything), and each model point
  visible from the camera (hidden point removal) to its nearest observed point, so the fit cannot
  grow where the camera sees nothing;
* support: with the table plane given (:func:`fit_table_plane` on the frame's background pixels)
  and the instance resting on it (its lowest observed points within ``SUPPORT_GAP_M`` of the
  plane, none far below it), the fit's lowest points lie on the plane and its highest ones as high
  as the observed top. An object held in a hand or seen without its support is refined without
  that term, and the result says so (``plane`` False);
* step: Gauss-Newton with soft-L1 weights (iteratively reweighted least squares: depth outliers
  and prior/instance shape differences do not drag the fit), with weak penalties that keep the
  rotation and scale near the start where the view does not constrain them;
* trust region: a fit moves its start by at most ``max_turn_deg`` (5 degrees) and ``max_shift_m``
  (2 cm). A local fit is a precision step; bounded so, it cannot make a pose worse by more than
  that (the rotation and translation errors change by at most the correction), and the mean
  prior's shape, which differs from the instance's, cannot drag a pose away;
* kept axes: for bowls and cans (:data:`KEEP_AXIS`) the fit keeps the estimate's symmetry axis
  and refines translation, size and the (meaningless) turn about it: the mean prior's shape, not
  the instance's, is what tilted their fitted axes (bowls' 5°2cm fell from 66 to 46 on val); a
  bottle's long body holds its axis and the fit corrects it;
* hypotheses: a category-level estimate of a y-symmetric object is sometimes off by a quarter or
  half turn (a lying bottle taken for standing, a bottle upside down) which no local fit undoes;
  where the unturned fit leaves the view badly explained (below ``TRY_TURNS_BELOW``), the fit also
  starts from the estimate turned so (:data:`HYPOTHESES`);
* evidence: every candidate (the estimate itself, the unturned fit, each turned fit) is scored on
  what the view shows: the share of observed points within ``EXPLAIN_TOL_M`` of the model
  surface, and, with the depth image, the share of model points in free space (a model point that
  projects onto a measured pixel while lying more than ``FREE_SPACE_TOL_M`` in front of the
  measured depth is impossible: the camera saw through it). A turned fit wins only with clearly
  better evidence (``switch_margin``), and the refinement replaces the estimate only when its
  evidence is no worse than the estimate's and its robust cost lower: the estimator's own answer
  is the default.

Frames: ``p = R (c * size / (2 max|c|)) + t`` for a prior point ``c``, i.e. the estimator's frame
(mugs body-centred as SPD's).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from simdata import categories
from ssp_pose.evaluate import compute_3d_iou

#: The Predictor's refinement stages: none (the network's pose), or ``icp`` (:func:`refine_pose`).
REFINE_MODES = ("none", "icp")
#: The Predictor's default (``Predictor(..., refine=...)``, ``--refine``).
DEFAULT_REFINE = "icp"
#: The robust loss's scale (m): residuals beyond it count linearly.
LOSS_SCALE_M = 0.004
#: A model point this far (m) in front of the measured depth on its pixel is in free space.
FREE_SPACE_TOL_M = 0.01
#: An observed point within this (m), plus 2 % of the box diagonal, of a model point is explained.
EXPLAIN_TOL_M = 0.006
#: The instance rests on the plane when its lowest observed points are within this (m) of it.
SUPPORT_GAP_M = 0.03
#: Evidence of a candidate: explained share - VIOLATION_WEIGHT * free-space share.
VIOLATION_WEIGHT = 2.0
#: Turned starts are tried only when the unturned fit explains less than this share of the view.
TRY_TURNS_BELOW = 0.9
#: Turns of the up (y) axis onto every other object axis: (axis, degrees) in the object frame.
_UP_TURNS = ((None, 0.0), ("x", 180.0), ("x", 90.0), ("x", -90.0), ("z", 90.0), ("z", -90.0))
#: Starting turns per category, each ((tilt axis, degrees), yaw about y in degrees), applied as
#: R0 @ R_tilt @ R_y(yaw): for the y-symmetric categories the up axis on each of the six axis
#: directions (a lying bottle taken for standing, one upside down). Cameras, mugs and laptops have
#: none: on val their turned fits (quarter and half turns about y) won by the view's evidence were
#: wrong as often as right (cameras: 7 of 7 wrong).
HYPOTHESES = {c: tuple((turn, 0.0) for turn in _UP_TURNS) for c in ("bottle", "bowl", "can")}
#: Categories whose axis the fit keeps (``keep_axis``): the unturned fit refines their translation,
#: size and turn about the axis only. On val the fitted mean prior tilted bowls' axes by a few
#: degrees (5°2cm 66 -> 46) and cans' a little, while it corrected bottles'.
KEEP_AXIS = ("bowl", "can")
#: Weight of the soft prior on tilting a kept axis (``rot_weight`` holds the other turns): so
#: strong that the fit does not tilt it.
AXIS_WEIGHT = 1000.0
#: Bound of the fit's per-axis log-scale change.
MAX_LOG_SCALE = np.log(1.5)


@dataclass
class RefineResult:
    """The refined pose (camera frame) and how the fit went."""

    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    accepted: bool  # False: too few points, or no fit with evidence as good as the estimate's
    plane: bool  # the support term was used (a table plane under the instance)
    hypothesis: str  # the starting turn of the result ("none": unturned; e.g. "x+180 y+90")
    num_points: int
    cost: float = float("nan")  # mean robust cost per observed point (soft-L1 units), result
    cost_initial: float = float("nan")  # the same for the estimate as given
    evidence: dict = field(default_factory=dict)  # explained / free_space shares, estimate and result

    def summary(self) -> dict:
        """JSON-ready summary (the ``refine`` field of a Predictor result)."""
        out = {"plane": self.plane, "accepted": self.accepted, "hypothesis": self.hypothesis,
               "num_points": self.num_points, "cost": _finite(self.cost), "cost_initial": _finite(self.cost_initial)}
        out.update({k: _finite(v) for k, v in self.evidence.items()})
        return out


def _finite(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def fit_table_plane(points: np.ndarray, threshold_m: float = 0.006, iterations: int = 200,
                    seed: int = 0, max_points: int = 20000) -> tuple[np.ndarray, float]:
    """Dominant plane of ``points`` (N, 3) by RANSAC, refined by least squares on its inliers:
    (n (3,), d) with n . p + d = 0, |n| = 1, n toward the origin (the camera). Deterministic for a
    seed. Raises ValueError for fewer than 3 points or collinear ones."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"points must be (N >= 3, 3), got shape {pts.shape}")
    rng = np.random.default_rng(seed)
    sample = pts[rng.choice(len(pts), max_points, replace=False)] if len(pts) > max_points else pts
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int(np.count_nonzero(np.abs(sample @ n - n @ a) < threshold_m))
        if count > best_count:
            best, best_count = (n, -n @ a), count
    if best is None:
        raise ValueError("fit_table_plane: the points are collinear, no plane")
    n, d = best
    inliers = pts[np.abs(pts @ n + d) < threshold_m]
    if len(inliers) >= 3:
        centre = inliers.mean(0)
        n = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
        d = -n @ centre
    if d < 0:  # the camera (origin) on the positive side
        n, d = -n, -d
    return n, float(d)


def _visible(points: np.ndarray, viewpoint: np.ndarray, radius_factor: float = 100.0) -> np.ndarray:
    """Indices of ``points`` visible from ``viewpoint``: hidden point removal (Katz, Tal and
    Basri 2007), spherical flipping about the viewpoint and the convex hull of the result."""
    d = points - viewpoint
    norm = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    flipped = d + 2 * (norm.max() * radius_factor - norm) * d / norm
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        return np.arange(len(d))
    return np.sort(hull.vertices[hull.vertices < len(d)])


def _model_points(prior: np.ndarray, size: np.ndarray) -> np.ndarray:
    half = np.maximum(np.abs(prior).max(0), 1e-6)
    return prior * (np.asarray(size) / (2 * half))


def _turn(hypothesis) -> tuple[np.ndarray, str]:
    (axis, deg), yaw = hypothesis
    R = np.eye(3) if axis is None else Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    R = R @ Rotation.from_euler("y", yaw, degrees=True).as_matrix()
    name = " ".join(p for p in ((f"{axis}{deg:+.0f}" if axis else ""), (f"y{yaw:+.0f}" if yaw else "")) if p)
    return R, name or "none"


def _skew(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices [q]x."""
    z = np.zeros(len(q))
    return np.stack([np.stack([z, -q[:, 2], q[:, 1]], -1), np.stack([q[:, 2], z, -q[:, 0]], -1),
                     np.stack([-q[:, 1], q[:, 0], z], -1)], 1)


class _Fit:
    """Robust ICP in one frame (the support frame: +z up from the plane; or the camera's): a
    Gauss-Newton step with soft-L1 weights (iteratively reweighted least squares) over a rotation
    increment (right-multiplied), a translation and per-axis log-scales (x and z tied for
    y-symmetric categories), correspondences renewed each iteration."""

    def __init__(self, model, points, tie_xz, rot_weight, scale_weight, support_weight, viewpoint, supported,
                 max_turn, max_shift, axis_weight=None):
        self.max_turn, self.max_shift = max_turn, max_shift
        self.model, self.points, self.tie_xz, self.viewpoint = model, points, tie_xz, viewpoint
        self.obs_tree = cKDTree(points)
        self.rot_weight, self.scale_weight, self.support_weight = rot_weight, scale_weight, support_weight
        # the rotation prior per object axis: a y-symmetric body's tilts (about x and z) by axis_weight
        self.rot_weights = np.full(3, float(rot_weight))
        if tie_xz and axis_weight is not None:
            self.rot_weights[[0, 2]] = axis_weight
        self.supported = supported
        self.n = len(points)
        self.n_low = max(1, len(model) // 100)  # the lowest 1 % of model points stand for its bottom
        self.top_z = float(np.percentile(points[:, 2], 99)) if supported else None
        self.n_scale = 2 if tie_xz else 3

    def _scale_axes(self, ls: np.ndarray) -> np.ndarray:
        return np.array([ls[0], ls[1], ls[0]]) if self.tie_xz else ls

    def correspondences(self, R, t, ls):
        """Nearest model point of each observed point; the model points visible from the
        viewpoint and the nearest observed point of each."""
        model = self.model * np.exp(self._scale_axes(ls))
        _, idx = cKDTree(model).query((self.points - t) @ R)
        world = model @ R.T + t
        vis = _visible(world, self.viewpoint)
        _, vis_obs = self.obs_tree.query(world[vis])
        return idx, vis, vis_obs

    def _point_rows(self, R, q):
        """(N, 3, P) Jacobian of R q + t for the increment (rotation, translation, log-scales)."""
        J_rot = -np.einsum("ij,njk->nik", R, _skew(q))
        J_t = np.broadcast_to(np.eye(3), (len(q), 3, 3))
        cols = R[None] * q[:, None, :]  # column j: R[:, j] q_j
        J_s = np.stack([cols[:, :, 0] + cols[:, :, 2], cols[:, :, 1]], -1) if self.tie_xz else cols
        return np.concatenate([J_rot, J_t, J_s], axis=2)

    def cost(self, R, t, ls) -> float:
        """Mean soft-L1 cost of the correspondence residuals (units of LOSS_SCALE_M^2)."""
        idx, vis, vis_obs = self.correspondences(R, t, ls)
        model = self.model * np.exp(self._scale_axes(ls))
        r = np.concatenate([model[idx] @ R.T + t - self.points, model[vis] @ R.T + t - self.points[vis_obs]])
        d2 = (r ** 2).sum(1) / LOSS_SCALE_M ** 2
        return float(np.mean(2 * (np.sqrt(1 + d2) - 1)))

    def run(self, R_start, t_start, iterations: int, steps: int = 2):
        R, t, ls = R_start.copy(), t_start.copy(), np.zeros(self.n_scale)
        k = np.sqrt(self.n) * LOSS_SCALE_M  # soft priors, each a few points' worth of residual
        for _ in range(iterations):
            idx, vis, vis_obs = self.correspondences(R, t, ls)
            moved = 0.0
            for _ in range(steps):
                scale = np.exp(self._scale_axes(ls))
                q = np.concatenate([self.model[idx], self.model[vis]]) * scale
                target = np.concatenate([self.points, self.points[vis_obs]])
                r = q @ R.T + t - target
                J = self._point_rows(R, q)
                w = np.concatenate([np.ones(len(idx)), np.full(len(vis), self.n / max(len(vis), 1))])
                w = w / np.sqrt(1 + (r ** 2).sum(1) / LOSS_SCALE_M ** 2)  # soft-L1 (IRLS) weights
                H = np.einsum("n,nip,niq->pq", w, J, J)
                g = np.einsum("n,nip,ni->p", w, J, r)
                rv = Rotation.from_matrix(R_start.T @ R).as_rotvec()
                pri = np.zeros(6 + self.n_scale)
                pri[:3], pri[6:] = (k * self.rot_weights) ** 2, (k * self.scale_weight) ** 2
                H += np.diag(pri)
                g[:3] += pri[:3] * rv
                g[6:] += pri[6:] * ls
                if self.supported:
                    zq = (self.model * scale) @ R[2] + t[2]
                    Jz = self._point_rows(R, self.model * scale)[:, 2, :]
                    ws = self.n * self.support_weight ** 2
                    for sel, goal in ((np.argpartition(zq, self.n_low)[: self.n_low], 0.0),
                                      (np.argpartition(-zq, self.n_low)[: self.n_low], self.top_z)):
                        jz, rz = Jz[sel].mean(0), zq[sel].mean() - goal
                        H += ws * np.outer(jz, jz)
                        g += ws * jz * rz
                delta = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(len(H)), g)
                R = R @ Rotation.from_rotvec(delta[:3]).as_matrix()
                rv = Rotation.from_matrix(R_start.T @ R).as_rotvec()  # the trust region
                if np.linalg.norm(rv) > self.max_turn:
                    R = R_start @ Rotation.from_rotvec(rv * self.max_turn / np.linalg.norm(rv)).as_matrix()
                shift = t + delta[3:6] - t_start
                t = t_start + shift * min(1.0, self.max_shift / max(np.linalg.norm(shift), 1e-12))
                ls = np.clip(ls + delta[6:], -MAX_LOG_SCALE, MAX_LOG_SCALE)
                moved = max(moved, float(np.abs(delta).max()))
            if moved < 1e-5:
                break
        return R, t, ls


def _evidence(model_cam, points, depth_m, K, size) -> tuple[float, float]:
    """(explained share of ``points``, free-space share of ``model_cam``), camera frame."""
    tol = EXPLAIN_TOL_M + 0.02 * float(np.linalg.norm(size))
    d, _ = cKDTree(model_cam).query(points, distance_upper_bound=tol)
    explained = float(np.mean(np.isfinite(d)))
    if depth_m is None:
        return explained, 0.0
    z = model_cam[:, 2]
    ok = z > 1e-3
    u = np.round(K[0, 0] * model_cam[ok, 0] / z[ok] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * model_cam[ok, 1] / z[ok] + K[1, 2]).astype(np.int64)
    h, w = depth_m.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    measured = np.zeros(len(u), dtype=np.float64)
    measured[inside] = depth_m[v[inside], u[inside]]
    has = measured > 0
    if not np.any(has):
        return explained, 0.0
    free = float(np.mean(z[ok][has] < measured[has] - FREE_SPACE_TOL_M))
    return explained, free


def _box_iou(R1, t1, size1, R0, t0, size0, name) -> float:
    """3D IoU (NOCS protocol) of two camera-frame boxes."""
    def rt(R, t, size):
        s = float(np.linalg.norm(size))
        return np.block([[s * R, np.reshape(t, (3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]), size / s

    (a, sa), (b, sb) = rt(R1, t1, size1), rt(R0, t0, size0)
    return float(compute_3d_iou(a, b, sa, sb, True, name))


def _support_frame(n, d) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): p_support = A p + b puts the plane n . p + d = 0 at z = 0, +z toward the camera."""
    n = np.asarray(n, dtype=np.float64) / np.linalg.norm(n)
    e1 = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    A = np.stack([e1, np.cross(n, e1), n])
    return A, np.array([0.0, 0.0, float(d)])


def refine_pose(category, R, t, size, points: np.ndarray, prior: np.ndarray, *, plane=None, depth_m=None,
                K=None, max_points: int = 300, iterations: int = 6, max_turn_deg: float = 5.0,
                max_shift_m: float = 0.02, rot_weight: float = 0.3, scale_weight: float = 5.0, support_weight: float = 5.0, hypotheses: tuple | None = None,
                switch_margin: float = 0.5, keep_margin: float = 0.0, min_explained: float = 0.2,
                min_box_iou: float = 0.85, keep_axis: bool | None = None, seed: int = 0) -> RefineResult:
    """Refine the camera-frame pose (R, t, size) of one object on its observed depth points.

    Args:
        category: NOCS category name or class id.
        R (3, 3), t (3,), size (3,): the estimate, camera frame, metres.
        points: (N, 3) the instance's observed points (its mask's pixels with depth), camera frame.
        prior: (P, 3) the category's prior points in the NOCS frame (``simdata.prior.load_prior``).
        plane: ``(n, d)`` of the support, ``n . p + d = 0`` with ``n`` toward the camera
            (:func:`fit_table_plane`), or None. Used only when the instance rests on it (its
            lowest observed points within ``SUPPORT_GAP_M`` above it, none more than that below).
        depth_m, K: the frame's (H, W) depth in metres (0 = none) and (3, 3) intrinsics: the
            free-space evidence (without them only the explained share scores candidates).
        max_points: observed points used (a seeded random subset).
        max_turn_deg, max_shift_m: the trust region of a fit around its start.
        rot_weight, scale_weight: strength of the soft priors keeping the fit near the estimate
            (a large ``scale_weight`` keeps the estimated size).
        keep_axis: keep the estimate's symmetry axis (y-symmetric categories): the fits refine
            translation, size and the turn about the axis only (tilts held by ``AXIS_WEIGHT``).
            Default: the category is in ``KEEP_AXIS``.
        hypotheses: starting turns (default ``HYPOTHESES[category]``), each
            ``((axis or None, degrees), yaw_degrees)``; the first is the identity.
        switch_margin: a turned fit must beat the unturned fit's evidence by this much.
        keep_margin: the result must have evidence at least the estimate's minus this.
        min_explained: an unturned fit is kept only where the estimate explains at least this
            share of the observed points (a fit from a pose that explains nothing fits noise).
        min_box_iou: an unturned fit is kept only where its box overlaps the estimate's by at
            least this 3D IoU: then, the Jaccard distance being a metric, an instance's IoU with
            the truth falls by at most 1 - min_box_iou.

    Returns:
        RefineResult. ``accepted`` False (the estimate unchanged) with fewer than 30 finite points
        or when no fit explains the view at least as well as the estimate.
    """
    name = categories.get(category).name
    R0 = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_matrix()
    t0 = np.asarray(t, dtype=np.float64).reshape(3)
    size0 = np.asarray(size, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    prior = np.asarray(prior, dtype=np.float64).reshape(-1, 3)
    if depth_m is not None:
        depth_m = np.asarray(depth_m, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    supported = False
    A, b = np.eye(3), np.zeros(3)
    if plane is not None and len(pts):
        n, d = plane
        A, b = _support_frame(n, d)
        height = pts @ A[2] + b[2]
        low = np.percentile(height, 2)
        supported = bool(-SUPPORT_GAP_M / 3 < low < SUPPORT_GAP_M)
        if not supported:
            A, b = np.eye(3), np.zeros(3)
    unchanged = RefineResult(np.asarray(R, dtype=np.float64).reshape(3, 3), t0, size0, False, supported, "none",
                             len(pts))  # the estimate exactly as given
    if len(pts) < 30:
        return unchanged
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    model = _model_points(prior, size0)
    tie = categories.is_y_symmetric(name)
    keep_axis = tie and (name in KEEP_AXIS if keep_axis is None else bool(keep_axis))
    fit = _Fit(model, pts @ A.T + b, tie, rot_weight, scale_weight, support_weight, b.copy(), supported,
               np.deg2rad(max_turn_deg), max_shift_m, AXIS_WEIGHT if keep_axis else None)
    Rs0, ts0 = A @ R0, A @ t0 + b

    def to_camera(Rf, tf, ls):
        return A.T @ Rf, A.T @ (tf - b), size0 * np.exp(fit._scale_axes(ls))

    def score(Rc, tc, sz):
        explained, free = _evidence(_model_points(prior, sz) @ Rc.T + tc, pts, depth_m, K, sz)
        return explained - VIOLATION_WEIGHT * free, explained, free

    s_est = score(R0, t0, size0)
    cost0 = fit.cost(Rs0, ts0, np.zeros(fit.n_scale))
    unchanged.cost = unchanged.cost_initial = cost0
    unchanged.evidence = {"explained_initial": s_est[1], "free_space_initial": s_est[2]}
    hyps = hypotheses if hypotheses is not None else HYPOTHESES.get(name, (((None, 0.0), 0.0),))
    candidates = []  # (evidence, label, support-frame fit (R, t, log-scales))
    for i, hyp in enumerate(hyps):
        H, label = _turn(hyp)
        if i == 1 and candidates[0][0][1] >= TRY_TURNS_BELOW:
            break  # the unturned fit explains the view: no turn is needed
        Rf, tf, ls = fit.run(Rs0 @ H, ts0, iterations)
        candidates.append((score(*to_camera(Rf, tf, ls)), label, (Rf, tf, ls)))
    best = candidates[0]
    turned = max(candidates[1:], key=lambda c: c[0][0], default=None)
    if turned is not None and turned[0][0] > best[0][0] + switch_margin:
        best = turned
    s_best, label, fitted = best
    unturned = {} if best is candidates[0] else {"explained_unturned": candidates[0][0][1],
                                                 "free_space_unturned": candidates[0][0][2]}
    cost = fit.cost(*fitted)
    if s_best[0] < s_est[0] - keep_margin or not cost < cost0 or (best is candidates[0] and s_est[1] < min_explained):
        return unchanged
    R1, t1, size1 = to_camera(*fitted)
    if best is candidates[0] and _box_iou(R1, t1, size1, R0, t0, size0, name) < min_box_iou:
        return unchanged  # the local fit would move the box more than a precision step does
    return RefineResult(Rotation.from_matrix(R1).as_matrix(), t1, size1, True, supported, label, len(pts),
                        cost, cost0,
                        {"explained_initial": s_est[1], "free_space_initial": s_est[2],
                         "explained": s_best[1], "free_space": s_best[2], **unturned})
