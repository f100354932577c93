"""ssp_pose.refine and the Predictor's ``icp`` stage on a small generated split: a slightly
perturbed ground-truth pose gets better, a correct pose is not made worse (the harm limits: no
instance worse by more than 5 degrees or 2 cm), the table plane comes from the depth image and an
instance without a plane under it is still refined without the support term and says so; the
refine field of the results; bad input."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simdata import categories, nocs_io
from simdata.generate import GenerateConfig, run
from simdata.prior import load_prior
from ssp_pose.evaluate import ground_truth_from_label, rotation_translation_error
from ssp_pose.infer import refine_predictions
from ssp_pose.refine import fit_table_plane, refine_pose

SMALL = {"scene": {"image_width": 320, "image_height": 240, "intrinsics": [288.75, 288.75, 159.5, 119.5],
                   "num_objects": [3, 4]}}
K = np.array([[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two generated scenes, one frame each: (depth_mm, masks, ground-truth poses) per frame."""
    root = tmp_path_factory.mktemp("refine_data")
    run(root, num_scenes=2, frames_per_scene=1, seed=11, split="test", config=GenerateConfig.from_dict(SMALL),
        progress=False)
    out = []
    for scene in ("00000", "00001"):
        prefix = root / "CAMERA" / "test" / scene / "0000"
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        depth = nocs_io.read_depth(f"{prefix}_depth.png")
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        gt = ground_truth_from_label(label, str(prefix))
        poses = []
        for RT, scale, cid, hv in zip(gt["gt_RTs"], gt["gt_scales"], gt["gt_class_ids"], gt["gt_handle_visibility"]):
            s = np.cbrt(np.linalg.det(RT[:3, :3]))
            poses.append({"class_id": int(cid), "R": RT[:3, :3] / s, "t": RT[:3, 3].copy(), "size": scale * s,
                          "valid": True, "handle_visible": bool(hv)})
        masks = np.stack([mask == i for i in label["instance_ids"]])
        out.append((depth, masks, poses))
    return out


PRIOR = load_prior()


def _errors(results, gts):
    """(rotation deg, translation cm) of each result against its ground truth (NOCS protocol)."""
    out = []
    for r, g in zip(results, gts):
        rt = lambda p: np.block([[p["R"] * np.linalg.norm(p["size"]), p["t"][:, None]], [np.zeros((1, 3)), 1]])
        out.append(rotation_translation_error(rt(r), rt(g), categories.get(g["class_id"]).name,
                                              g["handle_visible"], clip=True))
    return np.array(out)


def _perturbed(poses, seed, deg=4.0, cm=1.5, size_frac=0.1):
    rng = np.random.default_rng(seed)
    out = []
    for p in poses:
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
        shift = rng.normal(size=3)
        out.append(dict(p, R=turn @ p["R"], t=p["t"] + cm / 100 * shift / np.linalg.norm(shift),
                        size=p["size"] * (1 + size_frac * rng.choice([-1, 1], 3))))
    return out


def _usable(depth, masks, poses, least=200):
    keep = [k for k in range(len(poses)) if np.count_nonzero(masks[k] & (depth > 0)) >= least]
    return masks[keep], [poses[k] for k in keep]


def test_a_perturbed_pose_gets_better_and_a_correct_one_no_worse(frames):
    n_better = n_total = 0
    for f, (depth, masks, poses) in enumerate(frames):
        masks, poses = _usable(depth, masks, poses)
        start = _perturbed(poses, f)
        refined = refine_predictions([dict(p) for p in start], depth, masks, K, PRIOR)
        e0, e1 = _errors(start, poses), _errors(refined, poses)
        assert all(r["refine"]["plane"] for r in refined), "a tabletop frame: every instance on the plane"
        # the harm limits: no instance worse by more than 5 degrees or 2 cm
        assert np.all(e1[:, 0] <= e0[:, 0] + 5 + 1e-6) and np.all(e1[:, 1] <= e0[:, 1] + 2 + 1e-6), (e0, e1)
        n_better += int(np.sum(e1[:, 1] < e0[:, 1] - 0.5))
        n_total += len(poses)
        moved = np.array([r["refine"]["accepted"] for r in refined])
        assert np.all(e1[moved, 1] < e0[moved, 1]), (e0, e1)  # each accepted fit is nearer in translation
        assert np.mean(e1[:, 1]) < np.mean(e0[:, 1])
        exact = refine_predictions([dict(p) for p in poses], depth, masks, K, PRIOR)
        e = _errors(exact, poses)
        assert np.all(e[:, 0] <= 5 + 1e-6) and np.all(e[:, 1] <= 2 + 1e-6), e
    assert n_total >= 4 and n_better >= 2, (n_better, n_total)


def test_no_plane_in_view_still_refines_without_the_support_term(frames):
    depth, masks, poses = frames[0]
    masks, poses = _usable(depth, masks, poses)
    held = np.where(np.any(masks, axis=0), depth, 0).astype(depth.dtype)  # objects alone: no table
    start = _perturbed(poses, 7)
    refined = refine_predictions([dict(p) for p in start], held, masks, K, PRIOR)
    assert not any(r["refine"]["plane"] for r in refined)
    assert any(r["refine"]["accepted"] for r in refined)
    e0, e1 = _errors(start, poses), _errors(refined, poses)
    assert np.all(e1[:, 0] <= e0[:, 0] + 5 + 1e-6) and np.all(e1[:, 1] <= e0[:, 1] + 2 + 1e-6), (e0, e1)
    assert np.mean(e1[:, 1]) < np.mean(e0[:, 1])


