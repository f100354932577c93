"""Tests for scripts/prepare_nocs.py on frames in the raw public NOCS layout.

The frame is the shared fixture (``shared/fixtures/nocs_camera_frame`` beside the repository, made
independently of the project: a can and a camera at the poses of truth.json; the tests skip without
it, see shared_data.py); the models are written here as a cylinder and a box with the fixture's
NOCS extents.
"""
import dataclasses
import importlib.util
import json
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from simdata import nocs_io
from simdata.camera import CAMERA25_K
from shared_data import NOCS_FIXTURE, needs_nocs_fixture

FIXTURE = NOCS_FIXTURE
pytestmark = needs_nocs_fixture  # every test prepares the fixture frame
SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "prepare_nocs.py"

spec = importlib.util.spec_from_file_location("prepare_nocs", SCRIPT)
prep = importlib.util.module_from_spec(spec)
sys.modules["prepare_nocs"] = prep  # dataclasses look their module up while the script loads
spec.loader.exec_module(prep)

CAN_SYNSET, CAMERA_SYNSET, MUG_SYNSET = "02946921", "02942699", "03797390"


@pytest.fixture(scope="module")
def truth():
    return json.loads((FIXTURE / "truth.json").read_text())


def _to_y_up(mesh):
    # trimesh's cylinder axis is z; NOCS up is y.
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    return mesh


def _nocs_models(truth):
    can_ext, cam_ext = (np.array(o["nocs_extent"]) for o in truth["objects"])
    can = _to_y_up(trimesh.creation.cylinder(radius=can_ext[0] / 2, height=can_ext[1], sections=96))
    cam = trimesh.creation.box(extents=cam_ext)
    # A mug: body cylinder (r 0.15, h 0.4) on the y axis, a handle box toward +x, then NOCS-normalised.
    body = _to_y_up(trimesh.creation.cylinder(radius=0.15, height=0.4, sections=96))
    handle = trimesh.creation.box(extents=(0.12, 0.2, 0.04))
    handle.apply_translation((0.21, 0.0, 0.05))  # off-centre in z: shows whether the z-flip is undone
    mug = trimesh.util.concatenate([body, handle])
    lo, hi = mug.bounds
    mug.apply_translation(-(lo + hi) / 2)
    mug.apply_scale(1.0 / np.linalg.norm(hi - lo))
    return {"fixture_can": can, "fixture_camera": cam, "fixture_mug": mug}


def _write_obj(path: Path, mesh, z_flip: bool, scale: float = 1.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    m = mesh.copy()
    m.apply_scale(scale)
    if z_flip:
        m.vertices = m.vertices * np.array([1.0, 1.0, -1.0])
    m.export(path, file_type="obj")


def _copy_frame(dst_prefix: Path, meta_text: str | None = None, encoded_depth=False, skip=()):
    dst_prefix.parent.mkdir(parents=True, exist_ok=True)
    for suffix in ("color.png", "coord.png", "mask.png", "depth.png", "meta.txt"):
        if suffix in skip:
            continue
        src = FIXTURE / f"0000_{suffix}"
        if suffix == "depth.png" and encoded_depth:
            src = FIXTURE / "0000_depth_encoded.png"
        shutil.copy(src, f"{dst_prefix}_{suffix}")
    if meta_text is not None:
        Path(f"{dst_prefix}_meta.txt").write_text(meta_text)


@pytest.fixture
def raw_root(tmp_path, truth):
    root = tmp_path / "data"
    models = _nocs_models(truth)
    cam = root / "camera"  # the lower-case folder names of NOCS's own README
    _copy_frame(cam / "train" / "00000" / "0000")
    _copy_frame(cam / "train" / "00001" / "0000", meta_text=f"1 6 {MUG_SYNSET} fixture_mug\n2 3 {CAMERA_SYNSET} fixture_camera\n")
    _copy_frame(cam / "train" / "00002" / "0000", skip=("depth.png",))  # incomplete frame
    _copy_frame(cam / "val" / "00000" / "0000", encoded_depth=True)
    for subset in ("train", "val"):
        _write_obj(root / "obj_models" / subset / CAN_SYNSET / "fixture_can" / "model.obj", models["fixture_can"], True)
        _write_obj(root / "obj_models" / subset / CAMERA_SYNSET / "fixture_camera" / "model.obj", models["fixture_camera"], True)
    _write_obj(root / "obj_models" / "train" / MUG_SYNSET / "fixture_mug" / "model.obj", models["fixture_mug"], True)
    # REAL: metric models (scale x NOCS), extents files, NOCS-style gts for the test split.
    real = root / "Real"
    real_meta = "1 4 can_fixture_norm\n2 3 camera_fixture_norm\n"
    _copy_frame(real / "test" / "scene_1" / "0000", meta_text=real_meta)
    _copy_frame(real / "train" / "scene_1" / "0000", meta_text=real_meta)
    for subset in ("real_train", "real_test"):
        for name, key, obj in (("can_fixture_norm", "fixture_can", truth["objects"][0]),
                               ("camera_fixture_norm", "fixture_camera", truth["objects"][1])):
            path = root / "obj_models" / subset / f"{name}.obj"
            _write_obj(path, models[key], False, scale=obj["scale_m"])
            np.savetxt(path.with_suffix(".txt"), np.array(obj["nocs_extent"]) * obj["scale_m"])
    return root


def _truth_srt(obj):
    srt = np.eye(4)
    srt[:3, :3] = obj["scale_m"] * np.array(obj["R"])
    srt[:3, 3] = obj["t_m"]
    return srt


def _rot_err_deg(r1, r2):
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(r1) @ np.asarray(r2).T) - 1) / 2, -1, 1))))


