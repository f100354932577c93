"""SSP-Pose network: rotation recovery, 3D-GCN invariances, every ablation config end to end,
gradient flow, the inference path, the Umeyama path and input validation (small, CPU)."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from simdata import categories
from ssp_pose.config import Config, LossConfig, ModelConfig
from ssp_pose.gcn3d import GCN3DEncoder, get_neighbor_index
from ssp_pose.geometry import rotation_from_axes
from ssp_pose.losses import ssp_pose_loss
from ssp_pose.model import SSPPose

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ROWS = ("A1", "A2", "A3", "B1", "B2", "C", "D")
N, M = 128, 128
TINY = dict(n_points=N, n_prior_points=M, gcn_widths=(8, 8, 16, 16, 32), pose_widths=(32, 16, 16),
            recon_widths=(16, 16), deform_widths=(16, 16), match_widths=(16, 16), dropout=0.0)


def tiny(cfg: Config) -> Config:
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **TINY))


def random_rotations(b, gen):
    q = torch.randn(b, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.T
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).view(b, 3, 3)


def make_batch(b=6, n=N, m=M, seed=0, outlier_rate=0.1):
    """Collated samples as :class:`ssp_pose.data.dataset.Sample`: random box-ish instances, posed and observed with noise
    and outliers; NOCS from the instance model; inlier labels by the 0.1 m rule."""
    g = torch.Generator().manual_seed(seed)
    cat = torch.arange(b) % 6
    ext = torch.tensor(categories.MEAN_SIZES_M, dtype=torch.float32)[cat]
    ext = ext / ext.norm(dim=1, keepdim=True)
    model = (torch.rand(b, m, 3, generator=g) - 0.5) * ext[:, None]
    prior = model * (1 + 0.1 * torch.randn(b, 1, 3, generator=g))
    nocs = model[torch.arange(b)[:, None], torch.randint(0, m, (b, n), generator=g)]
    R = random_rotations(b, g).float()
    t = torch.randn(b, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 0.8])
    scale = 0.15 + 0.15 * torch.rand(b, generator=g)
    clean = scale[:, None, None] * nocs @ R.transpose(1, 2) + t[:, None]
    out = torch.rand(b, n, generator=g) < outlier_rate
    pts = clean + 0.002 * torch.randn(b, n, 3, generator=g)
    pts = torch.where(out[..., None], pts + 0.3 * torch.randn(b, n, 3, generator=g), pts)
    inlier = ((pts - clean).norm(dim=-1) <= 0.1).float()
    nocs_size = 2 * model.abs().amax(1)
    sym = torch.tensor([categories.SYMMETRY_TYPES.index(categories.symmetry_type(int(c) + 1, bool(i % 2)))
                        for i, c in enumerate(cat)])
    return {"points": pts, "nocs": nocs, "nocs_valid": torch.ones(b, n, dtype=torch.bool), "inlier": inlier,
            "R": R, "t": t, "scale": scale, "size": scale[:, None] * nocs_size, "nocs_size": nocs_size,
            "category": cat, "class_id": cat + 1, "sym_type": sym, "prior": prior, "model": model,
            "clean_points": clean}


# ----------------------------------------------------------------------------------------
def test_rotation_from_axes_orthonormal_and_exact_on_true_axes():
    g = torch.Generator().manual_seed(0)
    R = random_rotations(64, g)
    rec = rotation_from_axes(R[:, :, 0], R[:, :, 1], torch.rand(64, generator=g, dtype=torch.float64),
                             torch.rand(64, generator=g, dtype=torch.float64))
    torch.testing.assert_close(rec, R, atol=1e-9, rtol=0)
    # arbitrary (non-unit, non-perpendicular, even parallel) inputs
    rx, ry = torch.randn(64, 3, generator=g, dtype=torch.float64), torch.randn(64, 3, generator=g, dtype=torch.float64)
    rx[:4] = ry[:4] * 2.0
    sym = torch.arange(64) % 3 == 0
    out = rotation_from_axes(rx, ry, torch.rand(64, dtype=torch.float64), torch.rand(64, dtype=torch.float64), sym)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(out.transpose(1, 2) @ out, eye, atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.linalg.det(out), torch.ones(64, dtype=torch.float64), atol=1e-9, rtol=0)


def test_rotation_from_axes_confidence_weighting():
    g = torch.Generator().manual_seed(1)
    R = random_rotations(16, g)
    # tilt x towards y by 20 degrees in their plane
    a = math.radians(20)
    rx = math.cos(a) * R[:, :, 0] + math.sin(a) * R[:, :, 1]
    ry = R[:, :, 1]
    one = torch.ones(16, dtype=torch.float64)
    # equal confidence: both axes move by half the excess, 10 degrees each
    out = rotation_from_axes(rx, ry, one, one)
    ang_y = torch.rad2deg(torch.acos((out[:, :, 1] * ry).sum(-1).clamp(-1, 1)))
    ang_x = torch.rad2deg(torch.acos((out[:, :, 0] * rx).sum(-1).clamp(-1, 1)))
    torch.testing.assert_close(ang_y, 10 * one, atol=1e-5, rtol=0)
    torch.testing.assert_close(ang_x, 10 * one, atol=1e-5, rtol=0)
    # a confident y stays put (only x moves), and vice versa
    out = rotation_from_axes(rx, ry, 1e-6 * one, one)
    torch.testing.assert_close(out[:, :, 1], ry, atol=1e-5, rtol=0)
    out = rotation_from_axes(rx, ry, one, 1e-6 * one)
    torch.testing.assert_close(out[:, :, 0], rx, atol=1e-5, rtol=0)


def test_rotation_for_symmetric_samples_depends_on_r_y_only():
    g = torch.Generator().manual_seed(2)
    ry = torch.randn(8, 3, generator=g, dtype=torch.float64)
    sym = torch.ones(8, dtype=torch.bool)
    a = rotation_from_axes(torch.randn(8, 3, generator=g, dtype=torch.float64), ry, sym=sym)
    b = rotation_from_axes(torch.randn(8, 3, generator=g, dtype=torch.float64), ry, torch.rand(8, dtype=torch.float64),
                           torch.rand(8, dtype=torch.float64), sym=sym)
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    torch.testing.assert_close(a[:, :, 1], ry / ry.norm(dim=1, keepdim=True), atol=1e-12, rtol=0)
    c = rotation_from_axes(torch.randn(8, 3, generator=g, dtype=torch.float64), ry, sym=~sym)
    assert (c - a).abs().max() > 1e-3  # without symmetry r_x matters


def test_neighbor_index_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(2, 50, 3, generator=g, dtype=torch.float64)
    idx = get_neighbor_index(pts, 10)
    for b in range(2):
        d = ((pts[b][:, None] - pts[b][None]) ** 2).sum(-1).numpy()
        for i in range(50):
            ref = set(np.argsort(d[i])[1:11].tolist())
            assert set(idx[b, i].tolist()) == ref


@pytest.mark.parametrize("block_rows", [512, 7])
def test_neighbour_max_backward_matches_autograd(block_rows, monkeypatch):
    """The 3D-GCN's neighbour max with its blocked forward and arg-max-only backward: the same
    values and gradients as autograd through the plain expression (with and without a support
    feature; one block and several blocks, the last one short), and the same values without
    gradients (inference)."""
    import torch.nn.functional as F
    from ssp_pose import gcn3d
    from ssp_pose.gcn3d import get_neighbor_direction_norm, indexing_neighbor, neighbour_max

    monkeypatch.setattr(gcn3d, "_BLOCK_ROWS", block_rows)

    g = torch.Generator().manual_seed(3)
    v = torch.randn(2, 40, 3, generator=g, dtype=torch.float64)
    idx = get_neighbor_index(v, 6)
    dirs = get_neighbor_direction_norm(v, idx)
    D = torch.randn(3, 12, generator=g, dtype=torch.float64, requires_grad=True)
    sup = torch.randn(2, 40, 12, generator=g, dtype=torch.float64, requires_grad=True)
    for support in (sup, None):
        out = neighbour_max(dirs, D, support, idx)
        theta = F.relu(dirs @ D)
        ref = (theta if support is None else theta * indexing_neighbor(support, idx)).max(dim=2).values
        # Equal up to float64 rounding: the blocked products may round an ulp apart (FMA or not,
        # by the BLAS kernel the block shape selects; seen on AMD EPYC).
        torch.testing.assert_close(out, ref, rtol=1e-14, atol=1e-14)
        with torch.no_grad():
            torch.testing.assert_close(neighbour_max(dirs, D, support, idx), ref, rtol=1e-14, atol=1e-14)
        wrt = [D] + ([sup] if support is not None else [])
        w = torch.randn(out.shape, generator=g, dtype=torch.float64)
        for a, r in zip(torch.autograd.grad(out, wrt, w), torch.autograd.grad(ref, wrt, w)):
            torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda d, s: neighbour_max(dirs, d, s, idx), (D, sup))


def test_first_argmax_matches_torch_max_on_ties():
    """The neighbour max's arg-max (equality mask, no torch.max with indices) picks the first of
    tied neighbours, as torch.max does, so gradients go to the same source rows."""
    from ssp_pose.gcn3d import _first_argmax0

    g = torch.Generator().manual_seed(5)
    act = torch.randint(0, 3, (10, 64, 24), generator=g).float()  # many ties
    values, ref = act.max(dim=0)
    assert torch.equal(_first_argmax0(act, values), ref)
    act[3, 0, 0] = float("nan")  # diverged weights: an index in range, not past the end
    idx = _first_argmax0(act, act.amax(dim=0))
    assert 0 <= int(idx[0, 0]) < 10


def test_encoder_is_shift_and_scale_insensitive():
    torch.manual_seed(0)
    enc = GCN3DEncoder((8, 8, 16, 16, 32)).double().eval()
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(2, 128, 3, generator=g, dtype=torch.float64)
    cat = torch.tensor([0, 4])
    f1, g1 = enc(pts, cat)
    f2, g2 = enc(3.7 * pts + torch.tensor([0.5, -2.0, 1.0], dtype=torch.float64), cat)
    torch.testing.assert_close(f1, f2, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(g1, g2, atol=1e-8, rtol=1e-8)
    assert f1.shape == (2, 128, enc.point_dim) and g1.shape == (2, 32)
    # the category one-hot is the last 6 channels
    torch.testing.assert_close(f1[0, :, -6:], torch.eye(6, dtype=torch.float64)[0].expand(128, 6))


# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("row", ROWS)
def test_each_ablation_config_builds_runs_forward_and_loss(row):
    cfg = tiny(Config.from_yaml(CONFIGS / f"{row}.yaml"))
    assert cfg.name == row
    torch.manual_seed(0)
    net = SSPPose(cfg)
    assert (net.pose_head is not None) == cfg.model.direct
    assert (net.deform_head is not None) == (net.match_head is not None) == cfg.model.prior
    assert (net.recon_head is not None) == cfg.model.sym_recon
    batch = make_batch()
    out = net(batch)
    terms = ssp_pose_loss(out, batch, cfg)
    assert torch.isfinite(terms["total"]) and terms["total"] > 0
    assert (terms["L_con"] > 0) == (cfg.model.direct and cfg.model.prior)
    assert (terms["L_mask"] > 0) == cfg.loss.removal
    assert ("sp_sym_shape" in terms) == cfg.loss.sym_loss
    terms["total"].backward()
    net.eval()
    with torch.no_grad():
        pose = net.predict(batch["points"], batch["category"], batch["prior"])
    assert pose["R"].shape == (6, 3, 3) and pose["t"].shape == (6, 3) and pose["size"].shape == (6, 3)
    torch.testing.assert_close(pose["R"].transpose(1, 2) @ pose["R"], torch.eye(3).expand(6, 3, 3),
                               atol=1e-5, rtol=0)


def test_gradients_reach_every_head_in_config_D():
    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    torch.manual_seed(0)
    net = SSPPose(cfg)
    batch = make_batch()
    ssp_pose_loss(net(batch), batch, cfg)["total"].backward()
    for name in ("encoder", "pose_head", "recon_head", "deform_head", "match_head"):
        module = getattr(net, name)
        for pname, p in module.named_parameters():
            assert p.grad is not None, f"{name}.{pname} got no gradient"
            assert torch.isfinite(p.grad).all(), f"{name}.{pname} has a non-finite gradient"
            assert p.grad.abs().sum() > 0, f"{name}.{pname} has an all-zero gradient"


def test_geometric_losses_do_not_train_the_confidences():
    """R_full's confidence weights are detached: L_con (and L_recon on the predicted pose) move
    the axes, the confidences learn from their own target alone."""
    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    torch.manual_seed(0)
    net = SSPPose(cfg)
    batch = make_batch()
    out = net(batch)
    cfg_pred = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, recon_use_pred_pose=True))
    terms = ssp_pose_loss(out, batch, cfg_pred)
    for key in ("L_con", "L_recon"):
        g_conf = torch.autograd.grad(terms[key], [out["conf_x"], out["conf_y"]], retain_graph=True,
                                     allow_unused=True)
        assert all(g is None or g.abs().max() == 0 for g in g_conf), key
        g_axes = torch.autograd.grad(terms[key], [out["r_x"], out["r_y"]], retain_graph=True)
        assert all(g.abs().max() > 0 for g in g_axes), key


def _grads(net):
    return {k: p.grad.clone() for k, p in net.named_parameters() if p.grad is not None}


def test_prior_encoded_once_per_category_is_the_same_function():
    """The prior branch encodes each category's prior once; with every category equally often in
    the batch (so batch norm's statistics agree) outputs and gradients equal a per-sample run."""
    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    batch = make_batch(b=12)
    batch["prior"] = batch["prior"][batch["category"] % 6]  # one prior per category, as the dataset
    for mode in ("train", "eval"):
        torch.manual_seed(0)
        net = SSPPose(cfg)
        net.train(mode == "train")
        results = []
        for dedup in (True, False):
            net.zero_grad()
            torch.manual_seed(1)
            if not dedup:
                net._encode_prior = lambda prior, category: net.encoder(prior, category, prior=True)
            out = net(batch)
            ssp_pose_loss(out, batch, cfg)["total"].backward()
            results.append(({k: v.detach() for k, v in out.items()}, _grads(net)))
        (o1, g1), (o2, g2) = results
        for k in o1:
            torch.testing.assert_close(o1[k], o2[k], atol=2e-5, rtol=1e-4, msg=f"{mode} output {k}")
        for k in g1:
            torch.testing.assert_close(g1[k], g2[k], atol=2e-5, rtol=1e-3, msg=f"{mode} gradient {k}")


def test_encoder_keeps_the_priors_batch_norm_statistics_apart():
    """The shared encoder normalises observed points and priors with their own batch statistics
    in training; its running statistics must be the observed points' alone, or inference (which
    encodes no prior) normalises with a blend no training batch had. So: the observed stream's
    running statistics and the eval-mode pose do not depend on the priors trained beside them;
    the prior stream's do; train-mode outputs are those of one shared BatchNorm1d; and a
    checkpoint written before (no prior buffers) loads with the function it had."""
    from ssp_pose.gcn3d import StreamBatchNorm1d

    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    batch = make_batch(b=12)
    nets, outs = [], []
    g = torch.Generator().manual_seed(4)
    for noise in (0.0, 0.05):  # other prior shapes (a scale would not do: the 3D-GCN ignores it)
        torch.manual_seed(0)
        net = SSPPose(cfg).train()
        b = dict(batch, prior=batch["prior"] + noise * torch.randn(batch["prior"].shape, generator=g))
        with torch.no_grad():
            for _ in range(3):
                outs.append(net(b))
        nets.append(net.eval())
    norms = [[m for m in n.encoder.modules() if isinstance(m, StreamBatchNorm1d)] for n in nets]
    assert len(norms[0]) == 3
    for a, b in zip(*norms):
        assert torch.equal(a.running_mean, b.running_mean) and torch.equal(a.running_var, b.running_var)
        assert not torch.allclose(a.prior_running_mean, b.prior_running_mean)
        assert int(a.num_batches_tracked) == int(a.prior_num_batches_tracked) == 3
    with torch.no_grad():
        poses = [n.forward_pose(batch["points"], batch["category"]) for n in nets]
    for k in ("R", "t", "size"):
        assert torch.equal(poses[0][k], poses[1][k]), k
    # in training, one BatchNorm1d per call: the stream only picks the buffers
    bn, ref = StreamBatchNorm1d(5), torch.nn.BatchNorm1d(5)
    x = torch.randn(4, 5, 9)
    torch.testing.assert_close(bn(x, prior=True), ref(x))
    torch.testing.assert_close(bn.prior_running_mean, ref.running_mean)
    assert torch.equal(bn.running_mean, torch.zeros(5))
    # a state dict without the prior buffers: they start as the shared ones
    old = {k: v for k, v in nets[0].state_dict().items() if "prior_" not in k}
    fresh = SSPPose(cfg).eval()
    fresh.load_state_dict(old)
    torch.testing.assert_close(fresh.encoder.bn2.prior_running_var, nets[0].encoder.bn2.running_var)


def test_linear_heads_equal_the_conv1d_heads_and_load_their_weights():
    """The heads' nn.Linear + PointBatchNorm are Conv1d(k=1) + BatchNorm1d on the transpose, and
    a checkpoint with Conv1d-shaped (out, in, 1) weights loads into them unchanged."""
    from ssp_pose.heads import PointBatchNorm

    torch.manual_seed(0)
    lin, bn = torch.nn.Linear(7, 5), PointBatchNorm(5)
    conv, bn_ref = torch.nn.Conv1d(7, 5, 1), torch.nn.BatchNorm1d(5)
    conv.weight.data = lin.weight.data[..., None].clone()
    conv.bias.data = lin.bias.data.clone()
    x = torch.randn(3, 11, 7, requires_grad=True)
    y = bn(lin(x))
    y_ref = bn_ref(conv(x.transpose(1, 2))).transpose(1, 2)
    torch.testing.assert_close(y, y_ref, atol=1e-6, rtol=1e-5)
    g = torch.autograd.grad(y.square().sum(), x)[0]
    g_ref = torch.autograd.grad(y_ref.square().sum(), x)[0]
    torch.testing.assert_close(g, g_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(bn.running_var, bn_ref.running_var)

    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    torch.manual_seed(0)
    net = SSPPose(cfg).eval()
    old_style = {k: (v[..., None] if v.ndim == 2 and "head" in k and k.endswith("weight") else v)
                 for k, v in net.state_dict().items()}
    assert any(v.ndim == 3 and v.shape[-1] == 1 for v in old_style.values())
    fresh = SSPPose(cfg).eval()
    fresh.load_state_dict(old_style)
    batch = make_batch()
    with torch.no_grad():
        torch.testing.assert_close(fresh.forward_pose(batch["points"], batch["category"])["R"],
                                   net.forward_pose(batch["points"], batch["category"])["R"])


def test_heads_on_split_features_equal_the_heads_on_the_broadcast_concatenation():
    """Each head's first layer applies the global features' weight columns once per sample; the
    reference repeats them at every point and concatenates (GPV-Pose / SPD). Outputs and the
    gradients of the inputs and of every weight agree, in training mode (batch norm on the batch)."""
    from ssp_pose.heads import DeformationHead, MatchingHead, PoseHead, ReconstructionHead

    torch.manual_seed(0)
    b, n, c, g = 4, 9, 7, 5
    feat, centred = torch.randn(b, n, c, requires_grad=True), torch.randn(b, n, 3, requires_grad=True)
    glob, glob2 = torch.randn(b, g, requires_grad=True), torch.randn(b, g, requires_grad=True)
    onehot = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 1]), 3).float()
    cat = torch.tensor([0, 3, 5, 3])

    def bc(x):
        return x[:, None].expand(-1, n, -1)

    pose = PoseHead(c + g, (16, 8, 8), dropout=0.0).train()
    for m in pose.modules():  # GPV's init is near zero: spread the weights so that the check bites
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, 0.0, 0.5)
    recon = ReconstructionHead(c + g, (16, 8)).train()
    deform, match = DeformationHead(c + 2 * g, (16, 8)).train(), MatchingHead(c + 2 * g, 6, (16, 8)).train()

    def pose_raw(pooled):  # the three branches' global layers, on given pooled features
        return torch.cat([pose.rot_y["global"](pooled[0]), pose.rot_x["global"](pooled[1]),
                          pose.ts["global"](pooled[2])], 1)

    def pose_out(out):
        return torch.cat([out["conf_y"][:, None], out["r_y"], out["conf_x"][:, None], out["r_x"],
                          out["t_residual"], out["size_residual"]], 1)

    def pose_ref():
        fg = torch.cat([feat, bc(glob)], 2)
        raw = pose_raw([pose.rot_y["local"](fg).max(1).values, pose.rot_x["local"](fg).max(1).values,
                        pose.ts["local"](torch.cat([fg, centred], 2)).max(1).values])
        return pose_out({**PoseHead.r_y_outputs(raw[:, :4]),
                         "conf_x": torch.sigmoid(raw[:, 4]),
                         "r_x": torch.nn.functional.normalize(raw[:, 5:8], dim=-1, eps=1e-6),
                         "t_residual": raw[:, 8:11], "size_residual": raw[:, 11:]})

    cases = {
        "pose": (lambda: pose_out(pose(feat, glob, centred)), pose_ref),
        "recon": (lambda: torch.cat([t.reshape(b, n, -1) for t in recon(feat, glob, centred, onehot)], 2),
                  lambda: recon.out(recon.body(torch.cat([feat, bc(glob), centred, bc(onehot)], 2)))),
        "deform": (lambda: deform(feat, glob, glob2, cat),
                   lambda: deform.out(deform.body(torch.cat([feat, bc(glob), bc(glob2)], 2)), cat)),
        "match": (lambda: match(feat, glob, glob2, cat),
                  lambda: match.out(match.body(torch.cat([feat, bc(glob), bc(glob2)], 2)), cat)),
    }
    heads = {"pose": pose, "recon": recon, "deform": deform, "match": match}
    for name, (fast, ref) in cases.items():
        got, want = fast(), ref()
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5, msg=name)
        w = torch.randn_like(got)
        inputs = [feat, glob, glob2, centred] + list(heads[name].parameters())
        g_fast = torch.autograd.grad((fast() * w).sum(), inputs, allow_unused=True)
        g_ref = torch.autograd.grad((ref() * w).sum(), inputs, allow_unused=True)
        for k, (a, r) in enumerate(zip(g_fast, g_ref)):
            assert (a is None) == (r is None), (name, k)
            if a is not None:
                torch.testing.assert_close(a, r, atol=1e-4, rtol=1e-4, msg=f"{name}: input {k}")


