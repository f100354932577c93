"""3D graph convolution (3D-GCN, Lin et al., CVPR 2020) as used by FS-Net and GPV-Pose.

Every layer looks at a point's k nearest neighbours only through the *unit direction vectors*
from the point to them, matched against learned support directions (kernels). Directions do not
change when the cloud is shifted or uniformly scaled, which is why SSP-Pose can run the same
encoder on the observed cloud (metres, camera frame) and on the shape prior (NOCS units).

Written from the paper and GPV-Pose's ``network/fs_net_repo/gcn3d.py`` (10 neighbours, 7
supports, pooling by 4 with a 4-neighbour max); differences: neighbour search by
``torch.cdist`` + ``topk``, and pooling samples deterministically (strided) in eval mode so that
inference is repeatable.

Shapes: B batch, N points, K neighbours, S supports, C channels.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def get_neighbor_index(vertices: torch.Tensor, neighbor_num: int,
                       query: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of each point's ``neighbor_num`` nearest neighbours, itself excluded.

    Args: vertices (B, N, 3); query (B, M, 3), points taken from ``vertices`` whose neighbours
    are wanted (default: all of them). Returns: (B, M, K) int64 into the N vertices.
    """
    if neighbor_num >= vertices.shape[1]:
        raise ValueError(f"neighbor_num={neighbor_num} needs more than {vertices.shape[1]} points")
    dist = torch.cdist(vertices if query is None else query, vertices)  # (B, M, N)
    # The point itself is at distance 0 and comes first; duplicates may swap with it, harmlessly.
    return dist.topk(neighbor_num + 1, dim=-1, largest=False).indices[:, :, 1:]


