"""scripts/predict.py on the RGB-D frame shipped in tests/data/rgbd_frame (a 160x120 simdata test
frame: a can, a bowl and a camera, with its ground truth in truth.json): poses.json in the camera
frame, the overlay, poses.pkl in the results interchange; the mask folder / .npy depth / class id
forms give the same poses; a one-pixel mask is kept without a pose; segment mode."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from ssp_pose.results_io import load_results
from _scripts import load_script, write_tiny_detector  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests" / "data" / "rgbd_frame"
CLASSES = ["can", "bowl", "camera"]
TRUTH = json.loads((FRAME / "truth.json").read_text())


predict_script = load_script("predict")


def run_predict(out: Path, **overrides) -> int:
    args = {"--rgb": FRAME / "color.png", "--depth": FRAME / "depth.png",
            "--intrinsics": FRAME / "intrinsics.json", "--masks": FRAME / "mask.png",
            "--classes": ",".join(CLASSES), "--out": out, **overrides}
    argv = []
    for k, v in args.items():
        if v is None:
            continue
        argv += [k] + ([str(x) for x in v] if isinstance(v, (list, tuple)) else [str(v)])
    return predict_script.main(argv)


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("predict")
    assert run_predict(out) == 0
    return out, json.loads((out / "poses.json").read_text())


def test_poses_json_names_the_frame_and_lists_instances_in_id_order(default_run):
    _, doc = default_run
    assert doc["frame"].startswith("camera_opencv") and "z forward" in doc["frame"]
    inst = doc["instances"]
    assert [i["instance_id"] for i in inst] == [1, 2, 3]
    assert [i["class"] for i in inst] == CLASSES
    assert [i["class_id"] for i in inst] == [4, 2, 3]
    for rec in inst:
        assert set(rec) >= {"instance_id", "class", "R", "t_m", "size_m", "score", "T_cam_obj"}
        R, T = np.array(rec["R"]), np.array(rec["T_cam_obj"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(T[:3, :3], R)
        np.testing.assert_allclose(T[:3, 3], rec["t_m"])
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        assert rec["valid"] and rec["score"] == 1.0
        assert all(s > 0 for s in rec["size_m"])


def test_poses_lie_on_the_objects(default_run):
    """Against the frame's ground truth: the shipped model puts every box centre within 4 cm and
    every extent within a factor 1.6 (it was measured at 0.3-1.1 cm on this frame)."""
    _, doc = default_run
    for rec, gt in zip(doc["instances"], TRUTH["objects"]):
        assert gt["instance_id"] == rec["instance_id"] and gt["class"] == rec["class"]
        assert np.linalg.norm(np.subtract(rec["t_m"], gt["t_m"])) < 0.04
        ratio = np.array(rec["size_m"]) / np.array(gt["size_m"])
        assert np.all((ratio > 1 / 1.6) & (ratio < 1.6)), (rec["class"], ratio)


def test_t_is_inside_the_back_projected_mask(default_run):
    """Independent of the network: the predicted centre projects into its instance's 2D box."""
    _, doc = default_run
    K = predict_script.parse_intrinsics(str(FRAME / "intrinsics.json"))
    mask = cv2.imread(str(FRAME / "mask.png"), cv2.IMREAD_UNCHANGED)
    for rec in doc["instances"]:
        u, v, z = K @ np.array(rec["t_m"])
        rows, cols = np.nonzero(mask == rec["instance_id"])
        assert cols.min() - 3 <= u / z <= cols.max() + 3 and rows.min() - 3 <= v / z <= rows.max() + 3


def test_pickle_is_the_results_interchange_of_the_json(default_run):
    out, doc = default_run
    (r,) = load_results(out / "poses.pkl")
    assert len(r["gt_class_ids"]) == 0
    np.testing.assert_array_equal(r["pred_class_ids"], [4, 2, 3])
    np.testing.assert_array_equal(r["pred_scores"], [1, 1, 1])
    for k, rec in enumerate(doc["instances"]):
        size = np.array(rec["size_m"])
        s = np.linalg.norm(size)
        np.testing.assert_allclose(r["pred_RTs"][k][:3, :3], s * np.array(rec["R"]), atol=1e-9)
        np.testing.assert_allclose(r["pred_RTs"][k][:3, 3], rec["t_m"], atol=1e-9)
        np.testing.assert_allclose(r["pred_scales"][k] * s, size, atol=1e-9)
        assert r["pred_bboxes"][k].tolist() == rec["bbox"]


def test_overlay_draws_on_the_colour_image(default_run):
    out, _ = default_run
    overlay = cv2.imread(str(out / "overlay.png"))
    rgb = cv2.imread(str(FRAME / "color.png"))
    assert overlay.shape == rgb.shape
    changed = np.any(overlay != rgb, axis=2)
    assert 0.01 < changed.mean() < 0.5
    # predicted boxes are drawn in pure red (BGR 0, 0, 255) on their top faces
    assert np.any((overlay[:, :, 2] == 255) & (overlay[:, :, 1] == 0) & (overlay[:, :, 0] == 0))


