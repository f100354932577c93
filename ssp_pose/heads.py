"""The four SSP-Pose heads on top of the shared 3D-GCN features (Fig. 2 of the paper).

* :class:`PoseHead` - direct 9-DoF regression (FS-Net / GPV-Pose): r_y and r_x with a
  confidence each, translation residual to the points' mean, size residual to the category mean.
* :class:`ReconstructionHead` - per point its mirrored point under the sample's symmetry type
  (camera frame) and an inlier logit.
* :class:`DeformationHead` - SPD's deformation field D per prior point.
* :class:`MatchingHead` - SPD's assignment logits (B, N, M) from observed to deformed prior points.

All take channel-last tensors (B, N, C). The references' point-wise 1x1 convolutions
(``nn.Conv1d(k=1)`` on (B, C, N)) are ``nn.Linear`` layers on (B, N, C) here, with batch norm
over the B x N rows (:class:`PointBatchNorm`): the same function and parameters (a Conv1d weight
(out, in, 1) loads as the Linear's (out, in), see :func:`conv1d_to_linear_state`), without the
transposes, and faster on CPU. Per-category outputs (SPD: ``n_cat * 3`` / ``n_cat * nv`` channels
and an ``index_select``) are computed with :class:`CategoryLinear`, which applies only the
sample's own category slice of the last layer - the same function at 1/6 of the work.

The references feed every head the concatenation of per-point features and global features
repeated at every point (``torch.cat([f, g.repeat(1, 1, N)], 1)``). Here a head takes the two
apart and its first layer applies the global columns of its weight once per sample
(:func:`_mlp_on_pieces`): ``W [f; g] + b = W_f f + (W_g g + b)``, the same function without the
B x N x G broadcast copy or the G / (C + G) of the first layer's work it costs (28-44 % of it at
the shipped widths).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class PointBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over the channels of a channel-last (B, N, C) or (B, C) tensor: the
    statistics of ``BatchNorm1d`` on the (B, C, N) transpose, without the transposes."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim == 3:
            b, n, c = x.shape
            return super().forward(x.reshape(b * n, c)).view(b, n, c)
        return super().forward(x)


def _mlp(in_dim: int, widths, batch_norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in widths:
        layers.append(nn.Linear(in_dim, w))
        if batch_norm:
            layers.append(PointBatchNorm(w))
        layers.append(nn.ReLU(inplace=True))
        in_dim = w
    return nn.Sequential(*layers)


def _mlp_on_pieces(mlp: nn.Sequential, pieces) -> torch.Tensor:
    """``mlp(cat(pieces))`` where a piece is per point, (B, N, C), or per sample, (B, C), the
    same at every point, without broadcasting the per-sample pieces: the first ``nn.Linear``'s
    weight columns of the per-point pieces act on the B x N rows, those of the per-sample pieces
    on the B rows (with the bias), and the two add. Returns (B, N, C_out) as ``mlp`` would on the
    concatenation (equal up to floating-point summation order)."""
    first = mlp[0]
    if not isinstance(first, nn.Linear):
        raise ValueError(f"_mlp_on_pieces: the first layer must be nn.Linear, got {type(first).__name__}")
    start, w_point, w_sample, x_point, x_sample = 0, [], [], [], []
    for x in pieces:
        c = x.shape[-1]
        (w_point if x.ndim == 3 else w_sample).append(first.weight[:, start:start + c])
        (x_point if x.ndim == 3 else x_sample).append(x)
        start += c
    if start != first.in_features or not x_point:
        raise ValueError(f"_mlp_on_pieces: pieces of {start} channels ({len(x_point)} per point) for a "
                         f"layer of {first.in_features} inputs")

    def cat(ts, dim):
        return ts[0] if len(ts) == 1 else torch.cat(ts, dim)

    h = torch.matmul(cat(x_point, -1), cat(w_point, 1).t())
    if x_sample:
        h = h + torch.addmm(first.bias, cat(x_sample, -1), cat(w_sample, 1).t())[:, None]
    else:
        h = h + first.bias
    for layer in mlp[1:]:
        h = layer(h)
    return h


def conv1d_to_linear_state(state: dict, model: nn.Module, prefix: str = "") -> None:
    """In place: reshape the (out, in, 1) weights of a checkpoint written when the heads were
    ``Conv1d(k=1)`` layers to the (out, in) of their ``nn.Linear`` replacements."""
    params = dict(model.named_parameters())
    for key, value in list(state.items()):
        name = key[len(prefix):] if key.startswith(prefix) else None
        p = params.get(name) if name is not None else None
        if p is not None and isinstance(value, torch.Tensor) and value.ndim == 3 and value.shape[-1] == 1 \
                and p.ndim == 2 and tuple(value.shape[:2]) == tuple(p.shape):
            state[key] = value[..., 0]


class CategoryLinear(nn.Module):
    """Point-wise linear layer with one weight set per category.

    forward(x (B, N, C_in), category (B,)) -> (B, N, C_out), using category ``c``'s weights for
    each sample. Equal to SPD's ``Conv1d(C_in, n_cat * C_out)`` followed by selecting the
    sample's ``C_out`` channels.
    """

    def __init__(self, in_dim: int, out_dim: int, n_categories: int, init_std: float | None = None):
        super().__init__()
        conv = nn.Conv1d(in_dim, n_categories * out_dim, 1)  # PyTorch's default init, as SPD
        self.weight = nn.Parameter(conv.weight.detach().view(n_categories, out_dim, in_dim).clone())
        self.bias = nn.Parameter(conv.bias.detach().view(n_categories, out_dim).clone())
        if init_std is not None:
            nn.init.normal_(self.weight, 0.0, init_std)

    def forward(self, x: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
        c = category.long()
        return torch.baddbmm(self.bias[c][:, None, :], x, self.weight[c].transpose(1, 2))


class PoseHead(nn.Module):
    """Direct pose regression (the only head run at inference).

    Rotation: two GPV-Pose ``RotHead``s (point-wise 1024, 256, max pool, 256, dropout, 4 outputs:
    confidence logit + 3-vector) for r_y ("green") and r_x ("red"); vectors are normalised and
    confidences sigmoid-ed. Translation and size: GPV-Pose's ``Pose_Ts`` on the features plus the
    centred coordinates, 6 outputs: t residual (m) and size residual (m).

    forward(feat (B, N, C), glob (B, G), centred (B, N, 3)) -> dict of
        r_x, r_y (B, 3) unit; conf_x, conf_y (B,) in (0, 1); t_residual (B, 3); size_residual (B, 3).
    ``in_dim`` is C + G: the branches read ``[feat; glob]`` at every point (GPV-Pose's layout).
    """

    def __init__(self, in_dim: int, widths=(1024, 256, 256), dropout: float = 0.2):
        super().__init__()
        w1, w2, w3 = widths

        def branch(d_in: int, d_out: int) -> nn.ModuleDict:
            return nn.ModuleDict({
                "local": _mlp(d_in, (w1, w2), batch_norm=True),
                "global": nn.Sequential(nn.Linear(w2, w3), PointBatchNorm(w3), nn.ReLU(inplace=True),
                                        nn.Dropout(dropout), nn.Linear(w3, d_out)),
            })

        self.rot_y = branch(in_dim, 4)
        self.rot_x = branch(in_dim, 4)
        self.ts = branch(in_dim + 3, 6)
        self._init_weights()

    def _init_weights(self):
        # GPV-Pose: normal(0, 0.001) convolutions, unit batch norm; keeps early outputs near the
        # residual means.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 1e-3)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm1d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def pooled(self, name: str, feat: torch.Tensor, glob: torch.Tensor,
               centred: torch.Tensor | None = None) -> torch.Tensor:
        """Branch ``name``'s (``rot_y``, ``rot_x``, ``ts``: it also takes ``centred``) point-wise
        layers on ``[feat; glob (; centred)]``, max-pooled over the points: (B, w2)."""
        pieces = (feat, glob) if centred is None else (feat, glob, centred.to(feat.dtype))
        return _mlp_on_pieces(getattr(self, name)["local"], pieces).max(dim=1).values

    def forward(self, feat: torch.Tensor, glob: torch.Tensor, centred: torch.Tensor) -> dict[str, torch.Tensor]:
        ry = self.rot_y["global"](self.pooled("rot_y", feat, glob))
        rx = self.rot_x["global"](self.pooled("rot_x", feat, glob))
        ts = self.ts["global"](self.pooled("ts", feat, glob, centred))
        # The unit axes and the residuals in float32 under autocast too (bf16 normalisation of the
        # small early outputs gave NaN gradients).
        ry, rx, ts = ry.float(), rx.float(), ts.float()
        return {
            **self.r_y_outputs(ry),
            "r_x": F.normalize(rx[:, 1:], dim=-1, eps=1e-6), "conf_x": torch.sigmoid(rx[:, 0]),
            "t_residual": ts[:, :3], "size_residual": ts[:, 3:],
        }

    @staticmethod
    def r_y_outputs(ry: torch.Tensor) -> dict[str, torch.Tensor]:
        """The r_y branch's raw (B, 4) output as ``r_y`` (unit) and ``conf_y``."""
        return {"r_y": F.normalize(ry[:, 1:4], dim=-1, eps=1e-6), "conf_y": torch.sigmoid(ry[:, 0])}


class ReconstructionHead(nn.Module):
    """Symmetry reconstruction and inlier mask (Sec. III-D, III-C).

    Input: observed per-point features, the global feature, the centred coordinates and the
    sample's symmetry type S as a one-hot (3: none, rotational, reflection). Output per point:
    its mirrored point under S as an offset from the points' mean (the model adds the mean back,
    giving camera-frame metres) and an inlier logit.

    forward(feat (B, N, C), glob (B, G), centred (B, N, 3), sym_onehot (B, 3)) ->
        (mirrored_centred (B, N, 3), inlier_logit (B, N)); ``in_dim`` is C + G.
    """

    def __init__(self, in_dim: int, widths=(512, 256, 128)):
        super().__init__()
        self.body = _mlp(in_dim + 3 + 3, widths, batch_norm=True)
        self.out = nn.Linear(widths[-1], 4)
        # Start from "mirrored point = the points' mean, inlier probability 0.5" rather than
        # offsets of order 1 m from PyTorch's default init.
        nn.init.normal_(self.out.weight, 0.0, 1e-3)
        nn.init.zeros_(self.out.bias)

    def forward(self, feat, glob, centred, sym_onehot):
        y = self.out(_mlp_on_pieces(self.body, (feat, glob, centred.to(feat.dtype), sym_onehot.to(feat.dtype))))
        return y[..., :3], y[..., 3]


class DeformationHead(nn.Module):
    """SPD's deformation field: per prior point a displacement (NOCS units).

    Input per prior point: prior features, prior global feature, observed global feature
    (RBP-Pose / GPV-Pose's shape-prior branch layout; category one-hot is inside the features).
    The last layer is per category and initialised small (SPD: normal(0, 1e-4)) so that training
    starts from the undeformed prior.

    forward(prior_feat (B, M, C), prior_global (B, G), obs_global (B, G), category (B,)) -> (B, M, 3).
    """

    def __init__(self, in_dim: int, widths=(512, 256), n_categories: int = 6):
        super().__init__()
        self.body = _mlp(in_dim, widths, batch_norm=False)
        self.out = CategoryLinear(widths[-1], 3, n_categories, init_std=1e-4)

    def forward(self, prior_feat, prior_global, obs_global, category):
        return self.out(_mlp_on_pieces(self.body, (prior_feat, prior_global, obs_global)), category)


class MatchingHead(nn.Module):
    """SPD's assignment matrix: logits (B, N, M), softmax over the M prior points.

    Input per observed point: observed features, observed global feature, prior global feature.

    forward(obs_feat (B, N, C), obs_global (B, G), prior_global (B, G), category (B,)) -> (B, N, M).
    """

    def __init__(self, in_dim: int, n_prior_points: int, widths=(512, 256), n_categories: int = 6):
        super().__init__()
        self.n_prior_points = n_prior_points
        self.body = _mlp(in_dim, widths, batch_norm=False)
        self.out = CategoryLinear(widths[-1], n_prior_points, n_categories)

    def forward(self, obs_feat, obs_global, prior_global, category):
        return self.out(_mlp_on_pieces(self.body, (obs_feat, obs_global, prior_global)), category)
