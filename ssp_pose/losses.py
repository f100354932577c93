"""SSP-Pose training objective (Eq. 9) and its terms, batched torch functions.

    L = λ1 L_pose + λ2 L_SP + λ3 L_mask + λ4 L_recon + λ5 L_con,    λ = (8, 10, 1, 1, 1)

Equation numbers are the paper's own order: (1) C = M (P_prior + D), (2) c_p = R^T (p - t) / L,
(3) L_con, (4) p_gt = R (L c) + t, (5) F_mir, (6) L_recon, (7) L^SP_sym, (8) L^SP_coor, (9) L.

* L_pose (FS-Net / GPV-Pose, with L1): r_y, r_x (r_x skipped for rotationally symmetric samples),
  their confidences regressed to exp(-k |r - r_gt|^2) (GPV-Pose ``cal_loss_R_con``, k = 13.7),
  translation and size residual.
* L_SP: with ``sym_loss`` the symmetry-aware coordinate loss (Eq. 8) and the symmetry-aware shape
  deformation loss (Eq. 7); without, SPD's smooth-L1 correspondence loss on SPD's canonicalised
  NOCS. Both add SPD's other terms: Chamfer of the deformed prior to the instance model, entropy
  of the assignment, L2 regularisation of the deformation (SPD's weights 5, 1e-4, 0.01; the
  coordinate term has SPD's weight 1).
  - Eq. 8's candidate set: rotations about y for rotationally symmetric samples (the paper lists
    candidates "according to the symmetry type" and describes only the rotational case; RBP-Pose's
    ``cal_corr_loss`` uses candidates for rotational samples only). Reflection-symmetric samples
    (laptops, handle-visible mugs) get the identity alone: the mirror z -> -z is not a proper
    rotation, so a NOCS map matched to the mirrored target is one no pose can produce.
  - Eq. 7 takes the symmetry of the category's *shape* (:data:`CATEGORY_SHAPE_SYM`): reflection
    for every mug, handle hidden or not (GPV-Pose skips handle-hidden mugs, RBP-Pose excludes
    them); the per-frame type would impose a rotational symmetry the full mug model, handle
    included, does not have, against the Chamfer term to that model.
* L_mask: L1 between predicted inlier probability and the GT inlier label.
* L_recon (Eq. 6): predicted mirrored points against R F_mir(R^T (p - t)) + t.
* L_con (Eq. 2-3): NOCS implied by the regressed pose against the predicted NOCS. The pose's
  rotation is ``R_full`` (both regressed axes, confidence-weighted), also for rotationally
  symmetric samples: their ``R`` is built from r_y alone with an arbitrary x, which would pin the
  predicted NOCS to an arbitrary angle about y; with ``R_full`` the unsupervised r_x is free to
  agree with the NOCS instead. ``R_full``'s confidence weights are detached (GPV-Pose): the
  geometric losses move the axes, the confidences learn only from their own target.

With ``removal`` the point-wise terms of L_SP, L_con and L_recon are taken on GT inliers only
(``batch["inlier"]``); otherwise L_con and L_recon use all points and the coordinate loss all
points with a NOCS value (``nocs_valid``; elsewhere the NOCS target is undefined).

Point-wise L1 terms use the L1 norm of the 3-vector (sum over x, y, z) averaged over points, as
Eq. 6 and 8 write |p - q|; the pose L1 terms average over components (``nn.L1Loss``, GPV-Pose).
Every point-wise mean is per sample over its selected points, then over the samples that have any.
Samples follow :class:`ssp_pose.data.dataset.Sample`.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from simdata import categories
from ssp_pose.config import Config
from ssp_pose.geometry import (CATEGORY_IS_ROTATIONAL, CATEGORY_SHAPE_SYM, SYM_NONE, SYM_ROTATIONAL,
                               mirror_in_camera, mirror_points, rotation_about_y,
                               spd_canonical_y_rotation)

N_CATEGORIES = categories.NUM_CATEGORIES


# --------------------------------------------------------------------------------------------
# Validation
def _require(batch: dict, key: str, shape: tuple, where: str = "batch", floating: bool = True) -> torch.Tensor:
    if key not in batch:
        raise ValueError(f"{where}: missing key {key!r}")
    x = batch[key]
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{where}[{key!r}]: expected a torch tensor, got {type(x).__name__}")
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{where}[{key!r}]: expected shape {want}, got {tuple(x.shape)}")
    if floating and x.dtype.is_floating_point and not torch.isfinite(x).all():
        raise ValueError(f"{where}[{key!r}]: contains NaN or inf")
    return x


def _index(batch: dict, key: str, b: int, high: int) -> torch.Tensor:
    x = _require(batch, key, (b,))
    if x.dtype.is_floating_point or x.dtype == torch.bool:
        raise ValueError(f"batch[{key!r}]: expected integers, got {x.dtype}")
    if ((x < 0) | (x >= high)).any():
        raise ValueError(f"batch[{key!r}]: values must lie in 0..{high - 1}, got {x.tolist()}")
    return x.long()


# --------------------------------------------------------------------------------------------
# Building blocks
def masked_mean(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-sample mean of (B, N) ``values`` over (B, N) bool ``mask`` -> (B,), and (B,) bool
    ``has_any`` as second output. Samples with no selected point give 0."""
    if mask is None:
        return values.mean(dim=1), torch.ones(values.shape[0], dtype=torch.bool, device=values.device)
    m = mask.to(values.dtype)
    count = m.sum(dim=1)
    return (values * m).sum(dim=1) / count.clamp_min(1.0), count > 0


