"""Rotation and symmetry geometry on batched torch tensors (differentiable).

Conventions (docs/CONVENTIONS.md): a camera-frame point is ``p = s R c + t``; the rotation's
columns are ``r_x = R[:, 0]`` and ``r_y = R[:, 1]``; points are row vectors, so
``c = (p - t) @ R / s`` for a batch ``(B, N, 3)``. The symmetry mirror map F_mir (Eq. 5) is
:data:`simdata.categories.MIRROR_SIGNS`, indexed by ``simdata.categories.SYMMETRY_TYPES``.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from simdata import categories
from simdata.utils.checks import check_shape

#: (3, 3) per-axis mirror signs, row k = SYMMETRY_TYPES[k] (none, rotational, reflection).
MIRROR_SIGN_TABLE = torch.tensor([categories.MIRROR_SIGNS[s] for s in categories.SYMMETRY_TYPES],
                                 dtype=torch.float32)
SYM_NONE, SYM_ROTATIONAL, SYM_REFLECTION = (categories.SYMMETRY_TYPES.index(s)
                                            for s in ("none", "rotational", "reflection"))

#: (6,) bool, category index 0..5: the category itself is rotationally symmetric about y
#: (bottle, bowl, can). The mug is symmetric only per frame (handle hidden).
CATEGORY_IS_ROTATIONAL = torch.tensor([c.symmetry == "rotational" for c in categories.CATEGORIES])

#: (6,) int64, category index 0..5: the symmetry type of the category's *shape* (SYMMETRY_TYPES
#: index), whatever a frame shows: rotational for bottle, bowl, can; reflection for laptop and
#: mug (a mug's handle is part of its shape even when a frame hides it); none for camera. The
#: shape terms (L^SP_sym, Eq. 7) use it; the per-frame ``sym_type`` is for the terms that
#: depend on what the camera sees (L_recon, L^SP_coor, r_x).
CATEGORY_SHAPE_SYM = torch.tensor([categories.SYMMETRY_TYPES.index(
    "reflection" if c.symmetry == "mug" else c.symmetry) for c in categories.CATEGORIES])


def _check_vec3(x: torch.Tensor, name: str, shape=("B", 3)) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a (B, 3) tensor, got {type(x).__name__}")
    return check_shape(x, name, shape)


def rot_mat_y_first(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Rotation with second column along ``y``, first column in the plane of ``y`` and ``x``.

    GPV-Pose's ``get_rot_mat_y_first``: ``y`` is kept exactly (normalised), ``x`` only fixes the
    remaining angle. Args: y, x (B, 3). Returns (B, 3, 3), orthonormal, det +1.
    """
    y = F.normalize(y, dim=-1, eps=1e-12)
    z = F.normalize(torch.cross(x, y, dim=-1), dim=-1, eps=1e-12)
    x = torch.cross(y, z, dim=-1)
    return torch.stack((x, y, z), dim=-1)


def _perpendicular(v: torch.Tensor) -> torch.Tensor:
    """(B, 3) unit vectors perpendicular to the unit vectors ``v`` (B, 3), from ``v`` alone.

    Crosses ``v`` with the camera axis it is least aligned with, so the result is well defined
    for every direction (a fixed reference choice: only ``v`` matters for its users)."""
    ref = torch.zeros_like(v)
    idx = torch.argmin(v.abs(), dim=-1)
    ref[torch.arange(v.shape[0]), idx] = 1.0
    return F.normalize(torch.cross(v, ref, dim=-1), dim=-1, eps=1e-12)


