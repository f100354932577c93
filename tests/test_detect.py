"""The detector (ssp_pose.detect): its output format, the cavity case (a mug's and a bowl's inside
floor, seen from above, belongs to the object), the class-aware mask AP against a hand-computed
case, and the training command (resumes)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from simdata import categories
from simdata.shapes import generate
from ssp_pose.detect import MIN_HEIGHT_M, Detector, detections_from_probs, mask_at_pixel, segment_tabletop
from ssp_pose.detect_eval import mask_ap
from _scripts import generate_frames, load_script, write_tiny_detector  # noqa: E402

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
TABLE_M = 0.5  # camera height above the table


def _biased_detector(class_id: int, tmp_path) -> Detector:
    """A tiny random classifier that names every region ``class_id`` with IoU ~0.9."""
    return Detector.from_checkpoint(write_tiny_detector(tmp_path / f"det{class_id}.pt", class_id))


def _top_view(category: str, params: dict, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres of a generated ``category`` instance standing upright on a table 0.5 m
    below a camera that looks straight down (a z-buffer of dense surface samples), and the
    object's pixels."""
    shape = generate(category, seed, params=params)
    mesh = shape.mesh.copy()
    mesh.apply_scale(shape.scale_m)
    pts, _ = trimesh.sample.sample_surface(mesh, 400_000, seed=seed)
    pts = np.asarray(pts)
    # camera frame: x right, y down (the object's z), z forward = down (the object's -y)
    cam = np.stack([pts[:, 0], pts[:, 2], TABLE_M - (pts[:, 1] - mesh.bounds[0, 1])], 1)
    u = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    depth = np.full((120, 160), np.inf)
    ok = (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    np.minimum.at(depth, (v[ok], u[ok]), cam[ok, 2])
    obj = np.isfinite(depth)
    obj = ndimage.binary_fill_holes(obj)  # sample gaps inside the silhouette
    depth = np.where(np.isfinite(depth), depth, TABLE_M)
    return depth, obj


@pytest.mark.parametrize("category,params", [
    ("mug", {"base_thickness": 0.003, "height": 0.09, "radius_bottom": 0.04, "radius_top": 0.045}),
    ("bowl", {"foot_height": 0.002, "wall_thickness": 0.002, "radius": 0.07, "height": 0.05}),
])
def test_a_cavity_floor_under_the_table_threshold_belongs_to_the_object(category, params):
    depth, obj = _top_view(category, params)
    ys, xs = np.nonzero(obj)
    centre = (int(round(xs.mean())), int(round(ys.mean())))
    floor_height = TABLE_M - depth[centre[1], centre[0]]
    assert 0 < floor_height < MIN_HEIGHT_M  # the trap: the inside floor looks like the table by height
    labels = segment_tabletop(depth, K)
    assert labels[centre[1], centre[0]] != 0
    mask = mask_at_pixel(labels, centre)  # a user clicking inside the cavity gets the whole object
    iou = (mask & obj).sum() / (mask | obj).sum()
    assert iou > 0.9, iou
    assert len(np.unique(labels)) == 2  # one object, nothing else


def test_detector_output_format(tmp_path):
    depth = np.full((120, 160), 1.0)
    depth[30:60, 20:60] = 0.9
    depth[70:100, 90:140] = 0.85
    rgb = np.full((120, 160, 3), 90, np.uint8)
    rgb[30:60, 20:60] = (200, 30, 30)
    det = _biased_detector(categories.get("can").class_id, tmp_path).detect(rgb, (depth * 1000).astype(np.uint16), K)
    n = len(det["class_ids"])
    assert n == 2
    assert det["masks"].shape == (n, 120, 160) and det["masks"].dtype == bool
    assert det["class_ids"].dtype == np.int64 and set(det["class_ids"]) == {4}
    assert det["scores"].dtype == np.float64 and np.all((det["scores"] > 0) & (det["scores"] <= 1))
    assert np.all(np.diff(det["scores"]) <= 0)  # decreasing score
    assert det["rois"].shape == (n, 4) and det["rois"].dtype == np.int64
    for m, (y1, x1, y2, x2) in zip(det["masks"], det["rois"]):
        ys, xs = np.nonzero(m)
        assert (y1, x1, y2, x2) == (ys.min(), xs.min(), ys.max() + 1, xs.max() + 1)
    boxes = {tuple(r) for r in det["rois"].tolist()}
    assert boxes == {(30, 20, 60, 60), (70, 90, 100, 140)}
    # "not one of the six" is left out
    none = _biased_detector(0, tmp_path).detect(rgb, (depth * 1000).astype(np.uint16), K)
    assert len(none["class_ids"]) == 0 and none["masks"].shape == (0, 120, 160)


def test_a_union_of_two_regions_replaces_them_when_it_scores_higher():
    a, b = np.zeros((1, 20, 20), bool), np.zeros((1, 20, 20), bool)
    a[0, 2:10, 2:10], b[0, 10:18, 2:10] = True, True
    masks, parts = np.concatenate([a, b, a | b]), [(1,), (2,), (1, 2)]
    probs = np.zeros((3, 7))
    probs[:, 6] = [0.6, 0.6, 0.9]  # mug
    probs[:, 0] = 1 - probs[:, 6]
    det = detections_from_probs(masks, probs, np.full(3, 0.9), 0.05, parts)
    assert len(det["scores"]) == 1 and np.array_equal(det["masks"][0], (a | b)[0])
    assert det["scores"][0] == pytest.approx(0.81) and det["class_ids"].tolist() == [6]
    probs[2] = [0.95, 0, 0, 0, 0, 0, 0.05]  # the union is no mug (two objects): the two parts are
    det = detections_from_probs(masks, probs, np.full(3, 0.9), 0.05, parts)
    assert sorted(det["masks"].sum((1, 2)).tolist()) == [64, 64] and det["class_ids"].tolist() == [6, 6]


def _box(y, x, h=10, w=10):
    m = np.zeros((40, 40), bool)
    m[y:y + h, x:x + w] = True
    return m


def test_mask_ap_matches_a_hand_computed_case():
    """Cans: detections TP (IoU 1), FP, TP at IoU 0.6 in score order; mug: one at IoU 0.8.
    COCO's 101-point AP: can AP50 = (51 + 50 * 2/3) / 101, AP75 = 51 / 101; mug 1 at both."""
    a, b, mug = _box(0, 0), _box(20, 20), _box(0, 25)
    b_part = b.copy()
    b_part[26:30] = False  # 60 of b's 100 pixels
    mug_part = mug.copy()
    mug_part[8:10] = False  # 80 of 100
    frames = [
        {"gt_masks": np.stack([a, b]), "gt_class_ids": [4, 4],
         "masks": np.stack([a, _box(0, 28), b_part]), "class_ids": [4, 4, 4], "scores": [0.9, 0.8, 0.7]},
        {"gt_masks": mug[None], "gt_class_ids": [6], "masks": mug_part[None], "class_ids": [6], "scores": [0.5]},
    ]
    doc = mask_ap(frames)
    can50, can75 = 100 * (51 + 50 * 2 / 3) / 101, 100 * 51 / 101
    assert doc["per_class"]["can"]["AP50"] == pytest.approx(can50, abs=1e-6)
    assert doc["per_class"]["can"]["AP75"] == pytest.approx(can75, abs=1e-6)
    assert doc["per_class"]["mug"]["AP50"] == pytest.approx(100) and doc["per_class"]["mug"]["AP75"] == pytest.approx(100)
    assert doc["AP50"] == pytest.approx((can50 + 100) / 2, abs=1e-6)
    assert doc["AP75"] == pytest.approx((can75 + 100) / 2, abs=1e-6)
    assert doc["per_class"]["bowl"] == "absent" and doc["n_gt"] == 3 and doc["n_det"] == 4
    # a detection of the wrong class scores nothing for either class
    wrong = [{**frames[1], "class_ids": [1]}]
    assert mask_ap(wrong)["AP50"] == pytest.approx(0)


def test_train_detector_command_trains_and_resumes(tmp_path):
    data = generate_frames(tmp_path, "train", scenes=1, frames=2, seed=5)
    train = load_script("train_detector")
    argv = ["--data", str(data), "--split", "train", "--out", str(tmp_path / "run"), "--width", "4",
            "--epochs", "2", "--batch-size", "8", "--threads", "1", "--val-data", str(data), "--val-split", "train"]
    assert train.main(argv) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert len(run["history"]) == 2 and "AP50" in run["val"]
    first = torch.load(tmp_path / "run" / "detector.pt", weights_only=True)
    (tmp_path / "run" / "detector.pt").unlink()
    assert train.main(argv) == 0  # resumes at the end: same weights
    again = torch.load(tmp_path / "run" / "detector.pt", weights_only=True)
    assert all(torch.equal(first["model"][k], again["model"][k]) for k in first["model"])
    det = Detector.from_checkpoint(tmp_path / "run" / "detector.pt")
    assert det.model.width == 4
    assert train.main(argv[:-6] + ["--epochs", "0"]) == 2  # bad input: one line, exit 2