def test_forward_pose_runs_only_encoder_and_pose_head():
    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    torch.manual_seed(0)
    net = SSPPose(cfg).eval()
    calls = []
    for name in ("encoder", "pose_head", "recon_head", "deform_head", "match_head"):
        getattr(net, name).register_forward_hook(lambda m, i, o, name=name: calls.append(name))
    batch = make_batch()
    with torch.no_grad():
        fast = net.forward_pose(batch["points"], batch["category"])
    assert calls == ["encoder", "pose_head"]  # encoder once: the prior is not encoded
    calls.clear()
    with torch.no_grad():
        full = net(batch)
    assert sorted(set(calls)) == ["deform_head", "encoder", "match_head", "pose_head", "recon_head"]
    # same pose as the training forward for non-rotational samples (symmetric ones: r_y agrees)
    rot = batch["sym_type"] == 1
    for key in ("t", "size", "r_y"):
        torch.testing.assert_close(fast[key], full[key])
    torch.testing.assert_close(fast["R"][~rot & (batch["category"] != 5)], full["R"][~rot & (batch["category"] != 5)])


def test_solve_pose_from_nocs_recovers_the_pose_from_exact_nocs():
    cfg = tiny(Config.from_yaml(CONFIGS / "A2.yaml"))
    net = SSPPose(cfg)
    batch = make_batch(outlier_rate=0.0)
    pose = net.solve_pose_from_nocs(batch["nocs"], batch["clean_points"], batch["model"], np.random.default_rng(0))
    assert pose["success"].all()
    torch.testing.assert_close(pose["R"], batch["R"], atol=1e-4, rtol=0)
    torch.testing.assert_close(pose["t"], batch["t"], atol=1e-4, rtol=0)
    torch.testing.assert_close(pose["scale"], batch["scale"], atol=1e-4, rtol=0)
    # SPD's size: 2 max |model| per axis (NOCS) times the scale
    torch.testing.assert_close(pose["size"], batch["size"], atol=1e-4, rtol=0)


