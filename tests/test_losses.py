"""SSP-Pose loss terms against independent (NumPy / loop) computations, on small real inputs."""
import math

import numpy as np
import pytest
import torch

from simdata import categories
from ssp_pose.config import Config
from ssp_pose.geometry import mirror_in_camera, mirror_points, rotation_about_y, spd_canonical_y_rotation
from ssp_pose.losses import (chamfer_distance, consistency_loss, pose_loss, recon_loss, spd_coord_loss,
                             ssp_pose_loss, sym_aware_coord_loss, sym_shape_loss)

SYM = {s: i for i, s in enumerate(categories.SYMMETRY_TYPES)}
CAT = {c.name: c.class_id - 1 for c in categories.CATEGORIES}


def random_rotations(b, rng):
    q = rng.normal(size=(b, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1)
    return R.reshape(b, 3, 3)


def ry_np(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_chamfer_matches_brute_force_loop():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2, 17, 3))
    b = rng.normal(size=(2, 23, 3))
    for squared in (True, False):
        ref = []
        for k in range(2):
            d = np.array([[np.sum((p - q) ** 2) for q in b[k]] for p in a[k]])
            if not squared:
                d = np.sqrt(d)
            ref.append(d.min(axis=1).mean() + d.min(axis=0).mean())
        got = chamfer_distance(torch.tensor(a), torch.tensor(b), squared=squared).numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_chamfer_gradient_equals_the_dense_minimum():
    """The Chamfer distance takes its nearest neighbours without autograd and recomputes the
    chosen pairs' distances; value and gradient equal those of the min over the full matrix."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(3, 40, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 25, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    for squared in (True, False):
        d = (a[:, :, None] - b[:, None]).pow(2).sum(-1)
        if not squared:
            d = torch.sqrt(d + 1e-12)
        ref = d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)
        got = chamfer_distance(a, b, squared=squared)
        torch.testing.assert_close(got, ref)
        w = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        for x, y in zip(torch.autograd.grad((got * w).sum(), (a, b)), torch.autograd.grad((ref * w).sum(), (a, b))):
            torch.testing.assert_close(x, y)
    # b a function of a, as in Eq. 7 (the deformed prior against its mirror image)
    mirrored = lambda p: p * torch.tensor([1.0, 1.0, -1.0], dtype=p.dtype)
    d = (a[:, :, None] - mirrored(a)[:, None]).pow(2).sum(-1)
    ref = d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)
    torch.testing.assert_close(torch.autograd.grad(chamfer_distance(a, mirrored(a)).sum(), a)[0],
                               torch.autograd.grad(ref.sum(), a)[0])


def test_mirror_maps_match_category_table():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(3, 5, 3))
    sym = torch.tensor([SYM["none"], SYM["rotational"], SYM["reflection"]])
    got = mirror_points(torch.tensor(pts), sym).numpy()
    for k, name in enumerate(categories.SYMMETRY_TYPES):
        np.testing.assert_allclose(got[k], categories.mirror(pts[k], name))
    # Eq. 6 written out
    np.testing.assert_allclose(got[1], pts[1] * [-1, 1, -1])
    np.testing.assert_allclose(got[2], pts[2] * [1, 1, -1])


def _posed(b, n, rng, sym_types):
    R = random_rotations(b, rng)
    t = rng.normal(size=(b, 3)) * 0.1 + [0, 0, 0.8]
    s = rng.uniform(0.1, 0.3, size=b)
    c = rng.uniform(-0.3, 0.3, size=(b, n, 3))
    p = s[:, None, None] * c @ R.transpose(0, 2, 1) + t[:, None]
    return R, t, s, c, p, torch.tensor(sym_types)


def test_recon_loss_zero_for_perfect_mirrored_prediction_and_positive_otherwise():
    rng = np.random.default_rng(2)
    sym = [SYM["none"], SYM["rotational"], SYM["reflection"]]
    R, t, s, c, p, sym_t = _posed(3, 40, rng, sym)
    # independent construction: mirror in the canonical frame with the sign table, then pose
    signs = np.array([categories.MIRROR_SIGNS[categories.SYMMETRY_TYPES[k]] for k in sym])
    mirrored = s[:, None, None] * (c * signs[:, None]) @ R.transpose(0, 2, 1) + t[:, None]
    T = lambda x: torch.tensor(x)
    per, has = recon_loss(T(mirrored), T(p), T(R), T(t), sym_t)
    assert has.all()
    np.testing.assert_allclose(per.numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(mirror_in_camera(T(p), T(R), T(t), sym_t).numpy(), mirrored, atol=1e-12)
    # the un-mirrored points are the right answer only without symmetry
    per, _ = recon_loss(T(p), T(p), T(R), T(t), sym_t)
    assert per[0] < 1e-12 and per[1] > 1e-3 and per[2] > 1e-3
    # a 1 cm shift of every predicted point costs 1 cm per axis (L1 norm of the vector)
    per, _ = recon_loss(T(mirrored + 0.01), T(p), T(R), T(t), sym_t)
    np.testing.assert_allclose(per.numpy(), 0.03, rtol=1e-9)


def test_consistency_loss_zero_for_perfect_prediction_including_relabelled_mug():
    rng = np.random.default_rng(3)
    R, t, s, c, p, _ = _posed(2, 30, rng, [0, 0])
    # sample 0: bounding-box NOCS, diagonal 1 (size = s * nocs extents with |extents| = 1);
    # sample 1: SPD mug, NOCS s0 (c + T0) with diagonal s0 = 0.8
    ext = np.array([[0.5, 0.6, math.sqrt(1 - 0.25 - 0.36)], [0.4, 0.3, 0.5]])
    ext[1] *= 0.8 / np.linalg.norm(ext[1])
    size = s[:, None] * ext
    T = lambda x: torch.tensor(x)
    per, has = consistency_loss(T(p), T(R), T(t), T(size), T(c), T(np.linalg.norm(ext, axis=1)))
    assert has.all()
    np.testing.assert_allclose(per.numpy(), 0.0, atol=1e-12)
    # independent value for a wrong translation: c_p - c = -R^T dt / L for every point
    dt = np.array([0.01, -0.02, 0.005])
    per, _ = consistency_loss(T(p), T(R), T(t + dt), T(size), T(c), T(np.linalg.norm(ext, axis=1)))
    ref = [np.abs(R[k].T @ dt / s[k]).sum() for k in range(2)]
    np.testing.assert_allclose(per.numpy(), ref, rtol=1e-9)


def test_sym_coord_loss_invariant_to_symmetry_rotations_for_bottle_not_camera():
    rng = np.random.default_rng(4)
    n_rot = 30
    gt = rng.uniform(-0.3, 0.3, size=(1, 50, 3))
    pred = gt @ ry_np(0.3) + rng.normal(scale=0.01, size=gt.shape)
    T = lambda x: torch.tensor(x)
    for name, invariant in (("bottle", True), ("camera", False)):
        sym = torch.tensor([SYM[categories.symmetry_type(name)]])
        base, has, _ = sym_aware_coord_loss(T(pred), T(gt), sym, n_rotations=n_rot)
        assert has.all()
        for k in (1, 7, 29):
            rotated = gt @ ry_np(2 * math.pi * k / n_rot)
            other, _, _ = sym_aware_coord_loss(T(pred), T(rotated), sym, n_rotations=n_rot)
            if invariant:
                np.testing.assert_allclose(other.numpy(), base.numpy(), rtol=1e-9)
            else:
                assert abs(other.item() - base.item()) > 0.01
    # camera: identity only, i.e. plain mean L1 norm
    sym = torch.tensor([SYM["none"]])
    val, _, _ = sym_aware_coord_loss(T(pred), T(gt), sym)
    np.testing.assert_allclose(val.item(), np.abs(pred - gt).sum(-1).mean(), rtol=1e-9)


def test_sym_coord_loss_matches_loop_over_candidates_with_mask():
    rng = np.random.default_rng(5)
    gt = rng.uniform(-0.3, 0.3, size=(2, 40, 3))
    pred = rng.uniform(-0.3, 0.3, size=(2, 40, 3))
    mask = rng.uniform(size=(2, 40)) > 0.3
    sym = torch.tensor([SYM["rotational"], SYM["reflection"]])
    got, _, _ = sym_aware_coord_loss(torch.tensor(pred), torch.tensor(gt), sym, torch.tensor(mask), 12)
    cands = [[ry_np(2 * math.pi * k / 12) for k in range(12)], [np.eye(3)]]  # reflection: identity only
    for b in range(2):
        vals = [np.abs(pred[b][mask[b]] - gt[b][mask[b]] @ Tk).sum(-1).mean() for Tk in cands[b]]
        np.testing.assert_allclose(got[b].item(), min(vals), rtol=1e-9)


def test_sym_coord_loss_has_no_mirror_candidate_for_reflection_samples():
    """Eq. 8's candidates are rotations: a laptop / handle-visible mug NOCS map matched to the
    z -> -z mirror of its target (which no proper rotation produces) is penalised in full."""
    rng = np.random.default_rng(11)
    gt = rng.uniform(-0.3, 0.3, size=(1, 60, 3))
    mirrored = gt * [1.0, 1.0, -1.0]
    for name, handle in (("laptop", True), ("mug", True)):
        sym = torch.tensor([SYM[categories.symmetry_type(name, handle)]])
        val, _, best = sym_aware_coord_loss(torch.tensor(mirrored), torch.tensor(gt), sym)
        np.testing.assert_allclose(val.item(), np.abs(mirrored - gt).sum(-1).mean(), rtol=1e-9)
        assert val.item() > 0.1 and best.item() == 0


def test_sym_shape_term_takes_the_shape_symmetry_for_handle_hidden_mugs():
    """L^SP_sym (Eq. 7) on a mug whose handle the frame hides: the mug *shape* is reflection
    symmetric, so a deformed prior symmetric under z -> -z (not about y) costs nothing."""
    rng = np.random.default_rng(12)
    batch = _batch()
    out = _outputs(batch, rng)
    half = rng.uniform(-0.3, 0.3, size=(batch["model"].shape[1] // 2, 3))
    handle_mug = np.concatenate([half + [0.2, 0, 0], (half + [0.2, 0, 0]) * [1, 1, -1]])
    out["deformed_prior"] = torch.tensor(np.stack([handle_mug] * 3), dtype=torch.float32)
    batch = dict(batch, category=torch.tensor([CAT["mug"]] * 3),
                 sym_type=torch.tensor([SYM[categories.symmetry_type("mug", False)]] * 3))
    assert ssp_pose_loss(out, batch, Config())["sp_sym_shape"].item() < 1e-7  # float32 round-off
    # the rotational map of the frame's symmetry type would have charged it
    assert sym_shape_loss(out["deformed_prior"], batch["sym_type"]).min().item() > 1e-3


def test_spd_coord_loss_canonicalises_only_rotational_categories():
    rng = np.random.default_rng(6)
    # SPD's map sends any pure rotation about y to the identity
    th = torch.tensor([0.3, -2.0, 3.0])
    np.testing.assert_allclose((rotation_about_y(th) @ spd_canonical_y_rotation(rotation_about_y(th))).numpy(),
                               np.tile(np.eye(3), (3, 1, 1)), atol=1e-6)
    R0 = random_rotations(1, rng)[0]
    c = rng.uniform(-0.3, 0.3, size=(40, 3))
    pred = c @ ry_np(0.2) + 0.02
    phi = 1.1
    # the same observation labelled with two y-equivalent GT poses: R0 / c and R0 Ry(phi) / Ry(phi)^T c
    R_gt = torch.tensor(np.stack([R0, R0 @ ry_np(phi)]))
    nocs = torch.tensor(np.stack([c, c @ ry_np(phi)]))
    for name, same in (("bottle", True), ("camera", False)):
        cat = torch.tensor([CAT[name]] * 2)
        per, _ = spd_coord_loss(torch.tensor(np.stack([pred, pred])), nocs, R_gt, cat)
        assert (abs(per[0] - per[1]).item() < 1e-9) == same
    # smooth-L1 value against its definition
    d = np.abs(pred - c)
    ref = np.where(d > 0.1, d - 0.05, d ** 2 / 0.2).sum(-1).mean()
    per, _ = spd_coord_loss(torch.tensor(pred[None]), torch.tensor(c[None]), torch.eye(3, dtype=torch.float64)[None],
                            torch.tensor([CAT["camera"]]))
    np.testing.assert_allclose(per.item(), ref, rtol=1e-9)


def test_sym_shape_loss_zero_for_symmetric_shapes_positive_otherwise():
    rng = np.random.default_rng(7)
    half = rng.uniform(-0.3, 0.3, size=(20, 3))
    laptop_like = np.concatenate([half, half * [1, 1, -1]])  # symmetric under z -> -z
    bottle_like = np.concatenate([half, half * [-1, 1, -1]])  # symmetric under the 180-degree y turn
    asym = rng.uniform(-0.3, 0.3, size=(40, 3))
    shapes = torch.tensor(np.stack([laptop_like, bottle_like, asym, asym]))
    sym = torch.tensor([SYM["reflection"], SYM["rotational"], SYM["reflection"], SYM["none"]])
    val = sym_shape_loss(shapes, sym).numpy()
    assert val[0] < 1e-10 and val[1] < 1e-10 and val[3] == 0.0 and val[2] > 1e-3


def test_pose_loss_skips_r_x_for_rotational_samples():
    rng = np.random.default_rng(8)
    R = torch.tensor(random_rotations(2, rng))
    out = {"r_x": R[:, :, 0].clone(), "r_y": R[:, :, 1].clone(), "conf_x": torch.ones(2, dtype=torch.float64),
           "conf_y": torch.ones(2, dtype=torch.float64), "t": torch.zeros(2, 3, dtype=torch.float64),
           "size_residual": torch.zeros(2, 3, dtype=torch.float64)}
    args = (R, torch.zeros(2, 3, dtype=torch.float64), torch.ones(2, 3, dtype=torch.float64),
            torch.ones(2, 3, dtype=torch.float64))
    sym = torch.tensor([SYM["rotational"], SYM["none"]])
    perfect = pose_loss(out, *args, sym)
    assert all(v.item() < 1e-12 for v in perfect.values())
    wrong_x0 = dict(out, r_x=torch.stack([-out["r_x"][0], out["r_x"][1]]))
    assert pose_loss(wrong_x0, *args, sym)["pose_rot_x"].item() < 1e-12  # bottle's r_x is ignored
    wrong_x1 = dict(out, r_x=torch.stack([out["r_x"][0], -out["r_x"][1]]))
    terms = pose_loss(wrong_x1, *args, sym)
    np.testing.assert_allclose(terms["pose_rot_x"].item(), (2 * R[1, :, 0].abs()).mean().item(), rtol=1e-9)
    # confidence target exp(-13.7 |2 r|^2) ~ 0, predicted 1: error 1 on the one valid sample
    np.testing.assert_allclose(terms["pose_conf_x"].item(), 1.0, atol=1e-12)


# ----------------------------------------------------------------------------------------
def _batch(b=3, n=64, m=48, seed=0):
    rng = np.random.default_rng(seed)
    names = ["bottle", "camera", "laptop"][:b]
    R, t, s, c, p, sym_t = _posed(b, n, rng, [SYM[categories.symmetry_type(x)] for x in names])
    model = rng.uniform(-0.3, 0.3, size=(b, m, 3))
    f = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)
    nocs_size = 2 * np.abs(c).max(axis=1)
    nocs_size /= np.linalg.norm(nocs_size, axis=1, keepdims=True)
    inlier = rng.uniform(size=(b, n)) > 0.2
    return {"points": f(p), "nocs": f(c), "nocs_valid": torch.ones(b, n, dtype=torch.bool), "inlier": f(inlier),
            "R": f(R), "t": f(t), "scale": f(s), "size": f(s[:, None] * nocs_size), "nocs_size": f(nocs_size),
            "category": torch.tensor([CAT[x] for x in names]), "sym_type": sym_t,
            "model": f(model), "prior": f(model + 0.01)}


def _outputs(batch, rng):
    b, n = batch["points"].shape[:2]
    m = batch["model"].shape[1]
    f = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)
    return {"r_x": batch["R"][:, :, 0], "r_y": batch["R"][:, :, 1], "conf_x": torch.full((b,), 0.5),
            "conf_y": torch.full((b,), 0.5), "t": batch["t"] + 0.01, "R_full": batch["R"],
            "size": batch["size"], "size_residual": f(rng.normal(size=(b, 3)) * 0.01),
            "mirrored": batch["points"] + 0.01, "inlier_prob": torch.full((b, n), 0.7),
            "inlier_logit": torch.zeros(b, n), "nocs": batch["nocs"] + 0.02, "deltas": f(rng.normal(size=(b, m, 3)) * .01),
            "deformed_prior": batch["model"] + 0.01, "assign_logits": f(rng.normal(size=(b, n, m)))}


def test_total_is_weighted_sum_and_switches_select_terms():
    rng = np.random.default_rng(9)
    batch = _batch()
    out = _outputs(batch, rng)
    cfg = Config()
    terms = ssp_pose_loss(out, batch, cfg)
    lam = cfg.loss
    ref = (lam.lambda_pose * terms["L_pose"] + lam.lambda_sp * terms["L_SP"] + lam.lambda_mask * terms["L_mask"]
           + lam.lambda_recon * terms["L_recon"] + lam.lambda_con * terms["L_con"])
    np.testing.assert_allclose(terms["total"].item(), ref.item(), rtol=1e-6)
    for key in ("L_pose", "L_SP", "L_mask", "L_recon", "L_con", "sp_coord", "sp_sym_shape", "sp_cd",
                "sp_entropy", "sp_deform", "pose_rot_x", "pose_rot_y", "pose_t", "pose_size"):
        assert key in terms and torch.isfinite(terms[key])
    # L_mask: mean |p - label|, with p = 0.7
    lbl = batch["inlier"].numpy()
    np.testing.assert_allclose(terms["L_mask"].item(), np.abs(0.7 - lbl).mean(), rtol=1e-6)
    # A1 (direct only): only L_pose counts
    a1 = Config.from_dict({"model": {"prior": False, "sym_recon": False},
                           "loss": {"sym_loss": False, "removal": False}})
    t1 = ssp_pose_loss(out, batch, a1)
    assert t1["L_SP"].item() == 0 and t1["L_con"].item() == 0 and t1["L_recon"].item() == 0
    assert "sp_coord" not in t1
    np.testing.assert_allclose(t1["total"].item(), 8.0 * t1["L_pose"].item(), rtol=1e-6)


def test_bad_inputs_raise_clear_value_errors():
    rng = np.random.default_rng(10)
    batch = _batch()
    out = _outputs(batch, rng)
    cfg = Config()
    bad = dict(batch, points=batch["points"].clone())
    bad["points"][0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="points"):
        ssp_pose_loss(out, bad, cfg)
    with pytest.raises(ValueError, match="'R'"):
        ssp_pose_loss(out, dict(batch, R=batch["R"][:, :2]), cfg)
    with pytest.raises(ValueError, match="category"):
        ssp_pose_loss(out, dict(batch, category=torch.tensor([0, 2, 6])), cfg)
    with pytest.raises(ValueError, match="inlier"):
        ssp_pose_loss(out, {k: v for k, v in batch.items() if k != "inlier"}, cfg)
