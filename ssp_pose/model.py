"""SSP-Pose network (Zhang et al., IROS 2022, Fig. 2): one shared 3D-GCN encoder, four heads.

    points (B, N, 3) m ──► GCN3D ──► F_obs ──► PoseHead ────────► R, t, size       (Direct)
                                      │  └──► ReconstructionHead ► mirrored, mask (Sym. recon.)
    prior (B, M, 3) NOCS ► GCN3D ──► F_prior ► DeformationHead ──► D               (Prior)
                                      F_obs ─► MatchingHead ─────► M;  C = M (P_prior + D)

:meth:`SSPPose.forward` runs every head of the configuration (training);
:meth:`SSPPose.forward_pose` runs only the encoder on the observed points and the pose head
(inference, ~the paper's "only the direct pose regression branch is needed");
:meth:`SSPPose.predict` gives a pose for every configuration - through
:meth:`SSPPose.solve_pose_from_nocs` (Umeyama + RANSAC, SPD's post-processing) for the rows of
Table II without Direct (A2, B1).

Frames and units: observed points and t in the camera frame, metres; size in metres (box
extents); NOCS and the prior in NOCS units (box diagonal 1; mugs body-centred as SPD).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from simdata import categories
from ssp_pose.config import Config, ModelConfig
from ssp_pose.gcn3d import GCN3DEncoder
from ssp_pose.geometry import CATEGORY_IS_ROTATIONAL, SYM_ROTATIONAL, rotation_from_axes
from ssp_pose.heads import (DeformationHead, MatchingHead, PoseHead, ReconstructionHead,
                            conv1d_to_linear_state)

N_CATEGORIES = categories.NUM_CATEGORIES
N_SYM_TYPES = len(categories.SYMMETRY_TYPES)


def _points_tensor(x, name: str, n_expected: int | None = None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (B, N, 3), got {tuple(x.shape)}")
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    if n_expected is not None and x.shape[1] != n_expected:
        raise ValueError(f"{name}: expected {n_expected} points (config), got {x.shape[1]}")
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).any(-1).any(-1).nonzero().flatten().tolist()
        raise ValueError(f"{name}: contains NaN or inf (samples {bad})")
    return x


def _index_tensor(x, name: str, batch: int, high: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x)
    x = x.reshape(-1) if x.ndim > 1 and x.numel() == batch else x
    if x.ndim != 1 or x.shape[0] != batch:
        raise ValueError(f"{name}: expected shape ({batch},), got {tuple(x.shape)}")
    if x.dtype.is_floating_point or x.dtype == torch.bool:
        raise ValueError(f"{name}: expected integers, got {x.dtype}")
    if ((x < 0) | (x >= high)).any():
        raise ValueError(f"{name}: values must lie in 0..{high - 1}, got {x.tolist()}")
    return x.long()


def validate_inputs(points, category, prior=None, sym_type=None, n_points=None, n_prior_points=None):
    """Check the network inputs; ValueError naming the argument otherwise.

    points (B, N, 3) float finite; category (B,) int in 0..5 (``class_id - 1``); prior (B, M, 3);
    sym_type (B,) int in 0..2. Returns them as tensors (category / sym_type as int64).
    """
    points = _points_tensor(points, "points", n_points)
    b = points.shape[0]
    category = _index_tensor(category, "category", b, N_CATEGORIES)
    if prior is not None:
        prior = _points_tensor(prior, "prior", n_prior_points)
        if prior.shape[0] != b:
            raise ValueError(f"prior: batch size {prior.shape[0]} != points' {b}")
    if sym_type is not None:
        sym_type = _index_tensor(sym_type, "sym_type", b, N_SYM_TYPES)
    return points, category, prior, sym_type


class SSPPose(nn.Module):
    """SSP-Pose for one :class:`~ssp_pose.config.Config` (or its ``model`` part).

    forward(batch) -> dict. ``batch`` is a collated :class:`ssp_pose.data.dataset.Sample` dict; used keys:
    ``points`` (B, N, 3), ``category`` (B,), ``prior`` (B, M, 3) when ``prior``, ``sym_type``
    (B,) when ``sym_recon`` (else optional: it only selects which samples take R from r_y alone).
    Output keys by switch:

    * direct: ``r_x, r_y`` (B, 3) unit, ``conf_x, conf_y`` (B,), ``R`` (B, 3, 3) (r_y alone for
      rotational samples), ``R_full`` (B, 3, 3) (both axes, for the consistency loss), ``t`` (B, 3),
      ``t_residual``, ``size`` (B, 3) m, ``size_residual``;
    * sym_recon: ``mirrored`` (B, N, 3) camera frame m, ``inlier_logit``, ``inlier_prob`` (B, N);
    * prior: ``deltas`` (B, M, 3), ``deformed_prior`` (B, M, 3), ``assign_logits`` (B, N, M),
      ``nocs`` (B, N, 3) = softmax(assign) @ (prior + deltas).

    Always: ``points_mean`` (B, 3).
    """

    def __init__(self, config: Config | ModelConfig):
        super().__init__()
        cfg = config.model if isinstance(config, Config) else config
        if not isinstance(cfg, ModelConfig):
            raise ValueError(f"config: expected a Config or ModelConfig, got {type(config).__name__}")
        self.cfg = cfg
        self.encoder = GCN3DEncoder(cfg.gcn_widths, cfg.neighbor_num, cfg.support_num, cfg.pool_rate,
                                    N_CATEGORIES)
        p_dim, g_dim = self.encoder.point_dim, self.encoder.global_dim
        self.pose_head = (PoseHead(p_dim + g_dim, cfg.pose_widths, cfg.dropout)
                          if cfg.direct else None)
        self.recon_head = ReconstructionHead(p_dim + g_dim, cfg.recon_widths) if cfg.sym_recon else None
        if cfg.prior:
            self.deform_head = DeformationHead(p_dim + 2 * g_dim, cfg.deform_widths, N_CATEGORIES)
            self.match_head = MatchingHead(p_dim + 2 * g_dim, cfg.n_prior_points, cfg.match_widths,
                                           N_CATEGORIES)
        else:
            self.deform_head = self.match_head = None
        self.register_buffer("mean_sizes", torch.tensor(categories.MEAN_SIZES_M, dtype=torch.float32),
                             persistent=False)
        # Checkpoints written when the heads were Conv1d(k=1) layers load unchanged.
        self._register_load_state_dict_pre_hook(
            lambda state, prefix, *args: conv1d_to_linear_state(state, self, prefix))

    # ----------------------------------------------------------------------------------------
    def _encode_obs(self, points, category):
        mean = points.mean(dim=1)
        centred = points - mean[:, None]
        feat, glob = self.encoder(centred, category)
        return mean, centred, feat, glob

    def _pose(self, feat, glob, centred, mean, category, sym_rot):
        out = self.pose_head(feat, glob, centred)
        out["t"] = out["t_residual"] + mean
        out["size"] = out["size_residual"] + self.mean_sizes[category].to(out["size_residual"].dtype)
        out["R"] = rotation_from_axes(out["r_x"], out["r_y"], out["conf_x"], out["conf_y"], sym_rot)
        return out

    def _encode_prior(self, prior, category):
        """The encoder on the priors, run once per category present in the batch.

        Samples of one category share its prior (the dataset hands out ``prior[category]``), so
        the encoder runs on at most 6 clouds instead of B and the features are gathered back:
        the same function (batch norm's statistics over unique priors equal those over the
        batch whenever the categories are equally represented) at a fraction of the work.
        Batches whose same-category priors differ are encoded sample by sample."""
        cats, inverse = torch.unique(category, return_inverse=True)
        first = torch.full((cats.shape[0],), category.shape[0], dtype=torch.long, device=category.device)
        first = first.scatter_reduce(0, inverse, torch.arange(category.shape[0], device=category.device),
                                     reduce="amin")
        unique_prior = prior[first]
        if cats.shape[0] == category.shape[0] or not torch.equal(unique_prior[inverse], prior):
            return self.encoder(prior, category, prior=True)
        feat_u, glob_u = self.encoder(unique_prior, cats, prior=True)
        return feat_u[inverse], glob_u[inverse]

    def _nocs(self, feat_obs, glob_obs, prior, category):
        feat_p, glob_p = self._encode_prior(prior, category)
        deltas = self.deform_head(feat_p, glob_p, glob_obs, category)
        logits = self.match_head(feat_obs, glob_obs, glob_p, category)
        deformed = prior + deltas
        nocs = torch.bmm(F.softmax(logits, dim=2), deformed)
        return {"deltas": deltas, "deformed_prior": deformed, "assign_logits": logits, "nocs": nocs}

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        if not isinstance(batch, dict):
            raise ValueError(f"batch: expected a dict of tensors, got {type(batch).__name__}")
        for key in ("points", "category") + (("prior",) if self.cfg.prior else ()) + \
                (("sym_type",) if self.cfg.sym_recon else ()):
            if key not in batch:
                raise ValueError(f"batch: missing key {key!r} (needed by this configuration)")
        points, category, prior, sym_type = validate_inputs(
            batch["points"], batch["category"], batch.get("prior") if self.cfg.prior else None,
            batch.get("sym_type"), self.cfg.n_points, self.cfg.n_prior_points)
        if self.training and points.shape[0] < 2 and self.pose_head is not None:
            raise ValueError("batch: training mode needs at least 2 samples (the pose head's batch norm "
                             "after the global max pool); call .eval() to run single samples")
        mean, centred, feat, glob = self._encode_obs(points, category)
        out: dict[str, torch.Tensor] = {"points_mean": mean}
        if self.pose_head is not None:
            sym_rot = (sym_type == SYM_ROTATIONAL) if sym_type is not None else \
                CATEGORY_IS_ROTATIONAL.to(category.device)[category]
            out.update(self._pose(feat, glob, centred, mean, category, sym_rot))
            # Detached confidences (GPV-Pose): the geometric losses that use R_full (L_con, and
            # L_recon with the predicted pose) move the axes, not the confidences.
            out["R_full"] = rotation_from_axes(out["r_x"], out["r_y"], out["conf_x"].detach(),
                                               out["conf_y"].detach())
        if self.recon_head is not None:
            sym_onehot = F.one_hot(sym_type, N_SYM_TYPES).to(points.dtype)
            mirrored, logit = self.recon_head(feat, glob, centred, sym_onehot)
            out["mirrored"] = mirrored + mean[:, None]
            out["inlier_logit"] = logit
            out["inlier_prob"] = torch.sigmoid(logit)
        if self.deform_head is not None:
            out.update(self._nocs(feat, glob, prior, category))
        return out

    # ----------------------------------------------------------------------------------------
    def forward_pose(self, points: torch.Tensor, category: torch.Tensor,
                     sym_rotational: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Inference path: encoder on the observed points and the pose head, nothing else.

        Args:
            points: (B, N, 3) camera frame, m.
            category: (B,) int 0..5.
            sym_rotational: (B,) bool, take R from r_y alone; None = the category's own symmetry
                (bottle, bowl, can; a mug is treated as not rotational since handle visibility is
                unknown at inference).
        Returns: dict with ``R`` (B, 3, 3), ``t`` (B, 3) m, ``size`` (B, 3) m, and ``r_x, r_y,
        conf_x, conf_y, t_residual, size_residual``.
        """
        if self.pose_head is None:
            raise ValueError("forward_pose: this configuration has no pose head (direct: false); "
                             "use predict(), which solves the pose from the predicted NOCS")
        points, category, _, _ = validate_inputs(points, category)
        if sym_rotational is None:
            sym_rotational = CATEGORY_IS_ROTATIONAL.to(category.device)[category]
        mean, centred, feat, glob = self._encode_obs(points, category)
        return self._pose(feat, glob, centred, mean, category, sym_rotational.reshape(-1).bool())

    def forward_nocs(self, points: torch.Tensor, category: torch.Tensor,
                     prior: torch.Tensor) -> dict[str, torch.Tensor]:
        """The matching branch alone: encoder on points and prior, deformation and matching heads.

        Args: points (B, N, 3) camera frame, m; category (B,) int 0..5; prior (B, M, 3) NOCS.
        Returns: dict ``nocs`` (B, N, 3), ``deformed_prior`` (B, M, 3), ``deltas``, ``assign_logits``.
        """
        points, category, prior, _ = validate_inputs(points, category, prior,
                                                     n_prior_points=self.cfg.n_prior_points)
        return self._forward_nocs_checked(points, category, prior)

    def _forward_nocs_checked(self, points, category, prior) -> dict[str, torch.Tensor]:
        """:meth:`forward_nocs` on inputs :func:`validate_inputs` has already checked."""
        if self.deform_head is None:
            raise ValueError("forward_nocs: this configuration has no prior branch (prior: false)")
        _, _, feat, glob = self._encode_obs(points, category)
        return self._nocs(feat, glob, prior, category)

    def predict(self, points: torch.Tensor, category: torch.Tensor, prior: torch.Tensor | None = None,
                sym_rotational: torch.Tensor | None = None,
                rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """A pose for every configuration: the pose head when ``direct``, else Umeyama + RANSAC on
        the predicted NOCS (:meth:`solve_pose_from_nocs`). Same shapes as :meth:`forward_pose`."""
        if self.pose_head is not None:
            return self.forward_pose(points, category, sym_rotational)
        if prior is None:
            raise ValueError("prior: required when the configuration has no pose head (direct: false)")
        points, category, prior, _ = validate_inputs(points, category, prior,
                                                     n_prior_points=self.cfg.n_prior_points)
        out = self._forward_nocs_checked(points, category, prior)
        if rng is None:
            rng = np.random.default_rng(self.cfg.ransac_seed)
        pose = self.solve_pose_from_nocs(out["nocs"], points, out["deformed_prior"], rng)
        pose.update(out)
        return pose

    def solve_pose_from_nocs(self, nocs: torch.Tensor, points: torch.Tensor,
                             deformed_prior: torch.Tensor,
                             rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """SPD's post-processing: pose from predicted NOCS by Umeyama with RANSAC.

        Per sample, duplicate observed points are dropped (SPD keeps unique pixels), then
        ``points ~= s R nocs + t`` is fitted with :func:`ssp_pose.align.ransac_umeyama` (SPD
        defaults; ``model.ransac_*``). Size as SPD's ``evaluate.py``: NOCS size
        ``2 max |P_prior + D|`` per axis, metric size = NOCS size x s. When RANSAC finds no
        hypothesis, a plain Umeyama fit on all points is used, and when that is degenerate too
        the pose is identity at the points' mean (SPD: identity); ``success`` says which.

        Args: nocs (B, N, 3), points (B, N, 3) m, deformed_prior (B, M, 3), rng.
        Returns: dict ``R`` (B, 3, 3), ``t`` (B, 3), ``scale`` (B,), ``nocs_size`` (B, 3),
        ``size`` (B, 3) m, ``success`` (B,) bool.
        """
        from ssp_pose.align import AlignmentError, ransac_umeyama, umeyama

        nocs_np = nocs.detach().cpu().double().numpy()
        pts_np = points.detach().cpu().double().numpy()
        nocs_size = 2.0 * deformed_prior.detach().cpu().double().abs().amax(dim=1).numpy()
        b = nocs_np.shape[0]
        Rs, ts, ss, ok = np.tile(np.eye(3), (b, 1, 1)), pts_np.mean(axis=1), np.ones(b), np.zeros(b, bool)
        for i in range(b):
            _, keep = np.unique(pts_np[i], axis=0, return_index=True)
            keep = np.sort(keep)
            src, dst = nocs_np[i][keep], pts_np[i][keep]
            try:
                s, R, t, _ = ransac_umeyama(src, dst, rng, iterations=self.cfg.ransac_iterations,
                                            inlier_threshold=self.cfg.ransac_inlier_threshold)
                ok[i] = True
            except AlignmentError:
                try:
                    s, R, t = umeyama(src, dst)
                except ValueError:
                    continue
            Rs[i], ts[i], ss[i] = R, t, s
        dev, dt = points.device, points.dtype
        return {"R": torch.as_tensor(Rs, dtype=dt, device=dev), "t": torch.as_tensor(ts, dtype=dt, device=dev),
                "scale": torch.as_tensor(ss, dtype=dt, device=dev),
                "nocs_size": torch.as_tensor(nocs_size, dtype=dt, device=dev),
                "size": torch.as_tensor(nocs_size * ss[:, None], dtype=dt, device=dev),
                "success": torch.as_tensor(ok, device=dev)}