def test_bad_inputs_raise_clear_value_errors():
    cfg = tiny(Config.from_yaml(CONFIGS / "D.yaml"))
    net = SSPPose(cfg)
    batch = make_batch()
    pts = batch["points"].clone()
    pts[1, 5, 0] = float("nan")
    with pytest.raises(ValueError, match="points.*NaN"):
        net(dict(batch, points=pts))
    with pytest.raises(ValueError, match="points"):
        net(dict(batch, points=batch["points"][:, :, :2]))
    with pytest.raises(ValueError, match="category"):
        net(dict(batch, category=torch.tensor([0, 1, 2, 3, 4, 6])))
    with pytest.raises(ValueError, match="prior"):
        net({k: v for k, v in batch.items() if k != "prior"})
    with pytest.raises(ValueError, match="prior.*points"):
        net(dict(batch, prior=batch["prior"][:, :64]))
    with pytest.raises(ValueError, match="no pose head"):
        SSPPose(tiny(Config.from_yaml(CONFIGS / "A2.yaml"))).forward_pose(batch["points"], batch["category"])


@pytest.mark.parametrize("row", ["A1", "A2", "A3", "B1", "B2", "C"])
def test_cpu_ablation_rows_differ_from_d_cpu_only_in_the_switches(row):
    """configs/<row>_cpu.yaml: the paper row's switches on D_cpu's widths, points and schedule, so
    the CPU ablation compares components under one budget."""
    paper, cpu, d_cpu = (Config.from_yaml(CONFIGS / f"{n}.yaml").to_dict() for n in (row, f"{row}_cpu", "D_cpu"))
    switches = {("model", "direct"), ("model", "prior"), ("model", "sym_recon"), ("loss", "sym_loss"),
                ("loss", "removal")}
    for section in ("model", "loss", "train"):
        for key, value in cpu[section].items():
            if (section, key) in switches:
                assert value == paper[section][key], (section, key)
            else:
                assert value == d_cpu[section][key], (section, key)
    assert cpu["name"] == f"{row}_cpu"