def _assert_pose(label, k, s, R, t):
    assert _rot_err_deg(label["rotations"][k], R) < 1.0
    assert np.linalg.norm(label["translations"][k] - np.asarray(t)) < 0.005
    assert label["scales"][k] == pytest.approx(s, rel=0.01)


def test_camera_train_labels_match_truth(raw_root, truth):
    report = prep.prepare(raw_root, ["camera_train"], seed=0, log=lambda *a: None)
    cam = raw_root / "camera"
    assert nocs_io.read_list(cam / "train_list.txt") == ["train/00000/0000", "train/00001/0000"]
    assert report["camera_train"]["skipped"].keys() == {"train/00002/0000"}
    assert "depth.png" in report["camera_train"]["skipped"]["train/00002/0000"]

    label = nocs_io.read_label(cam / "train" / "00000" / "0000_label.pkl")
    assert label["class_ids"] == [4, 3] and label["instance_ids"] == [1, 2]
    assert label["model_list"] == ["fixture_can", "fixture_camera"]
    assert label["scales"].dtype == np.float32 and label["rotations"].shape == (2, 3, 3)
    assert "size" not in label and "handle_visibility" not in label  # SPD's train labels
    fixture_label = pickle.loads((FIXTURE / "0000_label.pkl").read_bytes())
    np.testing.assert_array_equal(label["bboxes"], np.asarray(fixture_label["bboxes"]))
    for k, obj in enumerate(truth["objects"]):
        _assert_pose(label, k, obj["scale_m"], obj["R"], obj["t_m"])

    # Model pickle: 1024 points, z-flip undone (the stored OBJs are flipped), NOCS extents kept.
    models = nocs_io.read_model_points(raw_root / "obj_models" / "camera_train.pkl")
    assert set(models) == {"fixture_can", "fixture_camera", "fixture_mug"}
    for obj in truth["objects"]:
        pts = models[obj["model"]]
        assert pts.shape == (1024, 3)
        np.testing.assert_allclose(pts.max(0) - pts.min(0), obj["nocs_extent"], rtol=0.02)
    # Mug: SPD's re-centring (independent: body axis at the handle-free side) and re-labelling.
    mug_meta = nocs_io.read_mug_meta(raw_root / "obj_models" / "mug_meta.pkl")
    T0, s0 = mug_meta["fixture_mug"]
    diag = np.linalg.norm([0.42, 0.4, 0.3])
    np.testing.assert_allclose(T0, [0.06 / diag, 0, 0], atol=0.005)
    assert s0 == pytest.approx(1 / np.linalg.norm(2 * np.array([0.27, 0.2, 0.15]) / diag), rel=0.02)
    mug_pts = models["fixture_mug"]
    assert np.linalg.norm(2 * np.abs(mug_pts).max(0)) == pytest.approx(1.0, abs=1e-9)
    assert mug_pts[:, 0].max() > -mug_pts[:, 0].min() + 0.1  # handle toward +x
    on_handle = mug_pts[:, 0] > 0.15 / diag * s0 + 0.02
    assert on_handle.sum() > 10 and np.all(mug_pts[on_handle, 2] > 0)  # z-flip of the stored OBJ undone

    mug_label = nocs_io.read_label(cam / "train" / "00001" / "0000_label.pkl")
    assert mug_label["class_ids"] == [6, 3]
    can = truth["objects"][0]
    R = np.array(can["R"])
    _assert_pose(mug_label, 0, can["scale_m"] / s0, R, np.array(can["t_m"]) - can["scale_m"] * R @ T0)
    _assert_pose(mug_label, 1, truth["objects"][1]["scale_m"], truth["objects"][1]["R"], truth["objects"][1]["t_m"])


