"""Point-resampling ensemble: an inference option of ours, not the paper's.

Why. An instance's ``n_points`` are drawn at random from its mask's pixels with depth
(:mod:`ssp_pose.infer`), and the pose head's answer moves with the draw: a mug's handle or a
camera's lens is a few percent of the pixels, so whether a draw holds enough of them turns the
estimate about y. Averaging a few draws takes that noise out (measured effects:
``docs/RESULTS.md``, *Pose (network)*). With
``resamples=K`` the Predictor draws K point sets per instance (the first is the single draw's, so
K = 1 is the plain prediction), runs all of them in one batched forward, and
:func:`average_draws` combines them:

1. distances between an instance's K rotations: for the rotationally symmetric categories
   (bottle, bowl, can, whose rotation is only their axis) the angle between their y axes, a
   flipped end counting as 180°; for the others the geodesic angle;
2. the medoid (least summed distance to the others) and the draws within ``inlier_deg`` of it
   are kept: a draw that turned a bottle over or a laptop about is left out, not averaged in;
3. the rotation is the chordal L2 mean of the kept rotations (``scipy``'s ``Rotation.mean``), for
   the symmetric categories the medoid turned (minimally) onto the normalised mean of the kept y
   axes; ``t``, ``size`` and every other floating output the mean over the kept draws (on the
   no-Direct path ``size`` is then ``scale * nocs_size`` of the means, as the model defines it);
   boolean outputs (the no-Direct path's ``success``) true only if true for every kept draw.
   Draws with a non-finite rotation are left out, of the medoid's choice too (when every draw is
   non-finite, the first one's NaN passes through, as on the plain path).

The inlier angle is :data:`INLIER_DEG` (15°), not tuned.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from simdata.utils.checks import check_integer
from ssp_pose.geometry import CATEGORY_IS_ROTATIONAL, rotation_onto

#: Draws farther than this from the medoid (degrees) are left out of the average.
INLIER_DEG = 15.0


def draw_distances(R: np.ndarray, rotational: bool) -> np.ndarray:
    """(K, K) angles in degrees between K rotations (K, 3, 3): between their y axes when
    ``rotational``, the geodesic angle otherwise."""
    R = np.asarray(R, dtype=np.float64)
    if rotational:
        cos = R[:, :, 1] @ R[:, :, 1].T
    else:
        cos = (np.einsum("aji,bji->ab", R, R) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _mean_rotation(R: np.ndarray, medoid: int, rotational: bool) -> np.ndarray:
    if len(R) == 1:
        return R[0]
    if not rotational:
        return Rotation.from_matrix(R).mean().as_matrix()
    y = R[:, :, 1].mean(axis=0)
    turn = rotation_onto(torch.as_tensor(R[medoid, :, 1])[None], torch.as_tensor(y / np.linalg.norm(y))[None])
    return turn[0].double().numpy() @ R[medoid]


def average_draws(out: dict[str, np.ndarray], class_ids, k: int,
                  inlier_deg: float = INLIER_DEG) -> dict[str, np.ndarray]:
    """Combine ``k`` draws per instance (module docstring).

    Args:
        out: numpy arrays of ``B * k`` rows, instance-major (rows ``i k .. i k + k - 1`` are
            instance i's draws), holding at least ``R`` (B k, 3, 3); as
            :meth:`ssp_pose.infer.Predictor.predict_points` returns.
        class_ids: (B,) int 1..6.
        k: draws per instance (>= 1); inlier_deg: the inlier angle.
    Returns: the same keys, ``B`` rows.
    """
    check_integer(k, "k", lo=1)
    ids = np.asarray(class_ids).reshape(-1).astype(np.int64)
    b = ids.shape[0]
    for key, value in out.items():
        if np.shape(value)[0] != b * k:
            raise ValueError(f"out[{key!r}]: expected {b * k} rows ({b} instances x {k} draws), "
                             f"got {np.shape(value)[0]}")
    if k == 1:
        return {key: np.asarray(value) for key, value in out.items()}
    rows = {key: np.asarray(value).reshape(b, k, *np.shape(value)[1:]) for key, value in out.items()}
    result = {key: np.empty((b, *value.shape[2:]), dtype=value.dtype) for key, value in rows.items()}
    for i in range(b):
        rotational = bool(CATEGORY_IS_ROTATIONAL[ids[i] - 1])
        R = rows["R"][i].astype(np.float64)
        dist = draw_distances(R, rotational)
        finite = np.isfinite(R).all(axis=(1, 2))
        if finite.any():  # the medoid of the finite draws; a NaN draw is never kept
            sums = np.where(finite, np.where(finite[None, :], dist, 0.0).sum(axis=1), np.inf)
            medoid = int(np.argmin(sums))
        else:
            medoid = 0
        keep = finite & (dist[medoid] <= inlier_deg)
        keep[medoid] = True  # also when every draw is non-finite
        kept_medoid = int(keep[:medoid].sum())
        for key, value in rows.items():
            if key == "R":
                result[key][i] = _mean_rotation(R[keep], kept_medoid, rotational)
            elif np.issubdtype(value.dtype, np.floating):
                result[key][i] = value[i][keep].mean(axis=0)
            elif value.dtype == bool:
                result[key][i] = value[i][keep].all(axis=0)
            else:
                result[key][i] = value[i][medoid]
    if {"size", "scale", "nocs_size"} <= set(result):  # the no-Direct path: size = scale x NOCS size
        result["size"] = result["scale"][:, None] * result["nocs_size"]
    return result
