"""ssp_pose.data.dataset: PoseDataset over a small tree written with simdata.nocs_io (boxes ray-cast at
known poses) and over the shared public-layout fixture; augmentation, mixing, bad input."""
import json
import shutil

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from simdata import categories, nocs_io
from ssp_pose.data.dataset import AugmentConfig, MixedSampler, PoseDataset, Sample, collate, mixed_dataset
from ssp_pose.data.masks import MaskPerturbConfig
from shared_data import NOCS_FIXTURE, needs_nocs_fixture

H, W = 120, 160
K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
WALL_Z = 1.0
FIXTURE = NOCS_FIXTURE


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(deg))[0]


def _unit(e):
    e = np.asarray(e, float)
    return e / np.linalg.norm(e)


CAM_E = _unit([0.4, 0.55, 0.73])
MUG_E = _unit([0.9, 0.6, 0.6])
MUG_T0 = np.array([0.1, 0.0, 0.0])
MUG_S0 = 1.0 / np.linalg.norm(MUG_E + 2 * np.abs(MUG_T0))  # SPD: body-centred size has norm 1


def _raycast(objects):
    """Depth (m) and per-pixel instance id / NOCS of boxes in front of a wall at z = WALL_Z."""
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    depth = np.full((H, W), WALL_Z)
    ids = np.full((H, W), 255, np.uint8)
    nocs = np.zeros((H, W, 3))
    for o in objects:
        R, t, s, e = o["R"], np.asarray(o["t"]), o["scale"], o["nocs_size"]
        org = R.T @ (-t) / s
        dl = d @ R / s  # ray directions in the NOCS frame
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-e / 2 - org) / dl, (e / 2 - org) / dl
        tnear = np.nanmax(np.minimum(t1, t2), -1)
        tfar = np.nanmin(np.maximum(t1, t2), -1)
        hit = (tnear <= tfar) & (tnear > 0) & (tnear < depth)
        depth[hit] = tnear[hit]
        ids[hit] = o["instance_id"]
        nocs[hit] = org + tnear[hit][:, None] * dl[hit]
    return depth, ids, np.clip(nocs, -0.5, 0.5)


def _objects(frame):
    cam = dict(instance_id=1, class_id=3, model_id="cam-0", R=_rot([1, 2, 0.5], 35 + 20 * frame),
               t=[-0.08, 0.01, 0.7], scale=0.22, nocs_size=CAM_E, handle_visible=True)
    mug = dict(instance_id=2, class_id=6, model_id="mug-0", R=_rot([0.2, 1, 0.1], -50 + 30 * frame),
               t=[0.09, 0.02, 0.75], scale=0.16, nocs_size=MUG_E, handle_visible=frame == 0)
    dist = dict(instance_id=3, class_id=0, model_id="dist-0", R=np.eye(3), t=[0.0, -0.12, 0.85],
                scale=0.08, nocs_size=_unit([1, 1, 1]), handle_visible=True)
    return [cam, mug, dist]