def test_camera_val_and_real_test_labels(raw_root, truth):
    # NOCS gts for the REAL test frame: exact poses, handle visibility 0 for the camera.
    gts = {
        "gt_class_ids": np.array([4, 3]),
        "gt_bboxes": np.asarray(pickle.loads((FIXTURE / "0000_label.pkl").read_bytes())["bboxes"]) + np.array([1, 0, 0, 1]),
        "gt_RTs": np.stack([_truth_srt(o) for o in truth["objects"]]),
        "gt_handle_visibility": np.array([1, 0]),
    }
    gts_path = raw_root / "gts" / "real_test" / "results_real_test_scene_1_0000.pkl"
    gts_path.parent.mkdir(parents=True)
    gts_path.write_bytes(pickle.dumps(gts))
    prep.prepare(raw_root, ["camera_val", "real_test"], seed=1, log=lambda *a: None)

    val = nocs_io.read_label(raw_root / "camera" / "val" / "00000" / "0000_label.pkl")  # 3-channel depth
    assert isinstance(val["class_ids"], np.ndarray) and val["class_ids"].tolist() == [4, 3]
    np.testing.assert_array_equal(val["handle_visibility"], [1, 1])
    models = nocs_io.read_model_points(raw_root / "obj_models" / "camera_val.pkl")
    for k, obj in enumerate(truth["objects"]):
        _assert_pose(val, k, obj["scale_m"], obj["R"], obj["t_m"])
        np.testing.assert_allclose(val["size"][k], 2 * np.abs(models[obj["model"]]).max(0))
        np.testing.assert_allclose(val["size"][k], obj["nocs_extent"], rtol=0.02)
        np.testing.assert_allclose(val["poses"][k], _truth_srt(obj), atol=0.005)

    real = nocs_io.read_label(raw_root / "Real" / "test" / "scene_1" / "0000_label.pkl")
    assert nocs_io.read_list(raw_root / "Real" / "test_list.txt") == ["test/scene_1/0000"]
    np.testing.assert_array_equal(real["handle_visibility"], [1, 0])
    for k, obj in enumerate(truth["objects"]):
        # Copied from the gts (the fixture's CAMERA intrinsics would bias an alignment with REAL's).
        np.testing.assert_allclose(real["rotations"][k], obj["R"], atol=1e-6)
        np.testing.assert_allclose(real["translations"][k], obj["t_m"], atol=1e-6)
        assert real["scales"][k] == pytest.approx(obj["scale_m"], rel=1e-6)
    real_models = nocs_io.read_model_points(raw_root / "obj_models" / "real_test.pkl")
    np.testing.assert_allclose(real["size"][0], 2 * np.abs(real_models["can_fixture_norm"]).max(0))
    assert np.linalg.norm(real["size"][1]) == pytest.approx(1.0, rel=0.02)  # metric model / extent norm


def test_real_train_by_alignment(raw_root, truth, monkeypatch):
    # The fixture was rendered with CAMERA intrinsics; give the REAL split those to check the pose.
    monkeypatch.setitem(prep.SUBSETS, "real_train", dataclasses.replace(prep.SUBSETS["real_train"], K=CAMERA25_K))
    prep.prepare(raw_root, ["real_train"], log=lambda *a: None)
    label = nocs_io.read_label(raw_root / "Real" / "train" / "scene_1" / "0000_label.pkl")
    assert label["model_list"] == ["can_fixture_norm", "camera_fixture_norm"]
    for k, obj in enumerate(truth["objects"]):
        _assert_pose(label, k, obj["scale_m"], obj["R"], obj["t_m"])


def test_deterministic(raw_root):
    prep.prepare(raw_root, ["camera_train"], seed=3, log=lambda *a: None)
    a = (raw_root / "obj_models" / "camera_train.pkl").read_bytes()
    la = (raw_root / "camera" / "train" / "00000" / "0000_label.pkl").read_bytes()
    prep.prepare(raw_root, ["camera_train"], seed=3, log=lambda *a: None)
    assert (raw_root / "obj_models" / "camera_train.pkl").read_bytes() == a
    assert (raw_root / "camera" / "train" / "00000" / "0000_label.pkl").read_bytes() == la


def test_bad_input_names_the_path(raw_root, tmp_path, capsys):
    # A mug labelled without mug_meta (models not built).
    with pytest.raises(ValueError, match="mug_meta"):
        prep.prepare(raw_root, ["camera_train"], strict=True, build_model_pickles=False, log=lambda *a: None)
    missing = tmp_path / "nowhere"
    assert prep.main(["--data-root", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err
    with pytest.raises(ValueError, match="Real"):
        prep.prepare(tmp_path, ["real_test"])  # root exists, no Real/ folder
    # --strict: the incomplete frame is an error naming the missing file.
    with pytest.raises(ValueError, match=r"00002/0000_depth\.png"):
        prep.prepare(raw_root, ["camera_train"], strict=True, log=lambda *a: None)
    # A model folder without its OBJ.
    obj = raw_root / "obj_models" / "val" / CAN_SYNSET / "fixture_can" / "model.obj"
    obj.unlink()
    with pytest.raises(ValueError, match=str(obj)):
        prep.prepare(raw_root, ["camera_val"], log=lambda *a: None)
    # REAL model without its extents file.
    txt = raw_root / "obj_models" / "real_test" / "can_fixture_norm.txt"
    txt.unlink()
    with pytest.raises(ValueError, match=str(txt)):
        prep.prepare(raw_root, ["real_test"], log=lambda *a: None)