def get_nearest_index(target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """Index of the nearest ``source`` point of every ``target`` point.

    Args: target (B, N1, 3), source (B, N2, 3). Returns: (B, N1, 1) int64.
    """
    return torch.cdist(target, source).argmin(dim=-1, keepdim=True)


def indexing_neighbor(tensor: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Gather per-point rows: tensor (B, N, C), index (B, M, K) -> (B, M, K, C)."""
    b = tensor.shape[0]
    batch = torch.arange(b, device=tensor.device).view(b, 1, 1)
    return tensor[batch, index]


def get_neighbor_direction_norm(vertices: torch.Tensor, neighbor_index: torch.Tensor) -> torch.Tensor:
    """Unit vectors from each point to its neighbours: (B, N, 3), (B, N, K) -> (B, N, K, 3)."""
    neighbors = indexing_neighbor(vertices, neighbor_index)
    return F.normalize(neighbors - vertices.unsqueeze(2), dim=-1, eps=1e-12)


#: Rows (points) per block of the neighbour max on CPU: a block's (K, rows, S*C) intermediates stay
#: in cache (512 rows x 10 x 224 floats = 4.6 MB), 2.7x faster than whole-batch passes. On a GPU
#: the whole batch is one block (one kernel per op).
_BLOCK_ROWS = 512


def _first_argmax0(act: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Index of the first maximum along dim 0 of ``act`` (K, R, SC), given ``values`` = its max.

    ``torch.max(dim=...)`` with indices runs 12-18x slower than ``amax`` on this CPU; an equality
    mask weighted K, K-1, ..., 1 (uint8) and a second ``amax`` find the same first index in a
    third of its time. A NaN maximum (diverged weights) matches nothing: index K - 1 then, in range.
    Returns (R, SC) int64.
    """
    k = act.shape[0]
    if k > 255:
        raise ValueError(f"neighbour arg-max over {k} neighbours: at most 255 supported")
    weights = torch.arange(k, 0, -1, dtype=torch.uint8, device=act.device).view(k, 1, 1)
    return (k - (act == values).to(torch.uint8).mul_(weights).amax(0).long()).clamp_(max=k - 1)


def _blocked_neighbour_max(dirs, support_dirs, support, neighbor_index, keep: bool):
    """``max_k relu(dirs @ support_dirs) * support[neighbour_k]`` over blocks of points.

    Args: dirs (B, N, K, 3), support_dirs (3, SC), support (B, N_src, SC) or None (all ones),
    neighbor_index (B, N, K) into the N_src points; ``keep``: also return what the backward
    needs. Returns values (B, N, SC) and, with ``keep``, the arg-max neighbour (B*N, SC; the
    first one on ties, as ``torch.max``), the ReLU factor there (B*N, SC) and, with a support,
    the flat source row (B*N, SC, into B*N_src) and the support value there (B*N, SC). Blocks
    are laid out neighbour-major, (K, rows, SC), so that the reductions over the neighbours run
    over the outermost dimension (vectorised along the rows). No gradient flows through here.
    """
    b, n, k, _ = dirs.shape
    sc = support_dirs.shape[1]
    rows = b * n
    d = dirs.reshape(rows, k, 3).transpose(0, 1)  # (K, rows, 3), a view
    values = theta_sel = None  # allocated at the first block, in its dtype (bf16 under autocast)
    arg = torch.empty(rows, sc, dtype=torch.long, device=dirs.device) if keep else None
    if support is not None:
        n_src = support.shape[1]
        flat_idx = (neighbor_index + torch.arange(b, device=dirs.device).view(b, 1, 1) * n_src).reshape(rows, k)
        flat_idx_t = flat_idx.t()  # (K, rows)
        sup = support.reshape(b * n_src, sc)
    block = _BLOCK_ROWS if dirs.device.type == "cpu" else rows
    for i in range(0, rows, block):
        j = min(rows, i + block)
        theta = torch.relu_(d[:, i:j] @ support_dirs)  # (K, r, SC)
        act = theta if support is None else theta * sup[flat_idx_t[:, i:j]]
        if values is None:
            values = act.new_empty(rows, sc)
            theta_sel = theta.new_empty(rows, sc) if keep else None
        torch.amax(act, dim=0, out=values[i:j])
        if keep:
            arg[i:j] = _first_argmax0(act, values[i:j])
            theta_sel[i:j] = theta.gather(0, arg[i:j].unsqueeze(0)).squeeze(0)
    values = values.view(b, n, sc)
    if not keep:
        return values, None, None, None, None
    if support is None:
        return values, arg, theta_sel, None, None
    src = flat_idx.gather(1, arg)  # (B*N, SC) flat source rows
    return values, arg, theta_sel, src, sup.gather(0, src)


class _NeighbourMax(torch.autograd.Function):
    """``max_k relu(dirs @ support_dirs) * support[neighbour_k]`` with a sparse backward.

    (B, N, K, 3), (3, SC), (B, N_src, SC) or None, (B, N, K) -> (B, N, SC). Autograd's backward of
    the plain expression fills, multiplies and thresholds full (B, N, K, S*C) tensors, though only
    the arg-max neighbour of each output receives a gradient; this backward works at the arg-max
    only (gathered (B, N, S*C) values), the same gradients; the forward runs over blocks of points
    (:func:`_blocked_neighbour_max`). ``dirs`` (unit neighbour directions of fixed points) takes
    no gradient; ``support`` None means all ones (the surface layer).
    """

    @staticmethod
    def forward(ctx, dirs, support_dirs, support, neighbor_index):
        values, arg, theta_sel, src, sup_sel = _blocked_neighbour_max(
            dirs, support_dirs, support, neighbor_index, keep=True)
        ctx.has_support = support is not None
        if support is not None:
            ctx.src_shape = support.shape
            ctx.save_for_backward(dirs, arg, theta_sel, sup_sel, src)
        else:
            ctx.save_for_backward(dirs, arg, theta_sel)
        return values

    @staticmethod
    def backward(ctx, grad):
        saved = ctx.saved_tensors
        dirs, arg, theta_sel = saved[:3]
        b, n, k, _ = dirs.shape
        grad = grad.reshape(b * n, -1)
        if ctx.has_support:
            sup_sel, src = saved[3:]
            g_theta = grad * sup_sel * (theta_sel > 0)
            bs, n_src, sc = ctx.src_shape
            g_support = torch.zeros(bs * n_src, sc, dtype=grad.dtype, device=grad.device) \
                .scatter_add_(0, src, grad * theta_sel).view(bs, n_src, sc)
        else:
            g_theta = grad * (theta_sel > 0)
            g_support = None
        dirs_sel = dirs.reshape(b * n, k, 3).transpose(1, 2).gather(2, arg.unsqueeze(1).expand(-1, 3, -1))
        # sum over rows of dirs_sel[r, d, s] * g_theta[r, s]: an elementwise product and a
        # reduction (einsum makes it a bmm batched over the S*C columns, with a copy per column:
        # 10x slower on CPU)
        g_dirs = (dirs_sel * g_theta.unsqueeze(1)).sum(dim=0)
        return None, g_dirs, g_support, None


def neighbour_max(dirs, support_dirs, support, neighbor_index):
    """(B, N, K, 3), (3, SC), (B, N_src, SC) or None, (B, N, K) -> (B, N, SC); see
    :class:`_NeighbourMax`. Plain autograd when ``dirs`` needs a gradient; without any gradient
    (inference) the blocked forward alone."""
    if dirs.requires_grad:
        theta = F.relu(dirs @ support_dirs)
        act = theta if support is None else theta * indexing_neighbor(support, neighbor_index)
        return act.max(dim=2).values
    needs_grad = torch.is_grad_enabled() and (support_dirs.requires_grad or
                                              (support is not None and support.requires_grad))
    if not needs_grad:
        return _blocked_neighbour_max(dirs, support_dirs, support, neighbor_index, keep=False)[0]
    return _NeighbourMax.apply(dirs, support_dirs, support, neighbor_index)


class ConvSurface(nn.Module):
    """First 3D-GCN layer: geometry only, no input features.

    For each of ``kernel_num`` kernels with ``support_num`` learned unit directions, the response
    is sum over supports of max over neighbours of ReLU(cos(neighbour direction, support)).
    forward(neighbor_index (B, N, K), vertices (B, N, 3)) -> (B, N, kernel_num).
    """

    def __init__(self, kernel_num: int, support_num: int):
        super().__init__()
        self.kernel_num = kernel_num
        self.support_num = support_num
        self.directions = nn.Parameter(torch.empty(3, support_num * kernel_num))
        stdv = 1.0 / math.sqrt(support_num * kernel_num)
        nn.init.uniform_(self.directions, -stdv, stdv)

    def forward(self, neighbor_index: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
        b, n, k = neighbor_index.shape
        dirs = get_neighbor_direction_norm(vertices, neighbor_index)  # (B, N, K, 3)
        support = F.normalize(self.directions, dim=0)  # (3, S*C)
        theta = neighbour_max(dirs, support, None, neighbor_index)  # (B, N, S*C)
        return theta.view(b, n, self.support_num, self.kernel_num).sum(dim=2)


class ConvLayer(nn.Module):
    """3D-GCN graph convolution with learned support directions.

    out = W_c f(p) + sum_s max_k ReLU(cos(dir_k, d_s)) * (W_s f(q_k)), q_k the k-th neighbour.
    forward(neighbor_index (B, N, K), vertices (B, N, 3), features (B, N, C_in)) -> (B, N, C_out).
    """

    def __init__(self, in_channel: int, out_channel: int, support_num: int):
        super().__init__()
        self.in_channel = in_channel
        self.out_channel = out_channel
        self.support_num = support_num
        self.weights = nn.Parameter(torch.empty(in_channel, (support_num + 1) * out_channel))
        self.bias = nn.Parameter(torch.empty((support_num + 1) * out_channel))
        self.directions = nn.Parameter(torch.empty(3, support_num * out_channel))
        stdv = 1.0 / math.sqrt(out_channel * (support_num + 1))
        for p in (self.weights, self.bias, self.directions):
            nn.init.uniform_(p, -stdv, stdv)

    def forward(self, neighbor_index: torch.Tensor, vertices: torch.Tensor,
                features: torch.Tensor) -> torch.Tensor:
        b, n, k = neighbor_index.shape
        dirs = get_neighbor_direction_norm(vertices, neighbor_index)
        out = features @ self.weights + self.bias  # (B, N, (S+1)*C_out)
        center, support = out[..., :self.out_channel], out[..., self.out_channel:].contiguous()
        act = neighbour_max(dirs, F.normalize(self.directions, dim=0), support, neighbor_index)
        return center + act.view(b, n, self.support_num, self.out_channel).sum(dim=2)


class PoolLayer(nn.Module):
    """Graph max-pooling: max over each point's ``neighbor_num`` neighbours, then keep
    1 / ``pooling_rate`` of the points (random in training as 3D-GCN, strided in eval).

    forward(vertices (B, N, 3), features (B, N, C)) -> ((B, N', 3), (B, N', C)), N' = N // rate.
    """

    def __init__(self, pooling_rate: int = 4, neighbor_num: int = 4):
        super().__init__()
        self.pooling_rate = pooling_rate
        self.neighbor_num = neighbor_num

    def forward(self, vertices: torch.Tensor, features: torch.Tensor):
        n = vertices.shape[1]
        keep = n // self.pooling_rate
        if self.training:
            sample = torch.randperm(n, device=vertices.device)[:keep]
        else:
            sample = torch.arange(0, keep * self.pooling_rate, self.pooling_rate, device=vertices.device)
        kept = vertices[:, sample]
        # Neighbours of the kept points only (the others' maxima would be thrown away).
        idx = get_neighbor_index(vertices, self.neighbor_num, query=kept)
        return kept, indexing_neighbor(features, idx).max(dim=2).values


class StreamBatchNorm1d(nn.BatchNorm1d):
    """``BatchNorm1d`` with a second set of running statistics, for the category priors.

    The encoder is shared by the observed points and the priors (the paper's Fig. 2), and in
    training each call normalises with its own batch's statistics. One set of running statistics
    would average the two streams - mean-centred, noisy partial views and complete canonical
    shapes - so at inference the observed points would be normalised with a blend that no
    training batch had (predicted sizes come out too large). The affine parameters stay shared; ``forward(x, prior=True)`` reads and updates
    ``prior_running_mean / _var / _num_batches_tracked``, the default the usual buffers, so
    train-mode outputs are unchanged. A checkpoint without the prior buffers loads with them
    copied from the shared ones: the function it was trained with.
    """

    _PRIOR = ("prior_running_mean", "prior_running_var", "prior_num_batches_tracked")

    def __init__(self, num_features: int, **kwargs):
        super().__init__(num_features, **kwargs)
        self.register_buffer("prior_running_mean", torch.zeros(num_features))
        self.register_buffer("prior_running_var", torch.ones(num_features))
        self.register_buffer("prior_num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def reset_running_stats(self) -> None:
        super().reset_running_stats()
        if hasattr(self, "prior_running_mean"):  # not yet during BatchNorm1d.__init__
            self.prior_running_mean.zero_()
            self.prior_running_var.fill_(1.0)
            self.prior_num_batches_tracked.zero_()

    def forward(self, x: torch.Tensor, prior: bool = False) -> torch.Tensor:
        if not prior:
            return super().forward(x)
        self._check_input_dim(x)
        momentum = 0.0 if self.momentum is None else self.momentum
        if self.training:
            self.prior_num_batches_tracked.add_(1)
            if self.momentum is None:  # cumulative average, as BatchNorm1d
                momentum = 1.0 / float(self.prior_num_batches_tracked)
        return F.batch_norm(x, self.prior_running_mean, self.prior_running_var, self.weight, self.bias,
                            self.training, momentum, self.eps)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name, shared in zip(self._PRIOR, ("running_mean", "running_var", "num_batches_tracked")):
            if prefix + name not in state_dict and prefix + shared in state_dict:
                state_dict[prefix + name] = state_dict[prefix + shared].clone()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class GCN3DEncoder(nn.Module):
    """Shared point-cloud encoder of SSP-Pose (FS-Net / GPV-Pose's 3D-GCN backbone).

    Five layers (surface conv, conv1, pool, conv2, conv3, pool, conv4) with batch norm after
    conv1-3 (:class:`StreamBatchNorm1d`: the priors keep their own running statistics). Pooled
    layers' features are brought back to every input point by nearest pooled point; the
    per-point feature is the concatenation of all five layers' features and the
    category one-hot; the global feature is the max over points of conv4.

    forward(vertices (B, N, 3), category (B,) int in 0..n_categories-1, prior=False) ->
        (per_point (B, N, sum(widths) + n_categories), global (B, widths[4])); ``prior``: the
        clouds are category priors (their batch-norm statistics are kept apart).
    """

    def __init__(self, widths=(128, 128, 256, 256, 512), neighbor_num: int = 10,
                 support_num: int = 7, pool_rate: int = 4, n_categories: int = 6):
        super().__init__()
        w0, w1, w2, w3, w4 = widths
        self.neighbor_num = neighbor_num
        self.n_categories = n_categories
        self.conv_0 = ConvSurface(w0, support_num)
        self.conv_1 = ConvLayer(w0, w1, support_num)
        self.pool_1 = PoolLayer(pool_rate, 4)
        self.conv_2 = ConvLayer(w1, w2, support_num)
        self.conv_3 = ConvLayer(w2, w3, support_num)
        self.pool_2 = PoolLayer(pool_rate, 4)
        self.conv_4 = ConvLayer(w3, w4, support_num)
        self.bn1, self.bn2, self.bn3 = StreamBatchNorm1d(w1), StreamBatchNorm1d(w2), StreamBatchNorm1d(w3)
        self.point_dim = sum(widths) + n_categories
        self.global_dim = w4

    def forward(self, vertices: torch.Tensor, category: torch.Tensor, prior: bool = False):
        def bn(norm: StreamBatchNorm1d, x: torch.Tensor) -> torch.Tensor:
            return norm(x.transpose(1, 2), prior=prior).transpose(1, 2)

        b, n, _ = vertices.shape
        one_hot = F.one_hot(category.long(), self.n_categories).to(vertices.dtype)
        idx = get_neighbor_index(vertices, self.neighbor_num)
        fm_0 = F.relu(self.conv_0(idx, vertices))
        fm_1 = F.relu(bn(self.bn1, self.conv_1(idx, vertices, fm_0)))
        v1, fp1 = self.pool_1(vertices, fm_1)
        # FS-Net: fewer neighbours on the pooled graphs when they are small.
        idx = get_neighbor_index(v1, max(1, min(self.neighbor_num, v1.shape[1] // 8)))
        fm_2 = F.relu(bn(self.bn2, self.conv_2(idx, v1, fp1)))
        fm_3 = F.relu(bn(self.bn3, self.conv_3(idx, v1, fm_2)))
        v2, fp2 = self.pool_2(v1, fm_3)
        idx = get_neighbor_index(v2, max(1, min(self.neighbor_num, v2.shape[1] // 8)))
        fm_4 = self.conv_4(idx, v2, fp2)
        f_global = fm_4.max(dim=1).values

        near_1 = get_nearest_index(vertices, v1)
        near_2 = get_nearest_index(vertices, v2)
        fm_2 = indexing_neighbor(fm_2, near_1).squeeze(2)
        fm_3 = indexing_neighbor(fm_3, near_1).squeeze(2)
        fm_4 = indexing_neighbor(fm_4, near_2).squeeze(2)
        feat = torch.cat([fm_0, fm_1, fm_2, fm_3, fm_4, one_hot[:, None, :].expand(b, n, -1)], dim=2)
        return feat, f_global