def _box_points(e, n, rng):
    pts = rng.uniform(-0.5, 0.5, size=(n, 3)) * e
    axis = rng.integers(0, 3, n)
    pts[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * e[axis] / 2
    return pts


def _write_tree(root, n_frames=2):
    rng = np.random.default_rng(0)
    mug_meta = {"mug-0": [MUG_T0, MUG_S0]}
    entries = []
    for f in range(n_frames):
        objs = _objects(f)
        depth_m, ids, nocs = _raycast(objs)
        for o in objs:
            o["bbox"] = nocs_io.mask_bbox(ids, o["instance_id"])
        depth_mm = np.rint(depth_m * 1000).astype(np.uint16)
        rec = nocs_io.FrameRecord(
            color=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth_mm=depth_mm,
            depth_clean_mm=depth_mm.copy(), mask=ids, nocs=nocs, nocs_valid=ids != 255,
            meta=[nocs_io.MetaLine(o["instance_id"], o["class_id"], "00000000", o["model_id"]) for o in objs],
            label=nocs_io.build_label(objs, split_is_test=False, mug_meta=mug_meta))
        nocs_io.write_frame(root / "CAMERA" / "train" / "00000", f, rec)
        entries.append(nocs_io.frame_entry("train", 0, f))
    nocs_io.write_list(root / "CAMERA" / "train_list.txt", entries)
    nocs_io.write_model_points(root / "obj_models" / "camera_train.pkl", {
        "cam-0": _box_points(CAM_E, 1024, rng),
        "mug-0": MUG_S0 * (_box_points(MUG_E, 1024, rng) + MUG_T0),
    })
    nocs_io.write_mug_meta(root / "obj_models" / "mug_meta.pkl", mug_meta)
    (root / "meta.json").write_text(json.dumps({"intrinsics": {"fx": 150.0, "fy": 150.0, "cx": 79.5, "cy": 59.5}}))
    return root


PRIOR = np.random.default_rng(1).normal(size=(6, 1024, 3)).astype(np.float32) * 0.1


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return _write_tree(tmp_path_factory.mktemp("nocs_root"))


def _residual(s):
    return np.linalg.norm(s["points"] - (s["scale"] * s["nocs"] @ s["R"].T + s["t"]), axis=1)


def test_samples_consistent_with_pose(tree):
    ds = PoseDataset(tree, "CAMERA", "train", n_points=256, prior=PRIOR)
    assert len(ds) == 4 and ds.skipped == 0  # 2 frames x 2 labelled instances; distractor left out
    np.testing.assert_allclose(ds.K, K)  # from meta.json
    seen = set()
    for i in range(len(ds)):
        s = ds[i]
        f = int(ds.instances["frame"][i])
        assert ds.frames[f] == s["frame"]
        obj = [o for o in _objects(f) if o["instance_id"] == int(s["instance_id"])][0]
        seen.add((f, obj["class_id"]))
        assert s["points"].shape == (256, 3) and s["points"].dtype == np.float32
        assert s["nocs_valid"].all() and (s["inlier"] == 1).all()
        assert _residual(s).max() < 0.002  # depth mm rounding + 8-bit NOCS
        assert int(s["class_id"]) == obj["class_id"] and int(s["category"]) == obj["class_id"] - 1
        np.testing.assert_allclose(s["R"], obj["R"], atol=1e-6)
        np.testing.assert_allclose(s["size"], s["scale"] * s["nocs_size"], rtol=1e-6)
        np.testing.assert_array_equal(s["prior"], PRIOR[obj["class_id"] - 1])
        np.testing.assert_allclose(s["mean_size"], categories.MEAN_SIZES_M[obj["class_id"] - 1])
        assert s["model"].shape == (1024, 3)
        if obj["class_id"] == 6:
            # SPD convention: scale / s0, NOCS s0 (c + T0), metric size unchanged.
            assert float(s["scale"]) == pytest.approx(obj["scale"] / MUG_S0, rel=1e-6)
            np.testing.assert_allclose(s["size"], obj["scale"] * (MUG_E + 2 * np.abs(MUG_T0)), rtol=1e-5)
            expected = "reflection" if obj["handle_visible"] else "rotational"
        else:
            assert float(s["scale"]) == pytest.approx(obj["scale"], rel=1e-6)
            np.testing.assert_allclose(s["nocs_size"], CAM_E, rtol=1e-6)
            expected = "none"
        assert categories.SYMMETRY_TYPES[int(s["sym_type"])] == expected
        assert bool(s["handle_visible"]) == obj["handle_visible"]
    assert seen == {(0, 3), (0, 6), (1, 3), (1, 6)}


def test_deterministic_given_seed_index_epoch(tree):
    a = PoseDataset(tree, n_points=128, prior=PRIOR, seed=3)
    b = PoseDataset(tree, n_points=128, prior=PRIOR, seed=3)
    np.testing.assert_array_equal(a[1]["points"], b[1]["points"])
    a.set_epoch(1)
    assert not np.array_equal(a[1]["points"], b[1]["points"])


def test_mixed_depth_reads_clean_or_sensor_image_per_draw(tree, tmp_path):
    root = _copy(tree, tmp_path / "mixed")
    for path in (root / "CAMERA" / "train" / "00000").glob("*_depth_clean.png"):
        d = nocs_io.read_depth(path)
        nocs_io.write_depth(path, np.where(d > 0, d + 5, 0).astype(np.uint16))  # clean 5 mm deeper
    noisy, clean, mixed = (PoseDataset(root, n_points=64, prior=PRIOR, seed=2, depth=m)
                           for m in ("noisy", "clean", "mixed"))
    picks = []
    for epoch in range(6):
        for ds in (noisy, clean, mixed):
            ds.set_epoch(epoch)
        for i in range(len(mixed)):
            m, n, c = mixed[i]["points"], noisy[i]["points"], clean[i]["points"]
            assert np.abs(c[:, 2] - n[:, 2]).min() > 0.004  # the two images differ at every point
            # The clean/sensor choice has its own stream: every other draw is that of "noisy".
            assert np.array_equal(m, n) or np.array_equal(m, c)
            picks.append(np.array_equal(m, c))
    assert 0 < sum(picks) < len(picks)  # both images are read
    always = PoseDataset(root, n_points=64, prior=PRIOR, seed=2, depth="mixed", clean_depth_prob=1.0)
    np.testing.assert_array_equal(always[0]["points"], PoseDataset(
        root, n_points=64, prior=PRIOR, seed=2, depth="clean")[0]["points"])
    with pytest.raises(ValueError, match="depth must be one of"):
        PoseDataset(root, prior=PRIOR, depth="sensor")
    with pytest.raises(ValueError, match="clean_depth_prob"):
        PoseDataset(root, prior=PRIOR, depth="mixed", clean_depth_prob=1.5)


def test_few_pixels_sampled_with_replacement_and_min_points(tree):
    ds = PoseDataset(tree, n_points=4096, prior=PRIOR)
    s = ds[0]
    assert s["points"].shape == (4096, 3)
    assert len(np.unique(s["points"], axis=0)) < 4096  # fewer pixels than points
    counts = [int(np.count_nonzero(nocs_io.read_mask(tree / f"{ds.frames[f]}_mask.png") == inst))
              for f, inst in zip(ds.instances["frame"], ds.instances["instance_id"])]
    threshold = sorted(counts)[1] + 1  # exactly the two smallest instances fall below
    strict = PoseDataset(tree, n_points=64, prior=PRIOR, min_points=threshold)
    assert strict.skipped == 2 and len(strict) == 2


def test_perturbed_masks_bring_outliers_without_nocs(tree):
    cfg = MaskPerturbConfig(lowres_prob=0.0, dilate_prob=1.0, dilate_radius_px=(4.0, 6.0),
                            erode_prob=0.0, shift_prob=0.0)
    ds = PoseDataset(tree, n_points=512, prior=PRIOR, mask_mode="perturbed", mask_config=cfg)
    n_out = 0
    for i in range(len(ds)):
        s = ds[i]
        valid = s["nocs_valid"]
        n_out += (~valid).sum()
        assert _residual(s)[valid].max() < 0.002
        assert (s["inlier"][~valid] == 0).all() and (s["nocs"][~valid] == 0).all()
    assert n_out > 50


ALWAYS = dict(prob=1.0, mask_morph=False)


def test_augmentation_keeps_points_consistent(tree):
    plain = PoseDataset(tree, n_points=256, prior=PRIOR)
    aug = PoseDataset(tree, n_points=256, prior=PRIOR, augment=AugmentConfig(box_cage=False, **ALWAYS))
    for i in range(len(plain)):
        a, b = plain[i], aug[i]
        valid = b["nocs_valid"]
        assert valid.all()
        # jitter is clipped at 5 mm per axis
        assert _residual(b)[valid].max() < 0.002 + np.sqrt(3) * 0.005
        np.testing.assert_allclose(b["R"] @ b["R"].T, np.eye(3), atol=1e-5)
        assert abs(np.linalg.det(b["R"]) - 1) < 1e-5
        np.testing.assert_allclose(b["size"], b["scale"] * b["nocs_size"], rtol=1e-5)
        assert np.linalg.norm(b["nocs_size"]) == pytest.approx(np.linalg.norm(a["nocs_size"]), rel=1e-5)
        # the box is stretched per axis: ratios of metric sizes changed, model points follow NOCS
        k = (b["size"] / a["size"])
        assert 0.8 - 1e-5 <= k.min() and k.max() <= 1.2 + 1e-5 and np.ptp(k) > 1e-3
        np.testing.assert_allclose(b["model"] / a["model"], np.broadcast_to(
            b["nocs_size"] / a["nocs_size"], a["model"].shape), rtol=1e-4)
        assert not np.allclose(a["R"], b["R"])
        if b["sym_type"] == categories.SYMMETRY_TYPES.index("rotational"):
            assert k[0] == pytest.approx(k[2], rel=1e-5)  # a round object stays round
    # each part can be switched off: with only translation, R and size are untouched
    only_t = PoseDataset(tree, n_points=64, prior=PRIOR, augment=AugmentConfig(
        rotation=False, box_scaling=False, box_cage=False, jitter=False, **ALWAYS))
    a, b = plain[0], only_t[0]
    np.testing.assert_array_equal(a["R"], b["R"])
    np.testing.assert_allclose(a["size"], b["size"])
    assert 0 < np.abs(b["t"] - a["t"]).max() <= 0.02 + 1e-7
    assert _residual(b).max() < 0.002


def test_augmented_labels_stay_exact(tree):
    """Every deformation on (jitter off): p = s R c + t holds on the augmented sample as on the
    plain one (the ray-cast depth is rounded to 1 mm)."""
    aug = PoseDataset(tree, n_points=512, prior=PRIOR, augment=AugmentConfig(jitter=False, **ALWAYS))
    plain = PoseDataset(tree, n_points=512, prior=PRIOR)
    for i in range(len(aug)):
        b, a = aug[i], plain[i]
        assert _residual(b)[b["nocs_valid"]].max() < 1.3 * _residual(a)[a["nocs_valid"]].max() + 1e-4
        assert b["inlier"][b["nocs_valid"]].all()
        np.testing.assert_allclose(b["size"], b["scale"] * b["nocs_size"], rtol=1e-5)


def test_rotation_augmentation_turns_about_the_camera(tree):
    plain = PoseDataset(tree, n_points=64, prior=PRIOR)
    rot = PoseDataset(tree, n_points=64, prior=PRIOR, augment=AugmentConfig(
        translation=False, box_scaling=False, box_cage=False, jitter=False, **ALWAYS))
    for i in range(len(rot)):
        a, b = plain[i], rot[i]
        dR = b["R"] @ a["R"].T
        assert not np.allclose(dR, np.eye(3), atol=1e-3)
        # t turns with the points (about the camera origin), so its distance is unchanged
        np.testing.assert_allclose(dR @ a["t"], b["t"], atol=1e-5)
        np.testing.assert_allclose(a["points"] @ dR.T, b["points"], atol=1e-5)


def test_box_cage_only_for_bowls_and_mugs(tree):
    cage_only = AugmentConfig(translation=False, rotation=False, box_scaling=False, jitter=False, **ALWAYS)
    plain = PoseDataset(tree, n_points=256, prior=PRIOR)
    cage = PoseDataset(tree, n_points=256, prior=PRIOR, augment=cage_only)
    changed = {}
    for i in range(len(cage)):
        a, b = plain[i], cage[i]
        changed[int(b["class_id"])] = not np.allclose(a["points"], b["points"], atol=1e-6)
        # the cage scales x and z as a function of y: y of the model points is only renormalised
        np.testing.assert_allclose(b["model"][:, 1] / a["model"][:, 1],
                                   b["nocs_size"][1] / a["nocs_size"][1], rtol=1e-4)
        assert _residual(b)[b["nocs_valid"]].max() < 1.3 * _residual(a)[a["nocs_valid"]].max() + 1e-4
    assert changed == {3: False, 6: True}  # the camera is untouched, the mug deformed


def test_augmentations_apply_with_their_probability(tree):
    ds = PoseDataset(tree, n_points=32, prior=PRIOR, augment=AugmentConfig(
        prob=0.3, translation=False, box_scaling=False, box_cage=False, jitter=False, mask_morph=False))
    plain = PoseDataset(tree, n_points=32, prior=PRIOR)
    turned = 0
    for epoch in range(60):
        ds.set_epoch(epoch)
        turned += not np.allclose(ds[0]["R"], plain[0]["R"])
    assert 8 <= turned <= 30  # 0.3 x 60 = 18


def test_mask_morphology_augmentation(tree):
    morph = PoseDataset(tree, n_points=512, prior=PRIOR, augment=AugmentConfig(
        rotation=False, translation=False, box_scaling=False, box_cage=False, jitter=False,
        mask_morph_prob=1.0, mask_morph_max_px=3))
    outliers = sum(int((~morph[i]["nocs_valid"]).sum()) for i in range(len(morph)))
    assert outliers > 0  # some draws dilate onto the wall


def test_samples_follow_the_sample_contract(tree):
    s = PoseDataset(tree, n_points=64, prior=PRIOR)[0]
    assert set(s) == set(Sample.__annotations__)
    n = 64
    shapes = {"points": (n, 3), "nocs": (n, 3), "nocs_valid": (n,), "inlier": (n,), "R": (3, 3), "t": (3,),
              "scale": (), "size": (3,), "nocs_size": (3,), "class_id": (), "category": (), "sym_type": (),
              "handle_visible": (), "prior": (1024, 3), "model": (1024, 3), "mean_size": (3,), "instance_id": ()}
    for k, shape in shapes.items():
        assert s[k].shape == shape, k
    assert s["points"].dtype == np.float32 and s["nocs_valid"].dtype == bool and s["class_id"].dtype == np.int64
    assert s["category"] == s["class_id"] - 1 and isinstance(s["frame"], str)


def test_collate_and_dataloader(tree):
    ds = PoseDataset(tree, n_points=128, prior=PRIOR)
    batch = next(iter(DataLoader(ds, batch_size=4, collate_fn=collate)))
    assert batch["points"].shape == (4, 128, 3) and batch["points"].dtype == torch.float32
    assert batch["R"].shape == (4, 3, 3) and batch["scale"].shape == (4,)
    assert batch["class_id"].dtype == torch.int64 and batch["nocs_valid"].dtype == torch.bool
    assert batch["handle_visible"].dtype == torch.bool and batch["prior"].shape == (4, 1024, 3)
    assert batch["frame"][0] == "CAMERA/train/00000/0000"


def test_mixed_sampler_ratio():
    sampler = MixedSampler([30, 7], ratio=(3, 1), num_samples=400, seed=0)
    idx = np.array(list(sampler))
    assert len(idx) == len(sampler) == 400
    src = (idx >= 30).astype(int)
    per_block = src.reshape(-1, 4).sum(1)
    assert (per_block == 1).all()  # every block of 4: 3 synthetic, 1 real
    assert set(idx[src == 0]) == set(range(30)) and set(idx[src == 1]) == set(range(30, 37))
    # each source is walked without repeats until it is used up
    assert len(set(idx[src == 0][:30])) == 30 and len(set(idx[src == 1][:7])) == 7
    sampler.set_epoch(1)
    assert list(sampler) != idx.tolist()
    with pytest.raises(ValueError, match="ratio"):
        MixedSampler([3, 4], ratio=(3,))



def test_mixed_dataset_over_pose_datasets(tree):
    syn = PoseDataset(tree, n_points=32, prior=PRIOR)
    real = PoseDataset(tree, n_points=32, prior=PRIOR, seed=9)
    concat, sampler = mixed_dataset([syn, real], ratio=(3, 1), num_samples=8)
    assert len(concat) == 8
    batch = next(iter(DataLoader(concat, batch_size=8, sampler=sampler, collate_fn=collate)))
    assert batch["points"].shape == (8, 32, 3)


@needs_nocs_fixture
def test_public_fixture_layout(tmp_path):
    """The shared fixture as a CAMERA val frame: 3-channel depth, SPD label, no meta.json."""
    scene = tmp_path / "CAMERA" / "val" / "00000"
    scene.mkdir(parents=True)
    for suffix in ("color.png", "coord.png", "mask.png", "meta.txt", "label.pkl"):
        shutil.copy(FIXTURE / f"0000_{suffix}", scene / f"0000_{suffix}")
    shutil.copy(FIXTURE / "0000_depth_encoded.png", scene / "0000_depth.png")
    nocs_io.write_list(tmp_path / "CAMERA" / "val_list.txt", ["val/00000/0000"])
    truth = json.loads((FIXTURE / "truth.json").read_text())
    rng = np.random.default_rng(2)
    nocs_io.write_model_points(tmp_path / "obj_models" / "camera_val.pkl", {
        o["model"]: _box_points(np.array(o["nocs_extent"]), 1024, rng) for o in truth["objects"]})
    ds = PoseDataset(tmp_path, "CAMERA", "val", n_points=512, prior=PRIOR)
    assert len(ds) == 2
    for i, o in enumerate(truth["objects"]):
        s = ds[i]
        assert s["nocs_valid"].all()
        assert np.median(_residual(s)) < 0.001 and _residual(s).max() < 0.0025
        np.testing.assert_allclose(s["nocs_size"], o["nocs_extent"], atol=1e-6)  # from the model points
        assert float(s["scale"]) == pytest.approx(o["scale_m"])


def test_bad_input_names_the_file(tree, tmp_path):
    with pytest.raises(ValueError, match="split"):
        PoseDataset(tree, split="training", prior=PRIOR)
    with pytest.raises(ValueError, match="source"):
        PoseDataset(tree, source="REAL275", prior=PRIOR)
    with pytest.raises(ValueError, match="val_list.txt"):
        PoseDataset(_copy(tree, tmp_path / "a"), split="val", prior=PRIOR, intrinsics=K)
    bad = _copy(tree, tmp_path / "b")
    nocs_io.write_model_points(bad / "obj_models" / "camera_val.pkl", {})
    shutil.copy(bad / "CAMERA" / "train_list.txt", bad / "CAMERA" / "val_list.txt")
    (bad / "CAMERA" / "train" / "00000" / "0001_label.pkl").write_bytes(b"\x80\x03broken")
    with pytest.raises(ValueError, match="0001_label.pkl.*corrupt"):
        PoseDataset(bad, split="train", prior=PRIOR)
    with pytest.raises(ValueError, match="cam-0.*camera_val.pkl"):
        PoseDataset(bad, split="val", prior=PRIOR)  # frame 0 is read first: its model is missing
    (bad / "obj_models" / "camera_train.pkl").unlink()
    with pytest.raises(ValueError, match="camera_train.pkl"):
        PoseDataset(bad, split="train", prior=PRIOR)
    (bad / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="meta.json"):
        PoseDataset(bad, split="train", prior=PRIOR)


def _copy(tree, dst):
    shutil.copytree(tree, dst)
    return dst
