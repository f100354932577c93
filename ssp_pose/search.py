"""Rotation search for uncertain estimates: an inference option of ours, not the paper's.

Why. The pose head fits objects standing upright and fails on toppled ones (a lying bottle or can:
``scripts/pose_by_tilt.py`` splits the two), answering with a direction near the table normal and
a confidence ``conf_y`` near 0, while the same points turned upright about their centroid get their
axis and a confidence near 1. So where the first estimate is unsure, the points are turned so that a candidate direction
becomes the "up" the network expects, and the network itself says which turn it recognises.

What runs, per instance of a searched category (:data:`SEARCHED_CATEGORIES`: all but the camera)
whose first ``conf_y`` is below ``conf_below`` (the others keep the first estimate, so an upright
scene costs one forward):

1. *Search*: ``n_lines`` axis lines ``d_k`` spread over the sphere (the upper half of a Fibonacci
   lattice of twice as many directions, about 29° apart for 24); each turn ``Q_k`` (about the
   points' centroid) takes ``d_k`` onto the first estimate's r_y (the network's "up" when it is
   lost). A line's other direction is not tried: it turns the body onto the same upright line,
   upside down, which the pose head answers alike (step 4 chooses the end). The pose head runs on
   all turned copies in one batch; its estimate, turned back, with the highest ``conf_y`` wins.
2. *Refine*: the winner's y axis is turned onto that "up" exactly and the pose head runs once
   more. The result replaces the first estimate only when its ``conf_y`` is higher.
3. *Re-centre* (rotationally symmetric categories: bottle, bowl, can): a turned estimate of a
   lying bottle keeps the first pass's translation, which sits several cm toward the wide end
   (the points' mean; the first pass did not know the axis). The centre's component along the
   new axis is put at the middle of the points' extent along it (their ``extent_quantile`` and
   ``1 - extent_quantile`` quantiles, against outliers): the box centre of a body seen whole,
   as a lying one is from the side. Other categories keep the first translation; sizes are the
   first pass's.
4. *End* (configurations with the prior branch, given the ``prior``): which end of the axis is
   up is the part the pose head cannot tell on a lying object (both ends turned upright look
   upright to it). The matching branch's NOCS ``C`` of the original points decides: among the
   estimate and its half-turns (about x; for the categories without rotational symmetry also
   about z) the one whose implied NOCS ``R^T (p - t) / ||size||`` (Eq. 2) is nearest ``C`` on
   average wins - for the symmetric categories compared by height and radius only, as their
   NOCS are defined up to a turn about y; for mugs after the turn about y that fits the two best
   (a hidden handle leaves both branches' turn about y free, and a disagreement of more than about
   150 degrees there made a half-turn look nearer than the right answer).

Cameras are not searched: a camera is a box with a lens, no axis, and its confident turns are as
often the box upside down or back to front (searching them lowered the camera's 10°5cm). Measured
effects: ``docs/RESULTS.md``, *Pose (network)*. The defaults (:data:`CONF_BELOW`, 0.02) are not tuned.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from simdata import categories
from simdata.utils.checks import check_integer
from ssp_pose.geometry import CATEGORY_IS_ROTATIONAL, rotation_onto

#: The Predictor searches by default (pose-head configurations; ``rotation_search=None``): on
#: val it raised every mean, with the refinement and without (docs/RESULTS.md, *Pose refinement*).
DEFAULT_ROTATION_SEARCH = True
#: First-pass ``conf_y`` below which an instance is searched.
CONF_BELOW = 0.5
#: Candidate axis lines of the search.
N_LINES = 24
#: Categories whose unsure estimates are searched (module docstring: not the camera).
SEARCHED_CATEGORIES = ("bottle", "bowl", "can", "laptop", "mug")
#: The mug's category index (0..5, as ``category`` tensors hold it): its end is chosen yaw-free.
_MUG_INDEX = categories.get("mug").class_id - 1
_SEARCHED = torch.tensor([c.name in SEARCHED_CATEGORIES for c in categories.CATEGORIES])
#: Lower quantile of the points' extent along the axis used to re-centre (upper: 1 - it).
EXTENT_QUANTILE = 0.02

# Half-turns about x (y -> -y, z -> -z) and about z (x -> -x, y -> -y), right-multiplied.
_HALF_TURN_X = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
_HALF_TURN_Z = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))


def search_lines(n: int) -> torch.Tensor:
    """(n, 3) unit vectors, one per axis line, spread evenly: the z > 0 half of
    ``sphere_directions(2 n)`` (the lattice is symmetric in z, so exactly n)."""
    check_integer(n, "n", lo=1)
    dirs = sphere_directions(2 * n)
    return dirs[dirs[:, 2] > 0]


def sphere_directions(n: int) -> torch.Tensor:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice), deterministic."""
    check_integer(n, "n", lo=2)
    i = torch.arange(n, dtype=torch.float64) + 0.5
    polar = torch.arccos(1 - 2 * i / n)
    azimuth = math.pi * (1 + 5 ** 0.5) * i
    return torch.stack((torch.cos(azimuth) * torch.sin(polar), torch.sin(azimuth) * torch.sin(polar),
                        torch.cos(polar)), dim=-1).float()


