"""Similarity-transform estimation between corresponding 3D point sets.

``umeyama`` is the closed-form least-squares similarity (Umeyama 1991, "Least-squares estimation of
transformation parameters between two point patterns", PAMI 13(4)); ``ransac_umeyama`` wraps it in
the RANSAC loop that NOCS and SPD use to recover a pose from a NOCS map and back-projected depth
(SPD ``lib/align.py``, ``estimateSimilarityTransform``), with the same defaults:

* minimal sets of 5 random correspondences, at most 128 hypotheses;
* inlier threshold 0.1 x the source diameter (twice the largest distance from the source centroid),
  expressed in source units and carried to the target by the hypothesis' scale (``s * threshold``),
  since the source is the clean NOCS side and the target the noisy metric side;
* stop early once ``1 - (1 - w^5)^k > 0.99`` (w the best inlier ratio so far, k hypotheses tried);
* fail when fewer than 10 % of the points are inliers of the best hypothesis;
* the answer is one Umeyama fit on the inliers of the best hypothesis (no further re-estimation).

Differences from SPD, on purpose: randomness comes from a ``numpy.random.Generator``; minimal sets
are drawn without replacement and degenerate ones (collinear, repeated points) are skipped instead
of producing a garbage hypothesis; failure raises :class:`AlignmentError` instead of returning None.

``umeyama_torch`` is a batched, differentiable (weighted) version for the network's ablations.

Convention everywhere: ``target ~= s * R @ source + t`` for row points, i.e.
``target = s * source @ R.T + t``; R is a proper rotation (det +1).
"""
from __future__ import annotations

import numpy as np

from simdata.utils.checks import check_array, check_integer, check_number, check_shape

__all__ = ["AlignmentError", "umeyama", "ransac_umeyama", "umeyama_torch"]


class AlignmentError(ValueError):
    """RANSAC found no hypothesis supported by enough inliers."""


def _check_pair(source, target) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) finite float64 source and target of the same shape, N >= 3."""
    source = check_array(source, "source", (None, 3))
    target = check_array(target, "target", source.shape)
    if source.shape[0] < 3:
        raise ValueError(f"need at least 3 corresponding points, got {source.shape[0]}")
    return source, target


def _umeyama_core(source: np.ndarray, target: np.ndarray, with_scale: bool, rank_tol: float = 1e-9):
    """Closed-form fit on validated arrays; None when the configuration is degenerate.

    Degenerate: the source has (numerically) no spread, or the cross-covariance has rank < 2
    (collinear points leave the rotation about the line undetermined).
    """
    mu_s = source.mean(axis=0)
    mu_t = target.mean(axis=0)
    xs = source - mu_s
    xt = target - mu_t
    var_s = float(np.mean(np.sum(xs * xs, axis=1)))
    scale_ref = max(var_s, float(np.mean(np.sum(xt * xt, axis=1))))
    if not var_s > 0.0 or scale_ref == 0.0:
        return None
    cov = xt.T @ xs / source.shape[0]  # Sigma_xy of Umeyama's Eq. (38): target x source^T
    u, d, vt = np.linalg.svd(cov)
    # Rank test relative to the spread of the two sets, so that it does not depend on units.
    if d[1] <= rank_tol * np.sqrt(var_s * scale_ref):
        return None
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2] = -1.0  # reflection fix (Umeyama Eq. 39-40): flip the weakest axis
    rot = (u * sign) @ vt
    s = float(np.sum(d * sign) / var_s) if with_scale else 1.0
    t = mu_t - s * rot @ mu_s
    return s, rot, t


def umeyama(source, target, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity transform taking ``source`` onto ``target``.

    Minimises ``sum_i || target_i - (s R source_i + t) ||^2`` over s > 0, R in SO(3), t.

    Args:
        source: (N, 3) points, N >= 3, not all collinear.
        target: (N, 3) corresponding points.
        with_scale: estimate s; with False, s = 1 (rigid fit).

    Returns:
        (s, R, t): float, (3, 3) rotation with det +1, (3,) translation in target units.

    Raises:
        ValueError: wrong shapes, fewer than 3 points, NaN/inf, or a degenerate configuration.
    """
    source, target = _check_pair(source, target)
    out = _umeyama_core(source, target, with_scale)
    if out is None:
        raise ValueError("degenerate point configuration (coincident or collinear points)")
    return out


