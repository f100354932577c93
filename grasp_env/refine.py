"""Depth refinement of a category-level pose before grasping: fit the category prior to the
target's observed points.

A category-level estimate is good enough to choose a grasp but often a centimetre or a fifth of
the size off, and a Panda's finger pads leave about that much room (``docs/RESULTS.md``: success
against translation error). A robot that has the depth image can do better at grasp time:
:func:`refine_pose` fits the shipped category prior (``simdata.prior``), scaled to the estimated
box, to the target's observed points by a robust ICP over a small pose correction and a per-axis
log-scale (x and z tied for y-symmetric categories):

* correspondences: each observed point to its nearest model point (the right direction for a
  partial view: the hidden side of the model is never asked to match anything), and each model
  point visible from the camera (hidden point removal) to its nearest observed point, so the fit
  cannot grow where the camera sees nothing;
* support: with the table height given, the fit's lowest points lie on the table and its highest
  ones as high as the observed top (a camera above the table sees the top, never the bottom);
* step: ``scipy.optimize.least_squares`` with a soft-L1 loss (depth outliers and prior/instance
  shape differences do not drag the fit), with weak penalties that keep the rotation and scale
  near the estimate where the view does not constrain them;
* hypotheses: a category-level estimate is sometimes off by a quarter or half turn (an object
  lying down taken for standing, a bottle upside down, a laptop or camera turned about y), which
  no local fit undoes; the fit also starts from the estimate turned by such turns
  (:data:`HYPOTHESES`), and a turned start wins only when its robust cost is at least
  ``switch_margin`` (15 %) below the unturned fit's: the estimator's own answer is the default.

The refinement is an option of the ``ssp`` policy (``--refine icp``); with ``--refine none`` the
planner sees the estimator's pose as it is. Frames: ``p_world = R (c * size / (2 max|c|)) + t``
for a prior point ``c``, i.e. the estimator's frame (mugs body-centred as SPD's).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from simdata import categories

#: The robust loss's scale (m): residuals beyond it count linearly.
LOSS_SCALE_M = 0.004
#: Turns of the up (y) axis onto every other object axis: (axis, degrees) in the object frame.
_UP_TURNS = ((None, 0.0), ("x", 180.0), ("x", 90.0), ("x", -90.0), ("z", 90.0), ("z", -90.0))
#: Starting turns per category, each ((tilt axis, degrees), yaw about y in degrees), applied as
#: R0 @ R_tilt @ R_y(yaw). y-symmetric categories: the up axis on each of the six axis directions;
#: cameras and mugs: quarter turns about y (upside-down starts picked wrong cameras, whose prior is
#: nearly a box); laptops: half turns, upright or upside down.
HYPOTHESES = {
    **{c: tuple((turn, 0.0) for turn in _UP_TURNS) for c in ("bottle", "bowl", "can")},
    **{c: tuple((_UP_TURNS[0], yaw) for yaw in (0.0, 90.0, 180.0, 270.0)) for c in ("camera", "mug")},
    "laptop": tuple((turn, yaw) for turn in _UP_TURNS[:2] for yaw in (0.0, 180.0)),
}
#: Bounds of the fit's correction: rotation vector (rad), translation (m), log-scale.
_BOUNDS = (np.pi / 2, 0.15, np.log(2.0))


def _turn(hypothesis) -> tuple[np.ndarray, str]:
    (axis, deg), yaw = hypothesis
    R = np.eye(3) if axis is None else Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    R = R @ Rotation.from_euler("y", yaw, degrees=True).as_matrix()
    name = " ".join(p for p in ((f"{axis}{deg:+.0f}" if axis else ""), (f"y{yaw:+.0f}" if yaw else "")) if p)
    return R, name or "none"


@dataclass
class RefineResult:
    """The refined pose and how the fit went."""

    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    cost: float  # mean robust cost per observed point at the end (m^2 units of the soft-L1 loss)
    cost_initial: float  # the same for the estimate as given
    num_points: int
    hypothesis: str  # the starting turn that won ("none": the estimate as given; e.g. "x+180 y+90")
    accepted: bool  # False: too few points or the fit got worse; R, t, size are the input


def visible_points(points: np.ndarray, viewpoint, radius_factor: float = 100.0) -> np.ndarray:
    """Indices of ``points`` visible from ``viewpoint``: hidden point removal (Katz, Tal and
    Basri 2007), spherical flipping about the viewpoint and the convex hull of the result."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(viewpoint, dtype=np.float64)
    norm = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    radius = norm.max() * radius_factor
    flipped = d + 2 * (radius - norm) * d / norm
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        return np.arange(len(d))
    return np.sort(hull.vertices[hull.vertices < len(d)])


