"""Category shape priors: one mean shape of 1024 points per category, (6, 1024, 3), NOCS scale.

Method (why): SPD decodes the mean latent of a point-cloud autoencoder; we instead compute the
**Chamfer barycentre** of many training-split instances directly: the point set P minimising the
average symmetric Chamfer distance to the instances' surface samples,

    P* = argmin_P  1/K sum_k [ avg_{p in P} min_{x in X_k} |p - x|^2 + avg_{x in X_k} min_{p in P} |p - x|^2 ],

found by alternating nearest-neighbour assignment and closed-form update (k-means style),
starting from a farthest-point sample of one instance. This is the quantity
the deformation head is trained against (SPD's Chamfer loss), needs no extra network, and is
deterministic given the seed. Instances are taken in the frame the network's NOCS targets use:
bounding-box-centred NOCS, except the mug, which is centred on its body axis (SPD's mug_meta
convention, like SPD's ``mean_points_emb.npy``).

The computed array ships in ``simdata/data/shape_prior.npy``; ``scripts/compute_prior.py`` recomputes it.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from simdata import categories
from simdata.utils.atomic import atomic_save
from simdata.utils.checks import check_array, check_shape

PRIOR_PATH = Path(__file__).parent / "data" / "shape_prior.npy"
N_PRIOR_POINTS = 1024


def load_prior(path: str | os.PathLike | None = None) -> np.ndarray:
    """The shipped category priors, (6, 1024, 3) float32, row i = class id i + 1."""
    path = Path(path) if path is not None else PRIOR_PATH
    if not path.exists():
        raise FileNotFoundError(f"shape prior {path} is missing: run scripts/compute_prior.py")
    try:
        prior = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:  # not .npy, truncated, an object (pickled) array
        reason = "an object array (pickled Python objects)" if "allow_pickle" in str(e) else \
            (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"shape prior {path}: not a .npy array of (6, 1024, 3) floats ({reason})") from None
    if not isinstance(prior, np.ndarray) or prior.dtype.kind not in "fiu":
        raise ValueError(f"shape prior {path}: expected a (6, 1024, 3) float array, got "
                         f"{getattr(prior, 'dtype', type(prior).__name__)}")
    if prior.shape != (categories.NUM_CATEGORIES, N_PRIOR_POINTS, 3):
        raise ValueError(f"shape prior {path} has shape {prior.shape}, expected (6, 1024, 3)")
    if not np.isfinite(prior).all():
        raise ValueError(f"shape prior {path}: holds NaN or infinite coordinates")
    return prior.astype(np.float32)


def instance_points(inst, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 3) surface samples of ``inst`` in the network's NOCS frame (mugs body-centred)."""
    import trimesh  # here, not at the top: training and inference load priors on machines without it

    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.ERROR)  # sample_surface_even warns whenever it returns fewer points
    try:
        pts, _ = trimesh.sample.sample_surface_even(inst.mesh, n_points, seed=seed)
    finally:
        logger.setLevel(level)
    if len(pts) < n_points:  # sample_surface_even may return fewer; top up uniformly
        extra, _ = trimesh.sample.sample_surface(inst.mesh, n_points - len(pts), seed=seed + 1)
        pts = np.concatenate([pts, extra])
    pts = np.asarray(pts[:n_points], dtype=np.float64)
    if inst.body_shift is not None:
        pts = inst.body_scale * (pts + inst.body_shift)
    return pts


def farthest_point_sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of (N, 3) ``points``."""
    rng = np.random.default_rng(seed)
    idx = np.empty(n, dtype=np.int64)
    idx[0] = rng.integers(len(points))
    dist = np.linalg.norm(points - points[idx[0]], axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


def chamfer_barycentre(
    samples: np.ndarray, n_points: int = N_PRIOR_POINTS, iterations: int = 30, seed: int = 0
) -> np.ndarray:
    """Point set P (n_points, 3) minimising the mean squared Chamfer distance to (K, S, 3) ``samples``.

    Alternating minimisation, like Lloyd's k-means: with the nearest-neighbour assignments fixed, the
    objective is quadratic in each p and its minimiser is a weighted mean of the instance points it
    is matched to in both directions (weight 1/|P| for p's nearest point in each X_k, 1/|X_k| for each
    x whose nearest template point is p). Each step therefore never increases the objective.
    """
    from scipy.spatial import cKDTree

    k_inst, s_pts, _ = samples.shape
    p = samples[0][farthest_point_sample(samples[0], n_points, seed)].copy()
    for _ in range(iterations):
        num = np.zeros_like(p)
        den = np.zeros(n_points)
        tree_p = cKDTree(p)
        for x in samples:
            _, nn_x = cKDTree(x).query(p)  # p -> nearest instance point
            num += x[nn_x] / n_points
            den += 1.0 / n_points
            _, nn_p = tree_p.query(x)  # instance point -> nearest template point
            np.add.at(num, nn_p, x / s_pts)
            np.add.at(den, nn_p, 1.0 / s_pts)
        p = num / den[:, None]
    return p


def chamfer_sq(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean squared Chamfer distance between (N, 3) and (M, 3) point sets."""
    from scipy.spatial import cKDTree

    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(np.mean(da**2) + np.mean(db**2))


def compute_prior(
    n_instances: int = 200, n_samples: int = 2048, iterations: int = 30, seed: int = 0, progress=None
) -> np.ndarray:
    """Compute the (6, 1024, 3) priors from ``n_instances`` training-split shapes per category."""
    from simdata import shapes

    rows = []
    for cat in categories.CATEGORIES:
        samples = np.stack([
            instance_points(shapes.generate(cat.name, seed + k, "train"), n_samples, seed + k)
            for k in range(n_instances)
        ])
        rows.append(chamfer_barycentre(samples, iterations=iterations, seed=seed))
        if progress is not None:
            progress(cat.name)
    return np.stack(rows).astype(np.float32)


def save_prior(prior: np.ndarray, path: str | os.PathLike | None = None) -> Path:
    """Write ``prior`` atomically (temp file, then rename)."""
    path = Path(path) if path is not None else PRIOR_PATH
    prior = check_array(prior, "prior", (categories.NUM_CATEGORIES, N_PRIOR_POINTS, 3)).astype(np.float32)
    return atomic_save(path, lambda f: np.save(f, prior))


def subsample_prior(prior: np.ndarray, n_points: int, seed: int = 0) -> np.ndarray:
    """(6, P, 3) category priors -> (6, n_points, 3): unchanged when P == n_points, else each
    category's farthest-point sample (deterministic), for configs with a smaller prior
    (``model.n_prior_points``) than the shipped 1024 points."""
    prior = check_shape(np.asarray(prior, dtype=np.float32), "prior", (None, "P", 3))
    if prior.shape[1] == n_points:
        return prior
    if prior.shape[1] < n_points:
        raise ValueError(f"prior: {prior.shape[1]} points per category, fewer than the config's "
                         f"model.n_prior_points {n_points}")
    return np.stack([p[farthest_point_sample(p, n_points, seed)] for p in prior])