def test_mask_folder_npy_depth_and_class_ids_give_the_same_poses(default_run, tmp_path):
    _, doc = default_run
    mask = cv2.imread(str(FRAME / "mask.png"), cv2.IMREAD_UNCHANGED)
    folder = tmp_path / "masks"
    folder.mkdir()
    # natural order: obj_2 < obj_10 < obj_11 (instances 1, 2, 3)
    for inst_id, name in ((1, "obj_2.png"), (2, "obj_10.png"), (3, "obj_11.png")):
        cv2.imwrite(str(folder / name), np.where(mask == inst_id, 255, 0).astype(np.uint8))
    depth_m = cv2.imread(str(FRAME / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    depth_m[depth_m == 0] = np.nan  # NaN = no depth, as many RGB-D drivers write it
    np.save(tmp_path / "depth.npy", depth_m)
    out = tmp_path / "out"
    assert run_predict(out, **{"--masks": folder, "--depth": tmp_path / "depth.npy",
                               "--classes": ["4", "2", "3"], "--intrinsics": "144.375,144.375,79.5,59.5"}) == 0
    doc2 = json.loads((out / "poses.json").read_text())
    assert [r["mask"] for r in doc2["instances"]] == [str(folder / n) for n in ("obj_2.png", "obj_10.png", "obj_11.png")]
    for a, b in zip(doc["instances"], doc2["instances"]):
        assert a["class"] == b["class"]
        np.testing.assert_allclose(a["T_cam_obj"], b["T_cam_obj"], atol=1e-6)
        np.testing.assert_allclose(a["size_m"], b["size_m"], atol=1e-6)


def test_a_one_pixel_mask_is_kept_without_a_pose(tmp_path):
    mask = cv2.imread(str(FRAME / "mask.png"), cv2.IMREAD_UNCHANGED)
    rows, cols = np.nonzero(mask == 2)
    mask = mask.copy()
    mask[mask == 2] = 255
    mask[rows[0], cols[0]] = 2  # one pixel left of the bowl
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    with pytest.warns(UserWarning, match="instance 2 .*fewer than"):
        assert run_predict(tmp_path / "out", **{"--masks": tmp_path / "mask.png"}) == 0
    inst = json.loads((tmp_path / "out" / "poses.json").read_text())["instances"]
    assert [r["valid"] for r in inst] == [True, False, True]
    assert inst[1]["score"] == 0 and inst[1]["R"] is None and inst[1]["T_cam_obj"] is None
    (r,) = load_results(tmp_path / "out" / "poses.pkl")
    assert r["pred_scores"].tolist() == [1, 0, 1]  # the interchange keeps one row per detection


def test_help_shows_a_complete_example():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "predict.py"), "--help"],
                          capture_output=True, text=True, check=True)
    example = [line for line in proc.stdout.splitlines() if "scripts/predict.py --rgb" in line]
    assert example, proc.stdout
    for flag in ("--depth", "--intrinsics", "--masks", "--classes", "--out"):
        assert flag in proc.stdout


def test_segment_mode_picks_the_segment_under_each_point(default_run, tmp_path):
    segment = pytest.importorskip("ssp_pose.detect", reason="ssp_pose.detect (the tabletop "
                                  "segmenter) is not in this version")
    K = predict_script.parse_intrinsics(str(FRAME / "intrinsics.json"))
    depth = cv2.imread(str(FRAME / "depth.png"), cv2.IMREAD_UNCHANGED)
    labels = segment.segment_tabletop(depth.astype(np.float64) / 1000.0, K)
    mask = cv2.imread(str(FRAME / "mask.png"), cv2.IMREAD_UNCHANGED)
    points = []
    for inst_id in (1, 2, 3):  # the mask pixel farthest inside each object
        dist = cv2.distanceTransform((mask == inst_id).astype(np.uint8), cv2.DIST_L2, 3)
        v, u = np.unravel_index(np.argmax(dist), dist.shape)
        points.append(f"{u},{v}")
        seg = np.asarray(segment.mask_at_pixel(labels, (int(u), int(v))), bool)
        inter = (seg & (mask == inst_id)).sum()
        assert inter / seg.sum() > 0.5  # the segmenter finds (mostly) that object
    out = tmp_path / "out"
    assert run_predict(out, **{"--masks": "segment", "--points": points}) == 0
    inst = json.loads((out / "poses.json").read_text())["instances"]
    assert [r["class"] for r in inst] == CLASSES
    for a, b in zip(default_run[1]["instances"], inst):
        assert np.linalg.norm(np.subtract(a["t_m"], b["t_m"])) < 0.03