def _turned_pose(model, points: torch.Tensor, category: torch.Tensor, turn: torch.Tensor):
    """The pose head on ``points`` (B, N, 3) turned by ``turn`` (B, 3, 3) about their centroid;
    returns the rotation turned back (B, 3, 3) and ``conf_y`` (B,)."""
    centre = points.mean(dim=1, keepdim=True)
    out = model.forward_pose((points - centre) @ turn.transpose(1, 2) + centre, category)
    return turn.transpose(1, 2) @ out["R"], out["conf_y"].reshape(-1)


def _recentre_on_axis(points: torch.Tensor, t: torch.Tensor, axis: torch.Tensor,
                      quantile: float) -> torch.Tensor:
    """t (B, 3) with its component along unit ``axis`` (B, 3) moved to the middle of the points'
    (B, N, 3) extent along it."""
    along = ((points - t[:, None]) * axis[:, None]).sum(-1)
    q = torch.quantile(along, torch.tensor([quantile, 1 - quantile], dtype=along.dtype, device=along.device),
                       dim=1)
    return t + 0.5 * (q[0] + q[1])[:, None] * axis


def _turned_about_y_onto(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` (B, N, 3) turned about y by the angle that brings its (x, z) nearest ``b``'s in the
    least-squares sense (the closed-form 2D Procrustes angle, per batch element)."""
    ax, az, bx, bz = a[..., 0], a[..., 2], b[..., 0], b[..., 2]
    # the angle th that makes (cos th ax + sin th az, -sin th ax + cos th az) nearest (bx, bz)
    th = torch.atan2((az * bx - ax * bz).sum(-1), (ax * bx + az * bz).sum(-1))[:, None]
    c, s_ = torch.cos(th), torch.sin(th)
    return torch.stack([c * ax + s_ * az, a[..., 1], -s_ * ax + c * az], dim=-1)


def _nocs_discrepancy(points, R, t, size, nocs, rotational, yaw_free=None) -> torch.Tensor:
    """(B,) mean distance between the NOCS a pose implies (Eq. 2) and predicted ``nocs``.

    points (B, N, 3) m, R (B, 3, 3), t (B, 3) m, size (B, 3) m, nocs (B, N, 3), rotational (B,) bool
    (compared by height and radius only), yaw_free (B,) bool (compared after the best turn about y)."""
    implied = (points - t[:, None]) @ R / size.norm(dim=-1)[:, None, None]
    full = (implied - nocs).norm(dim=-1)
    if yaw_free is not None and bool(yaw_free.any()):
        full = torch.where(yaw_free[:, None], (_turned_about_y_onto(implied, nocs) - nocs).norm(dim=-1), full)
    height_radius = (implied[..., 1] - nocs[..., 1]).abs() + \
        (implied[..., [0, 2]].norm(dim=-1) - nocs[..., [0, 2]].norm(dim=-1)).abs()
    return torch.where(rotational[:, None], height_radius, full).mean(dim=1)


def _choose_end(model, points, category, R, t, size, prior, rotational) -> torch.Tensor:
    """R (B, 3, 3) or one of its half-turns, whichever agrees best with the matching branch.

    points (B, N, 3), category (B,), t (B, 3), size (B, 3), prior (6, M, 3), rotational (B,) bool."""
    nocs = model.forward_nocs(points, category, prior[category])["nocs"]
    turns = torch.stack([torch.eye(3), _HALF_TURN_X, _HALF_TURN_Z]).to(R)
    yaw_free = category == _MUG_INDEX
    cost = torch.stack([_nocs_discrepancy(points, R @ h, t, size, nocs, rotational, yaw_free) for h in turns])
    cost[2, rotational] = math.inf  # about z is the same line as about x for a symmetric body
    return R @ turns[cost.argmin(dim=0)]


@torch.no_grad()
def search_uncertain(model, points: torch.Tensor, category: torch.Tensor, first: dict,
                     prior: torch.Tensor | None = None, conf_below: float = CONF_BELOW,
                     n_lines: int = N_LINES,
                     extent_quantile: float = EXTENT_QUANTILE) -> dict[str, torch.Tensor]:
    """Search the rotation of the unsure instances of :data:`SEARCHED_CATEGORIES` (module docstring).

    Args:
        model: an :class:`ssp_pose.model.SSPPose` with the pose head, in eval mode.
        points: (B, N, 3) camera-frame points, m; category: (B,) int 0..5.
        first: :meth:`~ssp_pose.model.SSPPose.forward_pose`'s output on them (``R, t, size, r_y,
            conf_y``).
        prior: (6, M, 3) category priors (``model.n_prior_points``) for the end choice; None, or a
            model without the prior branch, skips it.
        conf_below, n_lines, extent_quantile: the module's constants.
    Returns: ``R`` (B, 3, 3), ``t`` (B, 3), ``size`` (B, 3) - the first estimate where it was sure or
    the search did not beat it - and ``searched`` (B,) bool, True where the search's answer is used.
    """
    R, t, size = first["R"].clone(), first["t"].clone(), first["size"].clone()
    conf = first["conf_y"].reshape(-1)
    searched = torch.zeros(conf.shape[0], dtype=torch.bool, device=conf.device)
    idx = torch.nonzero((conf < conf_below) & _SEARCHED.to(category.device)[category]).reshape(-1)
    result = {"R": R, "t": t, "size": size, "searched": searched}
    if idx.numel() == 0:
        return result
    pts, cat, m = points[idx], category[idx], idx.numel()
    up = F.normalize(first["r_y"][idx], dim=-1)
    lines = search_lines(n_lines).to(pts)
    turns = rotation_onto(lines.repeat(m, 1), up.repeat_interleave(n_lines, dim=0))
    R_k, conf_k = _turned_pose(model, pts.repeat_interleave(n_lines, dim=0), cat.repeat_interleave(n_lines),
                               turns)
    best = conf_k.view(m, n_lines).argmax(dim=1)
    y_best = R_k.view(m, n_lines, 3, 3)[torch.arange(m), best][:, :, 1]
    R_new, conf_new = _turned_pose(model, pts, cat, rotation_onto(y_best, up))
    better = conf_new > conf[idx]
    if not better.any():
        return result
    # Re-centring and the end choice only for the answers that replace the first estimate.
    keep, pts, cat, R_new = idx[better], pts[better], cat[better], R_new[better]
    rotational = CATEGORY_IS_ROTATIONAL.to(cat.device)[cat]
    t_new = torch.where(rotational[:, None], _recentre_on_axis(pts, t[keep], R_new[:, :, 1], extent_quantile),
                        t[keep])
    if prior is not None and getattr(model, "deform_head", None) is not None:
        R_new = _choose_end(model, pts, cat, R_new, t_new, size[keep], prior.to(pts), rotational)
    R[keep], t[keep] = R_new, t_new
    searched[keep] = True
    return result