def _rodrigues(v: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate (B, 3) ``v`` about unit (B, 3) ``axis`` by (B,) ``angle`` (right-handed)."""
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    return v * c + torch.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1 - c)


def rotation_onto(d: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The smallest rotations taking the directions ``d`` onto ``u``: ``R @ d = u`` (normalised).

    Rodrigues' formula about ``d × u`` by the angle between them; opposite directions turn by
    180° about an axis perpendicular to ``d`` (:func:`_perpendicular`). Args: d, u (B, 3), any
    non-zero length. Returns (B, 3, 3) in ``d``'s dtype, orthonormal, det +1; computed in float64
    (in float32 the axis of nearly opposite directions, a rounding error over a tiny sine, tilts).
    """
    _check_vec3(d, "d")
    _check_vec3(u, "u", tuple(d.shape))
    out_dtype = d.dtype
    d = F.normalize(d.double(), dim=-1, eps=1e-12)
    u = F.normalize(u.double(), dim=-1, eps=1e-12)
    axis = torch.cross(d, u, dim=-1)
    sin = axis.norm(dim=-1)
    cos = (d * u).sum(-1)
    axis = torch.where(sin[:, None] > 1e-6, axis / sin.clamp_min(1e-12)[:, None], _perpendicular(d))
    angle = torch.atan2(sin, cos)
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    return torch.stack([_rodrigues(e.expand_as(d), axis, angle) for e in eye], dim=-1).to(out_dtype)


def rotation_from_axes(r_x: torch.Tensor, r_y: torch.Tensor, conf_x: torch.Tensor | None = None,
                       conf_y: torch.Tensor | None = None,
                       sym: torch.Tensor | None = None) -> torch.Tensor:
    """Rotation matrices from the two regressed axis vectors.

    Non-symmetric samples: GPV-Pose's confidence-weighted symmetric Gram-Schmidt
    (``get_vertical_rot_vec``): both vectors are rotated in their common plane until they are
    perpendicular, the one with the higher confidence moving less - ``r_y`` by
    ``conf_x / (conf_x + conf_y) * (phi - pi/2)`` and ``r_x`` by the rest, ``phi`` being the angle
    between them - then ``R = [x, y, x × y]`` (:func:`rot_mat_y_first` for exactness).
    Rotationally symmetric samples (``sym`` True): ``r_x`` is ambiguous, so R is built from
    ``r_y`` alone (y-first with a reference x that depends on ``r_y`` only).

    Args:
        r_x, r_y: (B, 3) predicted first and second columns (need not be unit or perpendicular).
        conf_x, conf_y: (B,) positive confidences; None = equal weights.
        sym: (B,) bool, rotational symmetry about y; None = all False.
    Returns:
        (B, 3, 3) rotations, orthonormal, det +1.
    """
    _check_vec3(r_x, "r_x")
    _check_vec3(r_y, "r_y", tuple(r_x.shape))
    b = r_x.shape[0]
    ones = torch.ones(b, dtype=r_x.dtype, device=r_x.device)
    conf_x = ones if conf_x is None else conf_x.reshape(b).to(r_x.dtype)
    conf_y = ones if conf_y is None else conf_y.reshape(b).to(r_x.dtype)
    sym = torch.zeros(b, dtype=torch.bool, device=r_x.device) if sym is None else sym.reshape(b).bool()

    y = F.normalize(r_y, dim=-1, eps=1e-12)
    x = F.normalize(r_x, dim=-1, eps=1e-12)
    n = torch.cross(y, x, dim=-1)
    n_norm = n.norm(dim=-1, keepdim=True)
    # Parallel vectors leave the plane undefined: any axis perpendicular to y will do.
    degenerate = n_norm < 1e-6
    n = torch.where(degenerate, _perpendicular(y), n / n_norm.clamp_min(1e-6))
    phi = torch.acos((y * x).sum(-1).clamp(-1 + 1e-7, 1 - 1e-7))
    excess = phi - math.pi / 2
    w = conf_x + conf_y + 1e-8
    y_new = _rodrigues(y, n, conf_x / w * excess)
    x_new = _rodrigues(x, n, -conf_y / w * excess)
    R_full = rot_mat_y_first(y_new, x_new)
    R_sym = rot_mat_y_first(y, _perpendicular(y))
    return torch.where(sym[:, None, None], R_sym, R_full)


def mirror_signs(sym_type: torch.Tensor) -> torch.Tensor:
    """(B, 3) per-axis signs of F_mir (Eq. 5) for (B,) int ``sym_type`` (SYMMETRY_TYPES index)."""
    sym_type = torch.as_tensor(sym_type)
    if sym_type.dtype.is_floating_point or ((sym_type < 0) | (sym_type > 2)).any():
        raise ValueError(f"sym_type: expected integers in 0..2 (none, rotational, reflection), got {sym_type}")
    return MIRROR_SIGN_TABLE.to(sym_type.device)[sym_type.long()]


def mirror_points(points: torch.Tensor, sym_type: torch.Tensor) -> torch.Tensor:
    """F_mir applied to canonical-frame (B, N, 3) ``points`` per sample's (B,) ``sym_type``."""
    return points * mirror_signs(sym_type).to(points.dtype)[:, None, :]


def mirror_in_camera(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                     sym_type: torch.Tensor) -> torch.Tensor:
    """Eq. 6's target ``R F_mir(R^T (p - t)) + t`` for camera-frame (B, N, 3) ``points``.

    R (B, 3, 3), t (B, 3) m, sym_type (B,). The scale cancels (F_mir is linear), so none is needed.
    """
    canon = (points - t[:, None, :]) @ R
    return mirror_points(canon, sym_type) @ R.transpose(1, 2) + t[:, None, :]


def rotation_about_y(theta: torch.Tensor) -> torch.Tensor:
    """(K, 3, 3) right-handed rotations by (K,) angles ``theta`` (rad) about the y axis."""
    c, s = torch.cos(theta), torch.sin(theta)
    z, o = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack([torch.stack([c, z, s], -1), torch.stack([z, o, z], -1),
                        torch.stack([-s, z, c], -1)], -2)


def spd_canonical_y_rotation(R: torch.Tensor) -> torch.Tensor:
    """SPD's map of a y-symmetric object's GT rotation to a canonical one (``pose_dataset.py``).

    Returns the (B, 3, 3) rotation ``S`` about y such that ``R S`` has the smallest rotation about
    y consistent with ``R`` (SPD: theta_x = R00 + R22, theta_y = R02 - R20); SPD then uses
    ``R S`` as the rotation and ``nocs @ S`` as the NOCS target.
    """
    tx = R[:, 0, 0] + R[:, 2, 2]
    ty = R[:, 0, 2] - R[:, 2, 0]
    r = torch.sqrt(tx ** 2 + ty ** 2).clamp_min(1e-12)
    c, s = tx / r, ty / r
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, z, -s], -1), torch.stack([z, o, z], -1),
                        torch.stack([s, z, c], -1)], -2)