def _batch_mean(per_sample: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    if valid is None:
        return per_sample.mean()
    v = valid.to(per_sample.dtype)
    return (per_sample * v).sum() / v.sum().clamp_min(1.0)


def chamfer_distance(a: torch.Tensor, b: torch.Tensor, squared: bool = True) -> torch.Tensor:
    """Symmetric Chamfer distance per sample (PyTorch3D / SPD style).

    ``mean_i min_j d(a_i, b_j) + mean_j min_i d(a_i, b_j)`` with d the squared Euclidean distance
    (SPD's ``nn_distance``) or, ``squared=False``, the Euclidean distance.
    Args: a (B, N, 3), b (B, M, 3). Returns (B,).

    The nearest neighbours are found on the (B, N, M) distance matrix without autograd; the
    distances that enter the loss are then recomputed on the N + M chosen pairs alone. The
    gradient of a min is that of its arg-min entry, so this is the same value and gradient
    without a backward through the whole matrix.
    """
    with torch.no_grad():
        d = (a.pow(2).sum(-1)[:, :, None] + b.pow(2).sum(-1)[:, None, :]
             - 2.0 * a @ b.transpose(1, 2))
        nearest_in_b, nearest_in_a = d.argmin(dim=2), d.argmin(dim=1)  # (B, N), (B, M)
    d_ab = (a - b.gather(1, nearest_in_b[..., None].expand(-1, -1, 3))).pow(2).sum(-1)
    d_ba = (b - a.gather(1, nearest_in_a[..., None].expand(-1, -1, 3))).pow(2).sum(-1)
    if not squared:
        d_ab, d_ba = torch.sqrt(d_ab + 1e-12), torch.sqrt(d_ba + 1e-12)
    return d_ab.mean(dim=1) + d_ba.mean(dim=1)


def symmetry_transforms(sym_type: torch.Tensor, n_rotations: int = 30,
                        dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Candidate GT transforms of Eq. 8 in the canonical frame, (B, K, 3, 3), K = n_rotations.

    rotational: rotations about y by 2 pi k / n, k = 0..n-1; reflection and none: the identity
    alone (a reflection's mirror image is not a pose: see the module docstring). Lists shorter
    than K are padded with the identity (the min over candidates is unchanged). A candidate
    NOCS is ``nocs @ T_k``.
    """
    b = sym_type.shape[0]
    out = torch.eye(3, dtype=torch.float64).expand(b, int(n_rotations), 3, 3).clone()
    theta = 2.0 * math.pi * torch.arange(n_rotations, dtype=torch.float64) / n_rotations
    out[(sym_type == SYM_ROTATIONAL).cpu()] = rotation_about_y(theta)  # (n, 3, 3)
    return out.to(device=sym_type.device, dtype=dtype)


def sym_aware_coord_loss(pred_nocs: torch.Tensor, gt_nocs: torch.Tensor, sym_type: torch.Tensor,
                         mask: torch.Tensor | None = None, n_rotations: int = 30):
    """Symmetry-aware NOCS coordinate loss, Eq. 8, per sample.

    ``min_k mean_p |C_p - (N_gt T_k)_p|_1`` over the candidates of :func:`symmetry_transforms`.
    Args: pred_nocs, gt_nocs (B, N, 3); sym_type (B,); mask (B, N) bool.
    Returns: (loss (B,), has_points (B,) bool, best candidate index (B,)).
    """
    T = symmetry_transforms(sym_type, n_rotations, gt_nocs.dtype)
    cand = torch.einsum("bnj,bkjl->bknl", gt_nocs, T)  # (B, K, N, 3)
    l1 = (pred_nocs[:, None] - cand).abs().sum(-1)  # (B, K, N)
    b, k, n = l1.shape
    per, has = masked_mean(l1.reshape(b * k, n), None if mask is None else
                           mask[:, None].expand(b, k, n).reshape(b * k, n))
    per = per.view(b, k)
    best = per.min(dim=1)
    return best.values, has.view(b, k)[:, 0], best.indices


def spd_smooth_l1(diff: torch.Tensor, threshold: float = 0.1) -> torch.Tensor:
    """SPD's correspondence smooth-L1 per element: d^2 / (2 th) below th, d - th / 2 above."""
    diff = diff.abs()
    return torch.where(diff > threshold, diff - threshold / 2.0, diff.pow(2) / (2.0 * threshold))


def spd_coord_loss(pred_nocs: torch.Tensor, gt_nocs: torch.Tensor, R_gt: torch.Tensor,
                   category: torch.Tensor, mask: torch.Tensor | None = None, threshold: float = 0.1):
    """SPD's "traditional" coordinate loss (Table II rows without Sym. L).

    For bottle, bowl and can (SPD's ``sym_ids``; the category's own symmetry, not the mug's
    per-frame one) the GT NOCS is first mapped to the canonical rotation about y
    (:func:`spd_canonical_y_rotation`, ``nocs @ S``); then smooth-L1, summed over x, y, z,
    averaged over points. Args: (B, N, 3), (B, N, 3), (B, 3, 3), (B,), (B, N).
    Returns (loss (B,), has_points (B,)).
    """
    S = spd_canonical_y_rotation(R_gt.to(gt_nocs.dtype))
    canon = CATEGORY_IS_ROTATIONAL.to(category.device)[category]
    eye = torch.eye(3, dtype=gt_nocs.dtype, device=gt_nocs.device).expand_as(S)
    S = torch.where(canon[:, None, None], S, eye)
    target = gt_nocs @ S
    return masked_mean(spd_smooth_l1(pred_nocs - target, threshold).sum(-1), mask)


def sym_shape_loss(deformed_prior: torch.Tensor, shape_sym: torch.Tensor) -> torch.Tensor:
    """Symmetry-aware shape deformation loss, Eq. 7: Chamfer distance (squared, as SPD's Chamfer
    and GPV-Pose's ``cal_sym_loss``) between the deformed prior and its F_mir image.

    ``shape_sym`` is the symmetry type of the category's shape (``CATEGORY_SHAPE_SYM[category]``),
    not the frame's: a handle-hidden mug is still a reflection-symmetric shape.
    Args: (B, M, 3), (B,). Returns (B,) (exactly 0 for samples without symmetry)."""
    cd = chamfer_distance(deformed_prior, mirror_points(deformed_prior, shape_sym))
    return torch.where(shape_sym == SYM_NONE, torch.zeros_like(cd), cd)


def assignment_entropy(assign_logits: torch.Tensor) -> torch.Tensor:
    """SPD's entropy of each observed point's assignment distribution: (B, N, M) -> (B, N)."""
    return -(F.softmax(assign_logits, dim=2) * F.log_softmax(assign_logits, dim=2)).sum(dim=2)


def pose_loss(out: dict, R_gt: torch.Tensor, t_gt: torch.Tensor, size_gt: torch.Tensor,
              mean_size: torch.Tensor, sym_type: torch.Tensor, conf_k: float = 13.7) -> dict:
    """L_pose terms (FS-Net / GPV-Pose, L1).

    ``rot_y``, ``rot_x``: L1 of the unit axis predictions against R_gt's columns (rot_x over the
    samples that are not rotationally symmetric). ``conf_y``, ``conf_x``: L1 of the confidences
    against exp(-conf_k |r - r_gt|^2); the target is detached (GPV-Pose lets it back-propagate
    into r, which would push r by the confidence's error). ``t``: L1 of t, which equals L1 of
    the residual to the points' mean. ``size``: L1 of the size residual to the category mean.
    Returns a dict of scalars.
    """
    gx = R_gt[:, :, 0]
    not_rot = sym_type != SYM_ROTATIONAL
    err_x = (out["r_x"] - gx).abs().mean(-1)
    cx = torch.exp(-conf_k * (out["r_x"] - gx).pow(2).sum(-1)).detach()
    gy = R_gt[:, :, 1]
    err_y = (out["r_y"] - gy).abs().mean(-1)
    cy = torch.exp(-conf_k * (out["r_y"] - gy).pow(2).sum(-1)).detach()
    return {
        "pose_rot_y": err_y.mean(),
        "pose_rot_x": _batch_mean(err_x, not_rot),
        "pose_conf_y": (out["conf_y"] - cy).abs().mean(),
        "pose_conf_x": _batch_mean((out["conf_x"] - cx).abs(), not_rot),
        "pose_t": (out["t"] - t_gt).abs().mean(),
        "pose_size": (out["size_residual"] - (size_gt - mean_size)).abs().mean(),
    }


def recon_loss(mirrored: torch.Tensor, points: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               sym_type: torch.Tensor, mask: torch.Tensor | None = None):
    """Symmetry reconstruction loss, Eq. 6, per sample: mean over points of
    |R F_mir(R^T (p - t)) + t - p_pred|_1. Pass the GT R, t (default in :func:`ssp_pose_loss`)
    or the predicted pose. Args: (B, N, 3) x2, (B, 3, 3), (B, 3), (B,), (B, N).
    Returns (loss (B,), has_points (B,))."""
    target = mirror_in_camera(points, R, t, sym_type)
    return masked_mean((mirrored - target).abs().sum(-1), mask)


def pose_nocs(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Eq. 2: NOCS implied by a pose, c = R^T (p - t) / L. (B, N, 3), (B, 3, 3), (B, 3), (B,)."""
    return (points - t[:, None]) @ R / scale[:, None, None]


def consistency_loss(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, size: torch.Tensor,
                     pred_nocs: torch.Tensor, nocs_diagonal: torch.Tensor | None = None,
                     mask: torch.Tensor | None = None):
    """Geometry-guided consistency loss, Eq. 2-3, per sample: |R^T (p - t) / L - C|_1 averaged
    over points, with the predicted pose and size and the predicted NOCS C.

    L is the predicted box diagonal ||size|| divided by the diagonal of the instance's box in NOCS
    units, ``nocs_diagonal`` (1 for every category except SPD-relabelled mugs, whose NOCS are
    ``s0 (c + T0)`` with diagonal s0: docs/CONVENTIONS.md); None = 1.
    Args: points (B, N, 3), R (B, 3, 3), t (B, 3), size (B, 3), pred_nocs (B, N, 3), (B,), (B, N).
    Returns (loss (B,), has_points (B,)).
    """
    scale = size.norm(dim=-1)
    if nocs_diagonal is not None:
        scale = scale / nocs_diagonal
    c = pose_nocs(points, R, t, scale)
    return masked_mean((c - pred_nocs).abs().sum(-1), mask)


# --------------------------------------------------------------------------------------------
def ssp_pose_loss(outputs: dict, batch: dict, config: Config) -> dict[str, torch.Tensor]:
    """All loss terms of one configuration and their weighted sum ``total``.

    Args:
        outputs: :meth:`ssp_pose.model.SSPPose.forward`'s dict.
        batch: collated :class:`ssp_pose.data.dataset.Sample` dicts; used keys: ``points, category, sym_type,
            R, t, size`` (direct), ``nocs, nocs_valid, model, nocs_size`` (prior), ``inlier``
            (removal).
        config: the run's :class:`~ssp_pose.config.Config`.
    Returns: dict of scalar tensors - the sub-terms (``pose_*``, ``sp_*``; ``sp_*`` already carry
    SPD's internal weights), the groups ``L_pose, L_SP, L_mask, L_recon, L_con`` (unweighted by
    λ; 0 when off) and ``total``.
    """
    if not isinstance(batch, dict) or not isinstance(outputs, dict):
        raise ValueError("outputs and batch: expected dicts of tensors")
    mc, lc = config.model, config.loss
    points = _require(batch, "points", (None, None, 3))
    b, n = points.shape[:2]
    category = _index(batch, "category", b, N_CATEGORIES)
    sym_type = _index(batch, "sym_type", b, len(categories.SYMMETRY_TYPES))
    R_gt = _require(batch, "R", (b, 3, 3)).to(points.dtype)
    t_gt = _require(batch, "t", (b, 3)).to(points.dtype)
    if lc.removal:
        inlier = _require(batch, "inlier", (b, n)) > 0.5
        point_mask = inlier
    else:
        point_mask = None
    zero = points.new_zeros(())
    terms: dict[str, torch.Tensor] = {}

    # L_pose
    if mc.direct:
        size_gt = _require(batch, "size", (b, 3)).to(points.dtype)
        mean_size = torch.as_tensor(categories.MEAN_SIZES_M, dtype=points.dtype,
                                    device=points.device)[category]
        terms.update(pose_loss(outputs, R_gt, t_gt, size_gt, mean_size, sym_type, lc.conf_k))
        terms["L_pose"] = sum(terms[k] for k in list(terms) if k.startswith("pose_"))
    else:
        terms["L_pose"] = zero

    # L_SP
    if mc.prior:
        nocs_gt = _require(batch, "nocs", (b, n, 3)).to(points.dtype)
        valid = _require(batch, "nocs_valid", (b, n)).bool()
        model_pts = _require(batch, "model", (b, None, 3)).to(points.dtype)
        coord_mask = inlier if lc.removal else valid
        if lc.sym_loss:
            per, has, _ = sym_aware_coord_loss(outputs["nocs"], nocs_gt, sym_type, coord_mask,
                                               lc.n_sym_rotations)
            terms["sp_coord"] = lc.corr_wt * _batch_mean(per, has)
            shape_sym = CATEGORY_SHAPE_SYM.to(category.device)[category]
            terms["sp_sym_shape"] = lc.sym_shape_wt * sym_shape_loss(outputs["deformed_prior"], shape_sym).mean()
        else:
            per, has = spd_coord_loss(outputs["nocs"], nocs_gt, R_gt, category, coord_mask,
                                      lc.corr_threshold)
            terms["sp_coord"] = lc.corr_wt * _batch_mean(per, has)
        terms["sp_cd"] = lc.cd_wt * chamfer_distance(outputs["deformed_prior"], model_pts).mean()
        per, has = masked_mean(assignment_entropy(outputs["assign_logits"]), point_mask)
        terms["sp_entropy"] = lc.entropy_wt * _batch_mean(per, has)
        terms["sp_deform"] = lc.deform_wt * outputs["deltas"].norm(dim=2).mean()
        terms["L_SP"] = sum(terms[k] for k in list(terms) if k.startswith("sp_"))
    else:
        terms["L_SP"] = zero

    # L_mask
    if lc.removal:
        terms["L_mask"] = (outputs["inlier_prob"] - inlier.to(points.dtype)).abs().mean()
    else:
        terms["L_mask"] = zero

    # L_recon
    if mc.sym_recon:
        if lc.recon_use_pred_pose:
            if not mc.direct:
                raise ValueError("loss.recon_use_pred_pose needs a predicted pose (model.direct)")
            R_use, t_use = outputs["R_full"], outputs["t"]
        else:
            R_use, t_use = R_gt, t_gt
        per, has = recon_loss(outputs["mirrored"], points, R_use, t_use, sym_type, point_mask)
        terms["L_recon"] = _batch_mean(per, has)
    else:
        terms["L_recon"] = zero

    # L_con
    if config.use_consistency:
        nocs_size = _require(batch, "nocs_size", (b, 3)).to(points.dtype)
        per, has = consistency_loss(points, outputs["R_full"], outputs["t"], outputs["size"],
                                    outputs["nocs"], nocs_size.norm(dim=-1), point_mask)
        terms["L_con"] = _batch_mean(per, has)
    else:
        terms["L_con"] = zero

    terms["total"] = (lc.lambda_pose * terms["L_pose"] + lc.lambda_sp * terms["L_SP"]
                      + lc.lambda_mask * terms["L_mask"] + lc.lambda_recon * terms["L_recon"]
                      + lc.lambda_con * terms["L_con"])
    return terms
