"""simdata.nocs_io: the public NOCS file layout, checked against the shared fixture and the public
readers' own parsing rules (NOCS dataset.py, SPD lib/utils.py load_depth / load_obj)."""
import json
import os
import pickle

import cv2
import numpy as np
import pytest
import trimesh

from simdata import nocs_io
from simdata.camera import backproject_pixels
from shared_data import NOCS_FIXTURE, needs_nocs_fixture

FIXTURE = NOCS_FIXTURE
FIX = str(FIXTURE / "0000")


def umeyama(src, dst):
    """Similarity transform dst ~ s R src + t (Umeyama 1991), independent of the code under test."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (a ** 2).sum(1).mean()
    return s, R, mu_d - s * R @ mu_s


# ----------------------------------------------------------------------------- shared fixture

@pytest.fixture(scope="module")
def truth():
    return json.loads((FIXTURE / "truth.json").read_text())


def _fixture_points(truth, obj):
    K = np.array([[truth["intrinsics"]["fx"], 0, truth["intrinsics"]["cx"]],
                  [0, truth["intrinsics"]["fy"], truth["intrinsics"]["cy"]], [0, 0, 1]])
    depth = nocs_io.read_depth(FIX + "_depth.png")
    mask = nocs_io.read_mask(FIX + "_mask.png")
    coord = nocs_io.read_coord(FIX + "_coord.png")
    v, u = np.nonzero((mask == obj["instance_id"]) & (depth > 0))
    return backproject_pixels(u, v, depth[v, u] / 1000.0, K), coord[v, u] - 0.5, (mask == obj["instance_id"])


@needs_nocs_fixture
def test_fixture_depth_encodings_agree():
    plain = nocs_io.read_depth(FIX + "_depth.png")
    encoded = nocs_io.read_depth(FIX + "_depth_encoded.png")
    assert plain.dtype == encoded.dtype == np.uint16
    np.testing.assert_array_equal(plain, encoded)
    assert plain.max() > 500


@needs_nocs_fixture
def test_fixture_points_match_pose_to_a_millimetre(truth):
    for obj in truth["objects"]:
        p, c, inst = _fixture_points(truth, obj)
        assert inst.sum() == obj["pixels"]
        q = obj["scale_m"] * c @ np.array(obj["R"]).T + np.array(obj["t_m"])
        err_mm = 1000 * np.linalg.norm(p - q, axis=1)
        assert np.median(err_mm) < 1.0
        assert err_mm.max() < 2.5
        np.testing.assert_allclose(2 * np.abs(c).max(0), obj["nocs_extent"], atol=2.5 / 255)


@needs_nocs_fixture
def test_fixture_poses_recovered(truth):
    for obj in truth["objects"]:
        p, c, _ = _fixture_points(truth, obj)
        s, R, t = umeyama(c, p)
        R_true = np.array(obj["R"])
        angle = np.degrees(np.arccos(np.clip((np.trace(R @ R_true.T) - 1) / 2, -1, 1)))
        assert angle < 0.5
        assert np.linalg.norm(t - obj["t_m"]) < 0.002
        assert abs(s / obj["scale_m"] - 1) < 0.01


@needs_nocs_fixture
def test_fixture_meta_and_label():
    meta = nocs_io.read_meta(FIX + "_meta.txt")
    assert [(m.instance_id, m.class_id, m.model_id) for m in meta] == \
        [(1, 4, "fixture_can"), (2, 3, "fixture_camera")]
    label = nocs_io.read_label(FIX + "_label.pkl")
    assert label["instance_ids"] == [1, 2]


# ----------------------------------------------------------------------------- images

def test_depth_roundtrip_and_camera_encoding(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 5000, size=(12, 16)).astype(np.uint16)
    nocs_io.write_depth(tmp_path / "d.png", depth)
    np.testing.assert_array_equal(nocs_io.read_depth(tmp_path / "d.png"), depth)
    # CAMERA 3-channel: OpenCV array index 1 = high byte, index 2 = low byte; 32001 = no depth.
    depth[0, 0] = 32001
    enc = np.zeros(depth.shape + (3,), np.uint8)
    enc[:, :, 1], enc[:, :, 2] = depth // 256, depth % 256
    cv2.imwrite(str(tmp_path / "e.png"), enc)
    got = nocs_io.read_depth(tmp_path / "e.png")
    expected = depth.copy()
    expected[0, 0] = 0
    np.testing.assert_array_equal(got, expected)
    with pytest.raises(ValueError, match="uint16"):
        nocs_io.write_depth(tmp_path / "bad.png", depth.astype(np.float32))


def test_mask_roundtrip_read_as_public_loaders(tmp_path):
    mask = np.full((10, 12), 255, np.uint8)
    mask[2:5, 3:7], mask[6:9, 1:4] = 1, 2
    nocs_io.write_mask(tmp_path / "m.png", mask)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "m.png"))[:, :, 2], mask)
    np.testing.assert_array_equal(nocs_io.read_mask(tmp_path / "m.png"), mask)


def test_coord_encoding_matches_nocs_reader(tmp_path):
    rng = np.random.default_rng(1)
    nocs = rng.uniform(-0.5, 0.5, size=(20, 24, 3))
    valid = rng.random((20, 24)) < 0.7
    nocs_io.write_coord(tmp_path / "c.png", nocs, valid)
    raw = cv2.imread(str(tmp_path / "c.png"))
    q = np.rint((nocs + 0.5) * 255)
    # The NOCS reader: BGR -> RGB, / 255, z = 1 - z.
    np.testing.assert_array_equal(raw[valid][:, 2], q[valid][:, 0])
    np.testing.assert_array_equal(raw[valid][:, 1], q[valid][:, 1])
    np.testing.assert_array_equal(raw[valid][:, 0], 255 - q[valid][:, 2])
    assert not raw[~valid].any()
    got = nocs_io.read_coord(tmp_path / "c.png")
    assert got.dtype == np.float32
    assert np.abs(got[valid] - 0.5 - nocs[valid]).max() <= 1 / 510 + 1e-6
    np.testing.assert_array_equal(got[~valid], np.broadcast_to([0, 0, 1], got[~valid].shape))
    with pytest.raises(ValueError, match=r"\[-0.5, 0.5\]"):
        nocs_io.write_coord(tmp_path / "x.png", nocs + 0.2, valid)


def test_missing_and_corrupt_images_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="nope.png"):
        nocs_io.read_mask(tmp_path / "nope.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="junk.png"):
        nocs_io.read_depth(tmp_path / "junk.png")


# ----------------------------------------------------------------------------- meta

def test_meta_format_sorted_single_spaces_newlines(tmp_path):
    lines = [nocs_io.MetaLine(2, 0, "02954340", "d1"), nocs_io.MetaLine(1, 6, "03797390", "m1"),
             nocs_io.MetaLine(3, 1, None, "bottle_red_norm")]
    nocs_io.write_meta(tmp_path / "m.txt", lines)
    text = (tmp_path / "m.txt").read_text()
    assert text == "1 6 03797390 m1\n2 0 02954340 d1\n3 1 bottle_red_norm\n"
    # NOCS dataset.py parses with line[:-1].split(' ') and indexes lines by instance id - 1.
    with open(tmp_path / "m.txt") as f:
        parsed = [line[:-1].split(" ") for line in f]
    assert [int(w[0]) for w in parsed] == [1, 2, 3] and parsed[2] == ["3", "1", "bottle_red_norm"]
    assert nocs_io.read_meta(tmp_path / "m.txt") == sorted(lines, key=lambda m: m.instance_id)


@pytest.mark.parametrize("bad, match", [
    ([nocs_io.MetaLine(1, 1, "s", "a"), nocs_io.MetaLine(3, 1, "s", "b")], "1..K"),
    ([nocs_io.MetaLine(1, 1, "s", "a b")], "whitespace"),
    ([nocs_io.MetaLine(1, 9, "s", "a")], "class id"),
])
def test_meta_rejects_bad_lines(tmp_path, bad, match):
    with pytest.raises(ValueError, match=match):
        nocs_io.write_meta(tmp_path / "m.txt", bad)


def test_read_meta_reports_line(tmp_path):
    (tmp_path / "m.txt").write_text("1 2 a b\n2 x\n")
    with pytest.raises(ValueError, match=r"m.txt:2"):
        nocs_io.read_meta(tmp_path / "m.txt")


# ----------------------------------------------------------------------------- label

def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(deg))[0]


def _instances():
    return [
        dict(instance_id=3, class_id=6, model_id="mugA", R=_rot([1, 2, 3], 40), t=[0.1, -0.05, 0.8],
             scale=0.2, nocs_size=[0.8, 0.5, 0.33], handle_visible=False, bbox=[10, 20, 40, 60]),
        dict(instance_id=1, class_id=3, model_id="camA", R=_rot([0, 1, 0], -30), t=[0.0, 0.0, 0.7],
             scale=0.25, nocs_size=[0.4, 0.6, 0.69], handle_visible=True, bbox=[5, 6, 7, 8]),
        dict(instance_id=2, class_id=0, model_id="dist", R=np.eye(3), t=[0, 0, 1], scale=0.1,
             nocs_size=[0.5, 0.5, 0.7], handle_visible=True, bbox=[1, 1, 2, 2]),
    ]


MUG_META = {"mugA": [np.array([0.12, 0.0, -0.01]), 0.85]}


def test_build_label_spd_fields_and_mug_relabel():
    insts = _instances()
    label = nocs_io.build_label(insts, split_is_test=False, mug_meta=MUG_META)
    assert label["instance_ids"] == [1, 3] and label["model_list"] == ["camA", "mugA"]
    assert label["class_ids"] == [3, 6] and isinstance(label["class_ids"], list)
    for key, dtype, shape in [("bboxes", np.int32, (2, 4)), ("scales", np.float32, (2,)),
                              ("rotations", np.float32, (2, 3, 3)), ("translations", np.float32, (2, 3)),
                              ("size", np.float64, (2, 3)), ("poses", np.float32, (2, 4, 4)),
                              ("handle_visibility", np.int64, (2,))]:
        assert label[key].dtype == dtype and label[key].shape == shape, key
    assert label["handle_visibility"].tolist() == [1, 0]
    # The same camera point, in the bbox-centred frame and in SPD's body-centred mug frame.
    mug = insts[0]
    T0, s0 = MUG_META["mugA"]
    c = np.array([[0.3, -0.2, 0.1], [-0.1, 0.25, -0.15]])
    p = mug["scale"] * c @ np.asarray(mug["R"]).T + mug["t"]
    x = s0 * (c + T0)
    p_spd = label["scales"][1] * x @ label["rotations"][1].T.astype(float) + label["translations"][1]
    np.testing.assert_allclose(p_spd, p, atol=1e-6)
    # size: 2 max |x| over the model's box, poses = [sR | t].
    corners = np.array(np.meshgrid(*[[-e / 2, e / 2] for e in mug["nocs_size"]])).reshape(3, -1).T
    np.testing.assert_allclose(label["size"][1], 2 * np.abs(s0 * (corners + T0)).max(0))
    np.testing.assert_allclose(label["size"][0], insts[1]["nocs_size"])
    np.testing.assert_allclose(label["poses"][1][:3, :3], label["scales"][1] * label["rotations"][1], atol=1e-6)
    np.testing.assert_allclose(label["poses"][1][:3, 3], label["translations"][1])
    test_label = nocs_io.build_label(insts, split_is_test=True, mug_meta=MUG_META)
    assert test_label["class_ids"].dtype == np.int64 and test_label["class_ids"].tolist() == [3, 6]
    with pytest.raises(ValueError, match="mugA"):
        nocs_io.build_label(insts, split_is_test=False, mug_meta={})


def test_label_pickle_roundtrip_and_numpy1_loadable(tmp_path):
    label = nocs_io.build_label(_instances(), split_is_test=True, mug_meta=MUG_META)
    nocs_io.write_label(tmp_path / "l.pkl", label)
    data = (tmp_path / "l.pkl").read_bytes()
    assert data[:2] == b"\x80\x03"  # protocol 3, as SPD's cPickle.dump wrote
    assert b"numpy._core" not in data

    class Numpy1Unpickler(pickle.Unpickler):  # NumPy 1.x has no numpy._core
        def find_class(self, module, name):
            assert not module.startswith("numpy._core"), module
            return super().find_class(module, name)

    with open(tmp_path / "l.pkl", "rb") as f:
        loaded = Numpy1Unpickler(f).load()
    back = nocs_io.read_label(tmp_path / "l.pkl")
    for got in (loaded, back):
        assert got.keys() == label.keys()
        for k, v in label.items():
            if isinstance(v, np.ndarray):
                assert got[k].dtype == v.dtype
                np.testing.assert_array_equal(got[k], v)
            else:
                assert got[k] == v


def test_corrupt_or_missing_label_names_file(tmp_path):
    with pytest.raises(ValueError, match="missing_label.pkl"):
        nocs_io.read_label(tmp_path / "missing_label.pkl")
    (tmp_path / "bad_label.pkl").write_bytes(b"\x80\x03garbage")
    with pytest.raises(ValueError, match="bad_label.pkl.*corrupt"):
        nocs_io.read_label(tmp_path / "bad_label.pkl")
    nocs_io.write_pickle(tmp_path / "partial_label.pkl", {"class_ids": [1]})
    with pytest.raises(ValueError, match="partial_label.pkl.*lacks"):
        nocs_io.read_label(tmp_path / "partial_label.pkl")


# ----------------------------------------------------------------------------- frames

H, W = 48, 64


def _record(rng, n_inst=2):
    mask = np.full((H, W), 255, np.uint8)
    meta, insts = [], []
    for i in range(1, n_inst + 1):
        r0, c0 = (i - 1) // 4 * 8, (i - 1) % 4 * 16
        mask[r0:r0 + 8, c0:c0 + 16] = i  # 128 pixels: above SPD's 64
        meta.append(nocs_io.MetaLine(i, 1 + (i % 6), "02876657", f"model{i}"))
        insts.append(dict(instance_id=i, class_id=1 + (i % 6), model_id=f"model{i}", R=np.eye(3),
                          t=[0, 0, 1.0], scale=0.2, nocs_size=[0.5, 0.6, 0.62], handle_visible=True,
                          bbox=nocs_io.mask_bbox(mask, i)))
    mug_meta = {f"model{i}": [np.zeros(3), 1.0] for i in range(1, n_inst + 1)}
    valid = mask != 255
    return nocs_io.FrameRecord(
        color=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        depth_mm=np.where(valid, rng.integers(400, 900, (H, W)), 0).astype(np.uint16),
        depth_clean_mm=rng.integers(400, 900, (H, W)).astype(np.uint16),
        mask=mask, nocs=np.where(valid[..., None], rng.uniform(-0.5, 0.5, (H, W, 3)), 0.0),
        nocs_valid=valid, meta=meta,
        label=nocs_io.build_label(insts, split_is_test=False, mug_meta=mug_meta))


def test_write_frame_reads_back_bit_exact(tmp_path):
    rec = _record(np.random.default_rng(2))
    scene = tmp_path / "train" / "00000"
    nocs_io.write_frame(scene, 3, rec)
    assert nocs_io.frame_complete(scene, 3)
    assert sorted(p.name for p in scene.iterdir()) == sorted(f"0003_{s}" for s in nocs_io.FRAME_SUFFIXES)
    prefix = str(scene / "0003")
    np.testing.assert_array_equal(cv2.imread(prefix + "_color.png")[:, :, ::-1], rec.color)
    np.testing.assert_array_equal(nocs_io.read_depth(prefix + "_depth.png"), rec.depth_mm)
    np.testing.assert_array_equal(nocs_io.read_depth(prefix + "_depth_clean.png"), rec.depth_clean_mm)
    np.testing.assert_array_equal(nocs_io.read_mask(prefix + "_mask.png"), rec.mask)
    np.testing.assert_array_equal(cv2.imread(prefix + "_coord.png"),
                                  nocs_io.encode_coord(rec.nocs, rec.nocs_valid))
    assert nocs_io.read_meta(prefix + "_meta.txt") == rec.meta
    assert (scene / "0003_meta.txt").read_text().endswith("\n")
    back = nocs_io.read_label(prefix + "_label.pkl")
    np.testing.assert_array_equal(back["bboxes"], rec.label["bboxes"])
    assert back["model_list"] == rec.label["model_list"]


@pytest.mark.parametrize("change, match", [
    ("frame10", "0..9"),
    ("no_background", "background"),
    ("nocs_on_background", "nocs_valid"),
    ("bbox", "bbox"),
    ("too_few_depth", ">= 64"),
])
def test_write_frame_enforces_loader_limits(tmp_path, change, match):
    rec = _record(np.random.default_rng(3))
    index = 0
    if change == "frame10":
        index = 10
    elif change == "no_background":
        rec.mask[rec.mask == 255] = 1
    elif change == "nocs_on_background":
        rec.nocs_valid[-1, -1] = True
    elif change == "bbox":
        rec.label["bboxes"][0, 0] += 1
    elif change == "too_few_depth":
        rec.depth_mm[rec.mask == 1] = 0
    with pytest.raises(ValueError, match=match):
        nocs_io.write_frame(tmp_path, index, rec)
    assert not any(tmp_path.iterdir())


def test_write_frame_rejects_more_than_18_instances(tmp_path):
    rec = _record(np.random.default_rng(4), n_inst=18)
    nocs_io.write_frame(tmp_path, 0, rec)  # 18 instances + background = 19 distinct values: allowed
    rec.meta.append(nocs_io.MetaLine(19, 1, "02876657", "model19"))
    with pytest.raises(ValueError, match="at most 18"):
        nocs_io.write_frame(tmp_path, 1, rec)


def test_killed_write_leaves_detectable_partial_frame(tmp_path, monkeypatch):
    rec = _record(np.random.default_rng(5))
    nocs_io.write_frame(tmp_path, 0, rec)
    nocs_io.write_frame(tmp_path, 1, rec)
    real_replace, calls = os.replace, []

    def dying_replace(src, dst):
        if len(calls) == 3:
            raise KeyboardInterrupt  # the process is killed half-way through the renames
        calls.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(nocs_io.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        nocs_io.write_frame(tmp_path, 1, rec)  # overwrite of a complete frame, interrupted
    with pytest.raises(KeyboardInterrupt):
        calls.clear()
        nocs_io.write_frame(tmp_path, 2, rec)
    monkeypatch.undo()
    (tmp_path / ".0004_color.png.abc.tmp").write_bytes(b"x")  # stray temp of a kill before rename
    assert nocs_io.frame_complete(tmp_path, 0)
    assert not nocs_io.frame_complete(tmp_path, 1) and not nocs_io.frame_complete(tmp_path, 2)
    assert nocs_io.remove_partial_frames(tmp_path) == [1, 2, 4]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"0000_{s}" for s in nocs_io.FRAME_SUFFIXES)


# ----------------------------------------------------------------------------- dataset-level files

def _spd_load_obj(path):
    """SPD lib/utils.py load_obj, re-stated: 'v ' lines split on single spaces, 'f' lines."""
    vertices, faces = [], []
    with open(path) as f:
        for line in f:
            if line[:2] == "v ":
                vertices.append([float(x) for x in line[2:].strip().split(" ")])
            elif line[0] == "f":
                faces.append([int(i.split("/")[0]) - 1 for i in line[1:].replace("//", "/").strip().split(" ")])
    return np.asarray(vertices), np.asarray(faces)


def test_write_model_obj_z_flipped_and_bbox(tmp_path):
    box = trimesh.creation.box(extents=[0.3, 0.8, 0.52])
    box.vertices /= np.linalg.norm(box.extents)
    folder = nocs_io.write_model(tmp_path, "train", "02942699", "camX", box)
    assert folder == tmp_path / "obj_models" / "train" / "02942699" / "camX"
    v, f = _spd_load_obj(folder / "model.obj")
    v_nocs = v * np.array([1.0, 1.0, -1.0])  # what SPD does on loading
    np.testing.assert_allclose(v_nocs, box.vertices, atol=1e-6)
    stored = trimesh.Trimesh(v, f, process=False)  # the OBJ is a proper mesh in its own frame
    assert stored.volume == pytest.approx(box.volume) and stored.volume > 0  # normals outward
    np.testing.assert_allclose(stored.face_normals, box.face_normals * [1, 1, -1], atol=1e-6)
    bbox = np.loadtxt(folder / "bbox.txt")
    np.testing.assert_allclose(bbox[0, :] - bbox[1, :], box.extents, atol=1e-6)  # NOCS loader
    off = box.copy()
    off.vertices += 0.1
    with pytest.raises(ValueError, match="bbox-centred"):
        nocs_io.write_model(tmp_path, "train", "02942699", "camY", off)


def test_model_points_mug_meta_and_list(tmp_path):
    rng = np.random.default_rng(6)
    pts = {"a": rng.normal(size=(1024, 3)), "b": rng.normal(size=(1024, 3))}
    nocs_io.write_model_points(tmp_path / "camera_train.pkl", pts)
    back = nocs_io.read_model_points(tmp_path / "camera_train.pkl")
    assert back.keys() == pts.keys() and back["a"].dtype == np.float64
    np.testing.assert_array_equal(back["b"], pts["b"])
    mm = tmp_path / "mug_meta.pkl"
    nocs_io.write_mug_meta(mm, {"m1": [[0.1, 0, 0], 0.9]})
    nocs_io.write_mug_meta(mm, {"m2": [np.array([0.2, 0, 0.01]), 0.8]})
    meta = nocs_io.read_mug_meta(mm)
    assert sorted(meta) == ["m1", "m2"]
    np.testing.assert_array_equal(meta["m1"][0], [0.1, 0, 0])
    assert meta["m2"][1] == pytest.approx(0.8)
    entries = [nocs_io.frame_entry("train", 0, 0), nocs_io.frame_entry("train", 12, 9)]
    assert entries == ["train/00000/0000", "train/00012/0009"]
    nocs_io.write_list(tmp_path / "train_list.txt", entries)
    assert (tmp_path / "train_list.txt").read_text() == "train/00000/0000\ntrain/00012/0009\n"
    assert nocs_io.read_list(tmp_path / "train_list.txt") == entries
    with pytest.raises(ValueError, match="0..9"):
        nocs_io.frame_entry("train", 0, 10)