def test_config_yaml_round_trip_and_validation(tmp_path):
    cfg = Config.from_yaml(CONFIGS / "C.yaml")
    assert (cfg.model.direct, cfg.model.prior, cfg.loss.sym_loss, cfg.model.sym_recon, cfg.loss.removal) == \
        (True, True, True, True, False)
    path = tmp_path / "c.yaml"
    cfg.to_yaml(path)
    assert Config.from_yaml(path) == cfg
    assert Config.from_dict(cfg.to_dict()) == cfg
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  drect: true\n")
    with pytest.raises(ValueError, match="drect"):
        Config.from_yaml(bad)
    with pytest.raises(ValueError, match="removal requires"):
        Config(model=ModelConfig(sym_recon=False), loss=LossConfig(removal=True))
    with pytest.raises(ValueError, match="at least one"):
        ModelConfig(direct=False, prior=False)
    tr = Config().train
    assert (tr.batch_size, tr.lr, tr.optimizer, tr.epochs, tr.steps_per_epoch) == (32, 1e-4, "ranger", 150, 1000)
    total = tr.total_steps
    # linear warm-up from 0.001 over the first 1000 steps, then flat
    assert tr.lr_factor(0) == pytest.approx(0.001) and tr.lr_factor(500) == pytest.approx(0.5005)
    assert tr.lr_factor(1000) == 1.0 and tr.lr_factor(int(0.72 * total) - 1) == 1.0
    assert dataclasses.replace(tr, warmup_steps=0).lr_factor(0) == 1.0
    mid = int(0.72 * total + 0.5 * (0.28 * total))
    assert abs(tr.lr_factor(mid) - 0.5) < 1e-3 and tr.lr_factor(total) == 0.0