def ransac_umeyama(
    source,
    target,
    rng: np.random.Generator,
    iterations: int = 128,
    inlier_threshold: float | None = None,
    sample_size: int = 5,
    confidence: float = 0.99,
    min_inlier_ratio: float = 0.1,
    with_scale: bool = True,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Similarity transform robust to outliers (SPD's ``estimateSimilarityTransform``).

    Args:
        source: (N, 3) clean points (e.g. NOCS coordinates c = nocs - 0.5), N >= 3.
        target: (N, 3) corresponding noisy points (e.g. back-projected depth, metres).
        rng: random generator (the only source of randomness).
        iterations: maximum number of hypotheses.
        inlier_threshold: residual bound in *source* units; a hypothesis with scale s accepts a
            point when ``||target - (s R source + t)|| < s * inlier_threshold``. None: 0.1 x the
            source diameter (SPD).
        sample_size: points per minimal set (SPD: 5; at least 3).
        confidence: early-stop confidence (SPD: 0.99); 1 disables early stopping.
        min_inlier_ratio: failure bound on the best inlier ratio (SPD: 0.1).
        with_scale: estimate the scale (False: rigid, s = 1).

    Returns:
        (s, R, t, inlier_mask): the Umeyama fit on the best hypothesis' inliers, and those inliers
        as an (N,) bool mask.

    Raises:
        ValueError: bad input (shapes, NaN, fewer than 3 points, bad parameters).
        AlignmentError: no hypothesis reaches ``min_inlier_ratio``.
    """
    source, target = _check_pair(source, target)
    n = source.shape[0]
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    iterations = check_integer(iterations, "iterations", lo=1)
    sample_size = check_integer(sample_size, "sample_size", lo=3)
    check_number(confidence, "confidence", 0.0, 1.0, lo_open=True)
    check_number(min_inlier_ratio, "min_inlier_ratio", 0.0, 1.0)
    if inlier_threshold is None:
        diameter = 2.0 * float(np.max(np.linalg.norm(source - source.mean(axis=0), axis=1)))
        inlier_threshold = diameter / 10.0
    inlier_threshold = check_number(inlier_threshold, "inlier_threshold", 0.0, lo_open=True)
    k = min(sample_size, n)

    best_ratio = 0.0
    best_mask = np.zeros(n, dtype=bool)
    for i in range(iterations):
        idx = rng.choice(n, size=k, replace=False)
        hyp = _umeyama_core(source[idx], target[idx], with_scale)
        if hyp is not None:
            s, rot, t = hyp
            residual = np.linalg.norm(target - (s * source @ rot.T + t), axis=1)
            mask = residual < s * inlier_threshold
            ratio = float(mask.mean())
            if ratio > best_ratio:
                best_ratio, best_mask = ratio, mask
        tried = i + 1
        if confidence < 1.0 and 1.0 - (1.0 - best_ratio**k) ** tried > confidence:
            break

    if best_ratio < min_inlier_ratio or best_mask.sum() < 3:
        raise AlignmentError(
            f"RANSAC failed: best inlier ratio {best_ratio:.3f} < {min_inlier_ratio} "
            f"(threshold {inlier_threshold:.4g} source units, {n} points)"
        )
    final = _umeyama_core(source[best_mask], target[best_mask], with_scale)
    if final is None:
        raise AlignmentError("RANSAC failed: the inliers of the best hypothesis are degenerate")
    s, rot, t = final
    return s, rot, t, best_mask


def umeyama_torch(source, target, weights=None, with_scale: bool = True, eps: float = 1e-9):
    """Batched, differentiable (weighted) Umeyama similarity fit.

    Args:
        source: (B, N, 3) tensor.
        target: (B, N, 3) tensor.
        weights: optional (B, N) non-negative weights (need not sum to 1); None = uniform.
        with_scale: estimate s (else s = 1).
        eps: guards the divisions by the weight sum and the source variance.

    Returns:
        (s (B,), R (B, 3, 3) with det +1, t (B, 3)) with ``target ~= s * source @ R.T + t``.
        Gradients flow through ``torch.linalg.svd`` (ill-conditioned when singular values repeat).
    """
    import torch

    check_shape(source, "source", ("B", "N", 3))
    b, n, _ = check_shape(target, "target", tuple(source.shape)).shape
    if n < 3:
        raise ValueError(f"need at least 3 corresponding points, got {n}")
    if weights is None:
        w = source.new_full((b, n), 1.0 / n)
    else:
        check_shape(weights, "weights", (b, n))
        w = weights / weights.sum(dim=1, keepdim=True).clamp_min(eps)
    wv = w.unsqueeze(-1)
    mu_s = (wv * source).sum(dim=1)
    mu_t = (wv * target).sum(dim=1)
    xs = source - mu_s.unsqueeze(1)
    xt = target - mu_t.unsqueeze(1)
    cov = (xt * wv).transpose(1, 2) @ xs  # (B, 3, 3): target x source^T
    u, d, vt = torch.linalg.svd(cov)
    det = torch.det(u) * torch.det(vt)
    last = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det)).unsqueeze(-1)
    sign = torch.cat([torch.ones_like(d[:, :2]), last], dim=1)  # reflection fix per batch element
    rot = (u * sign.unsqueeze(1)) @ vt
    if with_scale:
        var_s = (w * (xs * xs).sum(dim=-1)).sum(dim=1)
        s = (d * sign).sum(dim=1) / var_s.clamp_min(eps)
    else:
        s = source.new_ones(b)
    t = mu_t - s.unsqueeze(-1) * (rot @ mu_s.unsqueeze(-1)).squeeze(-1)
    return s, rot, t