def test_inference_options_reach_the_predictor_and_poses_json(default_run, tmp_path):
    _, doc = default_run
    assert doc["rotation_search"] is True and doc["resamples"] == 1  # the Predictor's defaults
    out = tmp_path / "r3"
    assert run_predict(out, **{"--resamples": 3}) == 0
    doc3 = json.loads((out / "poses.json").read_text())
    assert doc3["rotation_search"] is True and doc3["resamples"] == 3
    moved = [not np.allclose(a["T_cam_obj"], b["T_cam_obj"], atol=1e-6)
             for a, b in zip(doc["instances"], doc3["instances"])]
    assert any(moved)  # three draws averaged are not the single draw
    for rec in doc3["instances"]:
        R = np.array(rec["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert run_predict(tmp_path / "bad", **{"--resamples": 0}) == 2
    assert not (tmp_path / "bad").exists()  # refused before anything is read or written
    assert run_predict(tmp_path / "rs", **{"--rotation-search": []}) == 0
    assert json.loads((tmp_path / "rs" / "poses.json").read_text())["rotation_search"] is True
    assert run_predict(tmp_path / "no_rs", **{"--no-rotation-search": []}) == 0
    assert json.loads((tmp_path / "no_rs" / "poses.json").read_text())["rotation_search"] is False


def test_refine_icp_writes_the_refine_field_and_keeps_poses_on_the_objects(default_run, tmp_path):
    """--refine icp: each valid instance says whether a table plane was under it and what the fit
    did, with the network's pose as ``initial``; --refine none has no such field."""
    out = tmp_path / "icp"
    assert run_predict(out, **{"--refine": "icp"}) == 0
    doc = json.loads((out / "poses.json").read_text())
    assert doc["refine"] == "icp"
    none = tmp_path / "none"
    assert run_predict(none, **{"--refine": "none"}) == 0
    assert all("refine" not in rec for rec in json.loads((none / "poses.json").read_text())["instances"])
    for rec, truth in zip(doc["instances"], TRUTH["objects"]):
        info = rec["refine"]
        assert isinstance(info["plane"], bool) and isinstance(info["accepted"], bool)
        assert set(info["initial"]) == {"R", "t", "size"}
        # the trust region: the refined pose is within 5 degrees and 2 cm of the network's
        R0, R1 = np.array(info["initial"]["R"]), np.array(rec["R"])
        angle = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1)))
        assert info["hypothesis"] != "none" or angle <= 5.0 + 1e-6
        assert info["hypothesis"] != "none" or np.linalg.norm(np.subtract(rec["t_m"], info["initial"]["t"])) <= 0.02 + 1e-9
    with pytest.raises(SystemExit) as bad:
        run_predict(tmp_path / "bad", **{"--refine": "magic"})
    assert bad.value.code == 2 and not (tmp_path / "bad").exists()


@pytest.mark.parametrize("make, needle", [
    ("colour", "is it a colour image"),  # a colour PNG given as depth: CAMERA's 3-channel decoding, tens of m
    ("metres", "outside 0.05-20 m"),  # depth in whole metres in a uint16 PNG
])
def test_depth_png_in_other_units_is_refused(tmp_path, capsys, make, needle):
    if make == "colour":
        depth = FRAME / "color.png"
    else:
        mm = cv2.imread(str(FRAME / "depth.png"), cv2.IMREAD_UNCHANGED)
        depth = tmp_path / "depth_m.png"
        cv2.imwrite(str(depth), np.rint(mm.astype(np.float64) / 1000.0).astype(np.uint16))
    assert run_predict(tmp_path / "out", **{"--depth": depth}) == 2
    err = capsys.readouterr().err
    assert "--depth" in err and needle in err and err.count("\n") == 1, err


def test_detect_mode_is_the_default_without_masks(tmp_path):
    """No --masks, no --classes: the detector names and masks the objects (a tiny detector that
    calls everything a can); --classes keeps those classes only; the overlay shows the masks."""
    detector = write_tiny_detector(tmp_path / "det.pt", class_id=4)
    out = tmp_path / "out"
    assert run_predict(out, **{"--masks": None, "--classes": None, "--detector": detector}) == 0
    doc = json.loads((out / "poses.json").read_text())
    inst = doc["instances"]
    assert len(inst) >= 2 and doc["inputs"]["masks"] == "detect"
    assert [r["instance_id"] for r in inst] == list(range(1, len(inst) + 1))
    assert {r["class"] for r in inst} == {"can"} and all(r["mask"] == "detected" for r in inst)
    scores = [r["score"] for r in inst if r["valid"]]
    assert scores and all(0 < s <= 1 for s in scores)
    overlay = cv2.imread(str(out / "overlay.png"))
    rgb = cv2.imread(str(FRAME / "color.png"))
    assert overlay.shape == rgb.shape and np.abs(overlay.astype(int) - rgb).mean() > 1  # tinted masks
    kept = tmp_path / "kept"
    with pytest.warns(UserWarning, match="no object"):
        assert run_predict(kept, **{"--masks": None, "--classes": "bowl", "--detector": detector}) == 0
    assert json.loads((kept / "poses.json").read_text())["instances"] == []
    assert run_predict(tmp_path / "bad", **{"--masks": None, "--classes": "spoon", "--detector": detector}) == 2