def _model_points(prior: np.ndarray, size: np.ndarray) -> np.ndarray:
    half = np.maximum(np.abs(prior).max(0), 1e-6)
    return prior * (np.asarray(size) / (2 * half))


def _unpack(x, tie_xz: bool):
    rotvec, dt = x[:3], x[3:6]
    ls = np.array([x[6], x[7], x[6]]) if tie_xz else x[6:9]
    return rotvec, dt, ls


class _Fit:
    """One robust ICP run from one starting rotation."""

    def __init__(self, model: np.ndarray, points: np.ndarray, tie_xz: bool, rot_weight: float,
                 scale_weight: float, support_z: float | None, support_weight: float,
                 viewpoint: np.ndarray | None):
        self.model, self.points, self.tie_xz = model, points, tie_xz
        self.viewpoint = viewpoint
        self.obs_tree = cKDTree(points)
        self.rot_weight, self.scale_weight = rot_weight, scale_weight
        self.support_z, self.support_weight = support_z, support_weight
        self.n = len(points)
        self.n_low = max(1, len(model) // 100)  # the lowest 1 % of model points stand for its bottom
        self.top_z = float(np.percentile(points[:, 2], 99)) if support_z is not None else None

    def world(self, x, R0, t0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rotvec, dt, ls = _unpack(x, self.tie_xz)
        R = R0 @ Rotation.from_rotvec(rotvec).as_matrix()
        return R, t0 + dt, ls

    def residuals(self, x, R0, t0, corr) -> np.ndarray:
        idx, vis, vis_obs = corr
        R, t, ls = self.world(x, R0, t0)
        pred = (self.model[idx] * np.exp(ls)) @ R.T + t
        r = [(pred - self.points).ravel()]
        if len(vis):  # the model's visible side should be seen: each of its points near an observed one
            seen = (self.model[vis] * np.exp(ls)) @ R.T + t
            r.append((seen - self.points[vis_obs]).ravel() * np.sqrt(self.n / len(vis)))
        r = np.concatenate(r)
        # soft priors, scaled as if each were a few points' worth of residual
        k = np.sqrt(self.n) * LOSS_SCALE_M
        extra = [k * self.rot_weight * x[:3], k * self.scale_weight * x[6:]]
        if self.support_z is not None:
            # The object rests on the support: its lowest points touch it; and a camera above the
            # support sees the object's top: its highest points are as high as the observed ones.
            z = (self.model * np.exp(ls)) @ R[2] + t[2]
            low = np.partition(z, self.n_low)[: self.n_low].mean()
            high = -np.partition(-z, self.n_low)[: self.n_low].mean()
            w = np.sqrt(self.n) * self.support_weight
            extra.append([w * (low - self.support_z), w * (high - self.top_z)])
        return np.concatenate([r, *extra])

    def correspondences(self, x, R0, t0) -> np.ndarray:
        """Nearest model point of each observed point; the model points visible from the
        viewpoint and the nearest observed point of each."""
        R, t, ls = self.world(x, R0, t0)
        model = self.model * np.exp(ls)
        _, idx = cKDTree(model).query((self.points - t) @ R)  # object frame, metres
        if self.viewpoint is None:
            return idx, np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        world = model @ R.T + t
        vis = visible_points(world, self.viewpoint)
        _, vis_obs = self.obs_tree.query(world[vis])
        return idx, vis, vis_obs

    def cost(self, x, R0, t0) -> float:
        corr = self.correspondences(x, R0, t0)
        r = self.residuals(x, R0, t0, corr)[: 3 * (self.n + len(corr[1]))].reshape(-1, 3)
        d2 = (r ** 2).sum(1) / LOSS_SCALE_M ** 2
        return float(np.mean(2 * (np.sqrt(1 + d2) - 1)))

    def run(self, R0, t0, iterations: int) -> np.ndarray:
        x = np.zeros(8 if self.tie_xz else 9)
        hi = np.array([_BOUNDS[0]] * 3 + [_BOUNDS[1]] * 3 + [_BOUNDS[2]] * (len(x) - 6))
        for _ in range(iterations):
            corr = self.correspondences(x, R0, t0)
            sol = least_squares(self.residuals, x, args=(R0, t0, corr), loss="soft_l1", f_scale=LOSS_SCALE_M,
                                max_nfev=30, x_scale="jac", bounds=(-hi, hi))
            step = np.abs(sol.x - x).max()
            x = sol.x
            if step < 1e-5:
                break
        return x


def refine_pose(category: str, R, t, size, points: np.ndarray, prior: np.ndarray, *, max_points: int = 400,
                iterations: int = 8, rot_weight: float = 0.3, scale_weight: float = 0.5, seed: int = 0,
                hypotheses: tuple | None = None, switch_margin: float = 0.15, support_z: float | None = None,
                support_weight: float = 5.0, viewpoint=None) -> RefineResult:
    """Refine (R, t, size) of one object by fitting the category prior to its observed points.

    Args:
        category: NOCS category name or class id.
        R, t, size: the estimate (world or camera frame, the same as ``points``); size in metres.
        points: (N, 3) the target's observed points (from its mask and the depth image).
        prior: (P, 3) the category's prior points in the NOCS frame (``simdata.prior.load_prior``).
        max_points: observed points used (a seeded random subset of them).
        rot_weight, scale_weight: strength of the soft priors keeping the fit near the estimate.
        hypotheses: starting turns (default ``HYPOTHESES[category]``); each
            ``((axis or None, degrees), yaw_degrees)``; the first should be the identity.
        switch_margin: a turned start must beat the unturned fit's cost by this fraction.
        support_z: height of the surface the object rests on, with +z up in the frame of
            ``points`` (the table top in the world frame): the fit's lowest points are pulled
            onto it, which fixes the height and the bottom a camera above the table never sees;
            and, the camera being above the table, the fit's highest points are pulled to the
            observed top (99th percentile of the points' z).
        support_weight: strength of that pull (per observed point's worth of residual).
        viewpoint: the camera's position in the frame of ``points``: the model's side visible
            from it (hidden point removal) must be near observed points too, so the fit cannot
            grow where the camera sees nothing.

    Returns:
        RefineResult; ``accepted`` is False (and the estimate comes back unchanged) with fewer
        than 30 points or when no fit beats the estimate's own cost.
    """
    name = categories.get(category).name
    R0 = np.asarray(R, dtype=np.float64)
    t0 = np.asarray(t, dtype=np.float64).reshape(3)
    size0 = np.asarray(size, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    prior = np.asarray(prior, dtype=np.float64).reshape(-1, 3)
    unchanged = RefineResult(R0, t0, size0, float("nan"), float("nan"), len(pts), "none", False)
    if len(pts) < 30:
        return unchanged
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    tie = categories.is_y_symmetric(name)
    fit = _Fit(_model_points(prior, size0), pts, tie, rot_weight, scale_weight, support_z, support_weight,
               None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3))
    x0 = np.zeros(8 if tie else 9)
    cost0 = fit.cost(x0, R0, t0)
    fits = []  # (cost, x, name, starting rotation)
    for hyp in hypotheses if hypotheses is not None else HYPOTHESES.get(name, (((None, 0.0), 0.0),)):
        H, label = _turn(hyp)
        Rs = R0 @ H
        x = fit.run(Rs, t0, iterations)
        fits.append((fit.cost(x, Rs, t0), x, label, Rs))
    turned = min(fits[1:], key=lambda f: f[0], default=None)
    best = turned if turned is not None and turned[0] < (1.0 - switch_margin) * fits[0][0] else fits[0]
    cost, x, label, Rs = best
    if not cost < cost0:
        unchanged.cost = unchanged.cost_initial = cost0
        return unchanged
    R1, t1, ls = fit.world(x, Rs, t0)
    return RefineResult(Rotation.from_matrix(R1).as_matrix(), t1, size0 * np.exp(ls), cost, cost0, len(pts),
                        label, True)