def test_an_object_lifted_off_the_table_is_refined_without_the_plane(frames):
    depth, masks, poses = frames[0]
    masks, poses = _usable(depth, masks, poses)
    k = 0
    rows, cols = np.nonzero(masks[k] & (depth > 0))
    z = depth[rows, cols] / 1000.0
    pts = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
    bg_rows, bg_cols = np.nonzero((depth > 0) & ~np.any(masks, axis=0))
    zb = depth[bg_rows, bg_cols] / 1000.0
    table = fit_table_plane(np.stack([(bg_cols - K[0, 2]) * zb / K[0, 0], (bg_rows - K[1, 2]) * zb / K[1, 1], zb], 1))
    lift = 0.12 * table[0]  # 12 cm up from the table, toward the camera side
    p = poses[k]
    on = refine_pose(p["class_id"], p["R"], p["t"], p["size"], pts, PRIOR[p["class_id"] - 1], plane=table)
    off = refine_pose(p["class_id"], p["R"], p["t"] + lift, p["size"], pts + lift, PRIOR[p["class_id"] - 1],
                      plane=table)
    assert on.plane and not off.plane
    assert off.summary()["plane"] is False


def test_the_plane_is_the_table_of_the_depth_image(frames):
    depth, masks, poses = frames[1]
    rows, cols = np.nonzero((depth > 0) & ~np.any(masks, axis=0))
    z = depth[rows, cols] / 1000.0
    n, d = fit_table_plane(np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1), seed=3)
    assert abs(np.linalg.norm(n) - 1) < 1e-9 and d > 0  # the camera above it
    for p in poses:  # each object's box centre above the table by about half its height or more
        assert n @ p["t"] + d > 0.01


def test_too_few_points_and_unknown_category():
    res = refine_pose("can", np.eye(3), np.array([0, 0, 0.6]), np.full(3, 0.08), np.random.rand(10, 3),
                      PRIOR[3])
    assert not res.accepted and np.allclose(res.t, [0, 0, 0.6])
    nan = refine_pose("can", np.eye(3), np.zeros(3), np.full(3, 0.08), np.full((100, 3), np.nan), PRIOR[3])
    assert not nan.accepted and nan.num_points == 0
    with pytest.raises(ValueError):
        refine_pose("teapot", np.eye(3), np.zeros(3), np.ones(3) * 0.1, np.zeros((50, 3)), PRIOR[0])


def test_the_predictor_refines_as_its_stage_and_says_so(frames):
    """Predictor(...) refines by default (refine="icp"; a tiny random-init model): every valid result carries the
    ``refine`` field with the network's pose as ``initial``; refine="none" leaves no such field."""
    from pathlib import Path

    import torch

    from ssp_pose.config import Config
    from ssp_pose.infer import Predictor
    from ssp_pose.model import SSPPose

    torch.manual_seed(0)
    cfg = Config.from_yaml(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml")
    model = SSPPose(cfg).eval()
    depth, masks, poses = frames[0]
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    ids = np.array([p["class_id"] for p in poses])
    plain = Predictor(model, cfg, refine="none").predict(rgb, depth, masks, ids, K)
    refined = Predictor(model, cfg).predict(rgb, depth, masks, ids, K)
    assert all("refine" not in r for r in plain)
    for a, b in zip(plain, refined):
        if not b["valid"]:
            continue
        assert np.allclose(b["refine"]["initial"]["t"], a["t"]) and isinstance(b["refine"]["plane"], bool)
        assert np.allclose(b["R"] @ b["R"].T, np.eye(3), atol=1e-5)
    with pytest.raises(ValueError, match="refine"):
        Predictor(model, cfg, refine="magic")


def test_a_kept_axis_is_not_tilted_and_the_rest_is_refined():
    """For the categories of KEEP_AXIS (bowls, cans) the fit refines translation and size but keeps
    the estimate's symmetry axis; ``keep_axis=False`` lets the same fit tilt it toward the view."""
    from ssp_pose.refine import KEEP_AXIS

    assert "bowl" in KEEP_AXIS and "can" in KEEP_AXIS and "bottle" not in KEEP_AXIS
    prior = PRIOR[categories.get("can").class_id - 1]
    size = np.array([0.07, 0.14, 0.07])
    R_true, t_true = Rotation.from_euler("x", 30, degrees=True).as_matrix(), np.array([0.02, -0.01, 0.6])
    model = prior * (size / (2 * np.abs(prior).max(0)))
    cam = model @ R_true.T + t_true
    facing = (cam - t_true) @ (-t_true / np.linalg.norm(t_true)) > -0.01  # the side the camera sees
    pts = cam[facing]
    R0 = Rotation.from_euler("z", 4, degrees=True).as_matrix() @ R_true
    t0 = t_true + np.array([0.008, 0.0, 0.0])
    kept = refine_pose("can", R0, t0, size, pts, prior, keep_axis=True)
    free = refine_pose("can", R0, t0, size, pts, prior, keep_axis=False)
    axis = lambda R: R[:, 1]
    tilt = lambda R, ref: np.degrees(np.arccos(np.clip(axis(R) @ axis(ref), -1, 1)))
    assert kept.accepted and tilt(kept.R, R0) < 0.05, tilt(kept.R, R0)
    assert np.linalg.norm(kept.t - t_true) < 0.5 * np.linalg.norm(t0 - t_true)
    assert free.accepted and tilt(free.R, R_true) < tilt(R0, R_true) - 1, (tilt(free.R, R_true), tilt(R0, R_true))