def test_pool_layer_matches_pooling_every_point_then_sampling():
    """PoolLayer searches neighbours for the kept points only: the same output as max-pooling
    every point over its neighbours and then keeping 1/rate of them (train: the same random
    draw; eval: strided), and the same gradients."""
    from ssp_pose.gcn3d import PoolLayer, indexing_neighbor

    g = torch.Generator().manual_seed(5)
    v = torch.rand(3, 64, 3, generator=g, dtype=torch.float64)
    f = torch.randn(3, 64, 9, generator=g, dtype=torch.float64, requires_grad=True)
    pool = PoolLayer(4, 4)
    for training in (True, False):
        pool.train(training)
        torch.manual_seed(7)
        kept, pooled = pool(v, f)
        torch.manual_seed(7)
        full = indexing_neighbor(f, get_neighbor_index(v, 4)).max(dim=2).values
        sample = torch.randperm(64)[:16] if training else torch.arange(0, 64, 4)
        torch.testing.assert_close(kept, v[:, sample], rtol=0, atol=0)
        torch.testing.assert_close(pooled, full[:, sample], rtol=0, atol=0)
        w = torch.randn(pooled.shape, generator=g, dtype=torch.float64)
        torch.testing.assert_close(torch.autograd.grad(pooled, f, w)[0],
                                   torch.autograd.grad(full[:, sample], f, w)[0])


def test_a_removed_option_loads_at_its_no_op_value_and_is_refused_when_on():
    """The shipped checkpoint stores ``model.axis_sign: false`` (an option since removed): it
    loads, as does any config holding the removed option off; one holding it on is refused."""
    from ssp_pose.infer import SHIPPED_CHECKPOINT, load_model

    stored = torch.load(SHIPPED_CHECKPOINT, weights_only=True)["config"]
    assert stored["model"]["axis_sign"] is False
    _, config, model = load_model(SHIPPED_CHECKPOINT)
    assert config.model == Config.from_dict({**stored, "model": {k: v for k, v in stored["model"].items()
                                                                 if k != "axis_sign"}}).model
    plain = Config.from_dict({"model": {"axis_sign": False}, "loss": {"axis_sign_wt": 0.5}})
    assert plain.to_dict() == Config().to_dict() and "axis_sign" not in plain.to_dict()["model"]
    for bad in (True, 1, "false"):
        with pytest.raises(ValueError, match=r"config\.model\.axis_sign: .*this option was removed"):
            Config.from_dict({"model": {"axis_sign": bad}})
    with pytest.raises(ValueError, match="unknown key"):
        Config.from_dict({"model": {"axis_signs": False}})
