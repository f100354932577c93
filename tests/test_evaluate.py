"""Tests for ssp_pose.evaluate (NOCS protocol) and ssp_pose.plots, on hand-built cases."""
import json
import math
import os
import pickle

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssp_pose import evaluate as ev
from ssp_pose import results_io
from ssp_pose.plots import draw_pose_overlay, plot_precision_curves

ID = {name: k + 1 for k, name in enumerate(ev.CLASS_NAMES)}
SUMMARY_KEYS = list(ev.SUMMARY_METRICS)


def make_rt(R=np.eye(3), s=0.3, t=(0.0, 0.0, 0.8)):
    rt = np.eye(4)
    rt[:3, :3] = s * np.asarray(R)
    rt[:3, 3] = t
    return rt


def rot(axis, deg):
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def result(gt_ids, gt_RTs, gt_scales, pred_ids, pred_RTs, pred_scales, scores, hv=None):
    n_gt, n_pred = len(gt_ids), len(pred_ids)
    return dict(
        gt_class_ids=np.asarray(gt_ids, dtype=np.int64),
        gt_bboxes=np.tile([10, 10, 50, 50], (n_gt, 1)),
        gt_RTs=np.asarray(gt_RTs, dtype=np.float64).reshape(n_gt, 4, 4),
        gt_scales=np.asarray(gt_scales, dtype=np.float64).reshape(n_gt, 3),
        gt_handle_visibility=np.ones(n_gt, np.int64) if hv is None else np.asarray(hv),
        pred_class_ids=np.asarray(pred_ids, dtype=np.int64),
        pred_bboxes=np.tile([10, 10, 50, 50], (n_pred, 1)),
        pred_RTs=np.asarray(pred_RTs, dtype=np.float64).reshape(n_pred, 4, 4),
        pred_scales=np.asarray(pred_scales, dtype=np.float64).reshape(n_pred, 3),
        pred_scores=np.asarray(scores, dtype=np.float64),
    )


def random_scene(rng, n, classes=None):
    ids = rng.integers(1, 7, n) if classes is None else np.asarray(classes)
    RTs, sizes = [], []
    for _ in range(n):
        R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        t = (rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.6, 1.2))
        RTs.append(make_rt(R, rng.uniform(0.12, 0.4), t))
        size = rng.uniform(0.3, 0.8, 3)
        sizes.append(size / np.linalg.norm(size))
    return ids, np.array(RTs), np.array(sizes)


SIZE = np.array([0.5, 0.6, 0.62])  # NOCS-unit extents (diagonal ~1)


# ---------------------------------------------------------------- perfect and known errors

@pytest.mark.parametrize("iou_mode", ["nocs", "per_axis"])
def test_perfect_prediction_scores_100_on_every_metric(iou_mode):
    rng = np.random.default_rng(0)
    results = []
    for _ in range(6):
        ids, RTs, sizes = random_scene(rng, 5)
        results.append(result(ids, RTs, sizes, ids, RTs, sizes, rng.uniform(0.2, 1, 5),
                              hv=rng.integers(0, 2, 5)))
    m = ev.evaluate(results, iou_mode=iou_mode)
    s = m.summary()
    for key in SUMMARY_KEYS:
        assert s[key] == pytest.approx(100.0, abs=1e-9), key
        for c in s["classes"]:
            assert s["per_class"][c][key] == pytest.approx(100.0, abs=1e-9), (c, key)
    assert s["absent"] == [c for c in ev.CLASS_NAMES if c not in s["classes"]]


def test_camera_rotated_7_degrees_about_x_fails_5_passes_10():
    gt = make_rt(np.eye(3), 0.25, (0.05, -0.02, 0.7))
    pred = make_rt(rot("x", 7), 0.25, (0.05, -0.02, 0.7))
    deg, cm = ev.rotation_translation_error(pred, gt, "camera", True)
    assert deg == pytest.approx(7.0, abs=1e-9)
    assert cm == pytest.approx(0.0, abs=1e-12)
    m = ev.evaluate([result([ID["camera"]], [gt], [SIZE], [ID["camera"]], [pred], [SIZE], [0.9])])
    s = m.summary()
    assert s["classes"] == ["camera"]
    assert s["IoU25"] == pytest.approx(100.0)
    for key in ("5deg2cm", "5deg5cm"):
        assert s[key] == 0.0
    for key in ("10deg2cm", "10deg5cm", "10deg10cm"):
        assert s[key] == pytest.approx(100.0)
    # The rotation curve steps from 0 to 1 between 7 and 8 degrees (translation ignored).
    np.testing.assert_array_equal(m.pose_aps[ev.MEAN_ROW, :8, -1] > 0.5, [False] * 7 + [True])


def test_translation_error_is_in_centimetres():
    gt = make_rt(t=(0.0, 0.0, 0.8))
    pred = make_rt(t=(0.03, 0.04, 0.8))
    assert ev.rotation_translation_error(pred, gt, "laptop")[1] == pytest.approx(5.0)


@pytest.mark.parametrize("name,handle_visible,symmetric", [
    ("bottle", True, True), ("bowl", True, True), ("can", True, True),
    ("mug", False, True), ("mug", True, False), ("camera", True, False), ("laptop", True, False)])
def test_rotation_about_y_is_free_only_for_y_symmetric_cases(name, handle_visible, symmetric):
    R0 = rot("zx", [20, -35])
    gt = make_rt(R0, 0.3, (0.1, 0.0, 0.9))
    pred = make_rt(R0 @ rot("y", 36), 0.3, (0.1, 0.0, 0.9))  # about the object's own y axis
    deg, _ = ev.rotation_translation_error(pred, gt, name, handle_visible, clip=True)
    size = np.array([0.45, 0.7, 0.55])
    ious = [ev.compute_3d_iou(pred, gt, size, size, handle_visible, name, mode=mode)
            for mode in ("nocs", "per_axis")]
    if symmetric:
        assert deg == pytest.approx(0.0, abs=1e-6)
        # 36 deg is on the 18-deg search grid: the search undoes it exactly.
        assert ious == pytest.approx([1.0, 1.0], abs=1e-9)
    else:
        assert deg == pytest.approx(36.0, abs=1e-9)
        assert max(ious) < 0.95
    s = ev.evaluate([result([ID[name]], [gt], [size], [ID[name]], [pred], [size], [1.0],
                            hv=[int(handle_visible)])]).summary()
    assert s["5deg2cm"] == (pytest.approx(100.0) if symmetric else 0.0)


# ---------------------------------------------------------------- 3D IoU of known boxes

def nocs_iou_by_hand(RT1, RT2, s1, s2):
    """The published asymmetric_3d_iou, re-derived with explicit loops: for each corner index k
    the extrema over (x, y, z) of that corner, and products over the 8 corners."""
    def corners(RT, s):
        out = []
        for sx, sy, sz in [(1, 1, 1), (1, 1, -1), (-1, 1, 1), (-1, 1, -1),
                           (1, -1, 1), (1, -1, -1), (-1, -1, 1), (-1, -1, -1)]:
            p = RT @ np.array([sx * s[0] / 2, sy * s[1] / 2, sz * s[2] / 2, 1.0])
            out.append(p[:3] / p[3])
        return out

    c1, c2 = corners(RT1, s1), corners(RT2, s2)
    inter, vol1, vol2, negative = 1.0, 1.0, 1.0, False
    for k in range(8):
        hi1, lo1, hi2, lo2 = max(c1[k]), min(c1[k]), max(c2[k]), min(c2[k])
        d = min(hi1, hi2) - max(lo1, lo2)
        negative |= d < 0
        inter *= d
        vol1 *= hi1 - lo1
        vol2 *= hi2 - lo2
    inter = 0.0 if negative else inter
    return inter / (vol1 + vol2 - inter)


def test_iou_of_two_translated_axis_aligned_boxes():
    size = np.array([0.2, 0.3, 0.4])  # with s = 1 folded in: metres
    a = make_rt(np.eye(3), 1.0, (0.1, -0.05, 0.8))
    b = make_rt(np.eye(3), 1.0, (0.15, -0.05, 0.8))
    # Overlap 0.15 x 0.3 x 0.4 = 0.018 of two 0.024 boxes: 0.018 / 0.030.
    assert ev.compute_3d_iou(a, b, size, size, True, "camera", mode="per_axis") == pytest.approx(0.6)
    nocs = ev.compute_3d_iou(a, b, size, size, True, "camera", mode="nocs")
    assert nocs == pytest.approx(nocs_iou_by_hand(a, b, size, size), rel=1e-12)
    assert abs(nocs - 0.6) > 0.05  # the published value is not the geometric one


def test_nocs_iou_matches_hand_derivation_for_rotated_boxes():
    rng = np.random.default_rng(3)
    for _ in range(5):
        _, RTs, sizes = random_scene(rng, 2, classes=[3, 3])
        pred = RTs[0].copy()
        pred[:3, 3] = RTs[1][:3, 3] + rng.normal(0, 0.03, 3)
        got = ev.compute_3d_iou(pred, RTs[1], sizes[0], sizes[1], True, "camera", mode="nocs")
        assert got == pytest.approx(nocs_iou_by_hand(pred, RTs[1], sizes[0], sizes[1]), rel=1e-10)


def test_per_axis_iou_is_the_iou_of_the_camera_frame_bounding_boxes():
    R = rot("z", 45)  # a unit cube turned 45 deg about z spans sqrt(2) in x and y
    a = make_rt(R, 1.0, (0, 0, 2.0))
    b = make_rt(np.eye(3), 1.0, (0, 0, 2.0))
    got = ev.compute_3d_iou(a, b, np.ones(3), np.ones(3), True, "laptop", mode="per_axis")
    assert got == pytest.approx(1.0 / 2.0, rel=1e-9)  # 1 inside the 2-volume box


def test_bad_iou_mode_is_rejected():
    with pytest.raises(ValueError, match="iou_mode"):
        ev.compute_3d_iou(np.eye(4), np.eye(4), np.ones(3), np.ones(3), True, "can", mode="oriented")
    with pytest.raises(ValueError, match="iou_mode"):
        ev.evaluate([], iou_mode="x")


# ---------------------------------------------------------------- AP and matching

def test_voc_ap_of_hand_built_rankings():
    # TP, FP, TP against 2 GT: P = 1, 1/2, 2/3; R = 1/2, 1/2, 1 -> 1/2 * 1 + 1/2 * 2/3.
    assert ev.voc_ap([1, 0.5, 2 / 3], [0.5, 0.5, 1.0]) == pytest.approx(5 / 6)
    assert ev.ap_from_matches([True, False, True], [0.9, 0.8, 0.7], 2) == pytest.approx(5 / 6, abs=1e-7)
    # FP, TP, FP, TP against 3 GT: envelope 1/2 up to recall 2/3, then 0 -> 1/3.
    assert ev.ap_from_matches([False, True, False, True], [4, 3, 2, 1], 3) == pytest.approx(1 / 3, abs=1e-7)
    # Order comes from the scores, not from the list order.
    assert ev.ap_from_matches([True, False, True], [0.7, 0.8, 0.9], 2) == pytest.approx(5 / 6, abs=1e-7)
    assert ev.ap_from_matches([], [], 0) == 0.0


def test_ap_of_score_ranking_through_evaluate():
    gt1, gt2 = make_rt(t=(-0.2, 0, 0.9)), make_rt(t=(0.2, 0, 0.9))
    far = make_rt(t=(0.0, 0.4, 1.5))  # overlaps no GT
    r = result([3, 3], [gt1, gt2], [SIZE, SIZE], [3, 3, 3], [gt1, far, gt2], [SIZE] * 3,
               [0.9, 0.8, 0.7])
    s = ev.evaluate([r]).summary()
    assert s["IoU50"] == pytest.approx(100 * 5 / 6, abs=1e-4)
    # The far prediction is not matched at IoU 0.1, so it does not enter the pose AP.
    assert s["5deg2cm"] == pytest.approx(100.0)


def test_pose_ap_counts_only_pairs_matched_at_iou_0_1():
    gt = make_rt(t=(0.0, 0.0, 0.8))
    tiny = gt  # exact pose but 0.3x the size: geometric IoU 0.027 < 0.1
    shifted = make_rt(t=(0.03, 0.0, 0.8))  # 3 cm off, IoU well above 0.1
    assert ev.compute_3d_iou(tiny, gt, 0.3 * SIZE, SIZE, True, "camera", "per_axis") == pytest.approx(0.027)
    images = [result([3], [gt], [SIZE], [3, 3], [tiny, shifted], [0.3 * SIZE, SIZE], [0.9, 0.5]),
              result([3], [make_rt(t=(0.3, 0, 1.0))], [SIZE], [], [], [], [])]  # a missed GT
    s = ev.evaluate(images, iou_mode="per_axis").summary()
    # IoU AP: FP (0.9) then TP (0.5) against 2 GT -> precision 1/2 over recall 0..1/2.
    assert s["IoU25"] == pytest.approx(25.0, abs=1e-4)
    # Pose AP: only the shifted prediction and its GT count; the missed GT does not.
    assert s["5deg2cm"] == 0.0  # the exact-pose but tiny prediction is not counted
    assert s["5deg5cm"] == pytest.approx(100.0)
    # The published ("nocs") IoU of the concentric 0.3x box is far above 0.1 (issue #47), so
    # there the tiny prediction is matched, wins on score, and scores at 5 deg 2 cm.
    assert ev.compute_3d_iou(tiny, gt, 0.3 * SIZE, SIZE, True, "camera", "nocs") > 0.3
    assert ev.evaluate(images, iou_mode="nocs").summary()["5deg2cm"] == pytest.approx(100.0)


def test_greedy_matching_prefers_higher_scores_and_strict_iou_threshold():
    gt = make_rt()
    ids = np.array([3, 3])
    gm, pm, overlaps, order = ev.compute_3d_matches(
        ids[:1], gt[None], SIZE[None], [1], ids, np.stack([gt, gt]), np.stack([SIZE, SIZE]),
        [0.2, 0.8], iou_thresholds=[0.5, 1.0], mode="per_axis")
    np.testing.assert_array_equal(order, [1, 0])
    assert overlaps[0, 0] == pytest.approx(1.0)
    np.testing.assert_array_equal(pm[0], [0, -1])  # the higher score takes the GT
    np.testing.assert_array_equal(pm[1], [-1, -1])  # IoU 1 is not strictly above 1


def naive_evaluate(results, iou_thrs, pose_thrs, mode):
    """Per-threshold reference: plain loops over thresholds, predictions and GTs."""
    out = {}
    for c in range(1, 7):
        n_gt = sum(int((r["gt_class_ids"] == c).sum()) for r in results)
        if n_gt == 0:
            continue
        for thr in iou_thrs:
            tps, scores = [], []
            for r in results:
                g, p = np.flatnonzero(r["gt_class_ids"] == c), np.flatnonzero(r["pred_class_ids"] == c)
                p = p[np.argsort(r["pred_scores"][p], kind="stable")[::-1]]
                taken = set()
                for i in p:
                    ious = [np.float32(ev.compute_3d_iou(r["pred_RTs"][i], r["gt_RTs"][j], r["pred_scales"][i],
                                                         r["gt_scales"][j], r["gt_handle_visibility"][j] or c != 6,
                                                         c, mode)) for j in g]
                    hit = False
                    for k in np.argsort(ious, kind="stable")[::-1]:
                        if k in taken:
                            continue
                        if ious[k] < thr:
                            break
                        if ious[k] > thr:
                            taken.add(k)
                            hit = True
                            break
                    tps.append(hit)
                    scores.append(r["pred_scores"][i])
            out[(c, thr)] = ev.ap_from_matches(tps, scores, n_gt)
        for deg, cm in pose_thrs:
            tps, scores, n_pose_gt = [], [], 0
            for r in results:
                g, p = np.flatnonzero(r["gt_class_ids"] == c), np.flatnonzero(r["pred_class_ids"] == c)
                hv = r["gt_handle_visibility"][g] if c == 6 else np.ones(len(g), int)
                gm, pm, _, order = ev.compute_3d_matches(
                    r["gt_class_ids"][g], r["gt_RTs"][g], r["gt_scales"][g], hv, r["pred_class_ids"][p],
                    r["pred_RTs"][p], r["pred_scales"][p], r["pred_scores"][p], [0.1], mode)
                gts = [g[k] for k in range(len(g)) if gm[0, k] >= 0]
                n_pose_gt += len(gts)
                taken = set()
                for a in range(len(p)):
                    if pm[0, a] < 0:
                        continue
                    i = p[order[a]]
                    errs = [ev.rotation_translation_error(r["pred_RTs"][i], r["gt_RTs"][j], c,
                                                          r["gt_handle_visibility"][j] or c != 6) for j in gts]
                    hit = False
                    for k in np.argsort([e[0] + e[1] for e in errs], kind="stable"):
                        if k in taken or errs[k][0] > deg or errs[k][1] > cm:
                            continue
                        taken.add(k)
                        hit = True
                        break
                    tps.append(hit)
                    scores.append(r["pred_scores"][i])
            out[(c, deg, cm)] = ev.ap_from_matches(tps, scores, n_pose_gt)
    return out


@pytest.mark.parametrize("mode", ["nocs", "per_axis"])
def test_vectorised_matching_equals_naive_reference(mode):
    rng = np.random.default_rng(7)
    results = []
    for _ in range(8):
        ids, RTs, sizes = random_scene(rng, 4, classes=rng.choice([1, 3, 6], 4))
        hv = rng.integers(0, 2, 4)
        # Noisy predictions, a duplicate of the first one and a spurious one.
        p_RTs = []
        for rt in RTs:
            noisy = rt.copy()
            noisy[:3, :3] = noisy[:3, :3] @ rot("xyz", rng.normal(0, 6, 3))
            noisy[:3, 3] += rng.normal(0, 0.025, 3)
            p_RTs.append(noisy)
        p_RTs += [p_RTs[0], make_rt(rot("y", 30), 0.3, (0.0, 0.0, 1.0))]
        p_ids = np.concatenate([ids, ids[:1], [ids[-1]]])
        p_sizes = np.concatenate([sizes * rng.uniform(0.85, 1.15, sizes.shape), sizes[:1], sizes[-1:]])
        results.append(result(ids, RTs, sizes, p_ids, p_RTs, p_sizes, rng.uniform(0, 1, 6), hv=hv))
    iou_thrs = [0.1, 0.25, 0.5, 0.75]
    pose_thrs = [(5, 2), (10, 5), (10, 10), (20, 3), (360, 100)]
    ref = naive_evaluate(results, iou_thrs, pose_thrs, mode)
    m = ev.evaluate(results, iou_mode=mode)
    assert len(ref) > 10
    for key, value in ref.items():
        row = key[0] - 1
        if len(key) == 2:
            got = m.iou_aps[row, int(round(key[1] * 100))]
        else:
            got = m.pose_aps[row, list(ev.DEGREE_THRESHOLDS).index(key[1]),
                             list(ev.SHIFT_THRESHOLDS_CM).index(key[2])]
        assert got == pytest.approx(value, abs=1e-12), key
    assert 0.05 < m.summary()["10deg5cm"] < 99.0  # a non-trivial case


def test_summary_reads_the_published_threshold_indices():
    rng = np.random.default_rng(11)
    ids, RTs, sizes = random_scene(rng, 6, classes=[3] * 6)
    preds = RTs.copy()
    for p, deg, cm in zip(preds, [0, 7, 3, 12, 4, 8], [0, 1, 3, 1.5, 6, 8]):
        p[:3, :3] = p[:3, :3] @ rot("x", deg)
        p[:3, 3] += (0.01 * cm, 0, 0)
    m = ev.evaluate([result(ids, RTs, sizes, ids, preds, sizes, np.linspace(1, 0.5, 6))])
    s = m.summary()
    # Index arithmetic of the published printouts: IoU x100, degrees as is, centimetres x2.
    expect = {"IoU25": m.iou_aps[-1, 25], "IoU50": m.iou_aps[-1, 50], "IoU75": m.iou_aps[-1, 75],
              "5deg2cm": m.pose_aps[-1, 5, 4], "5deg5cm": m.pose_aps[-1, 5, 10],
              "10deg2cm": m.pose_aps[-1, 10, 4], "10deg5cm": m.pose_aps[-1, 10, 10],
              "10deg10cm": m.pose_aps[-1, 10, 20]}
    for key, ap in expect.items():
        assert s[key] == pytest.approx(100 * ap), key
    assert len({round(s[k], 6) for k in SUMMARY_KEYS[3:]}) >= 3  # the thresholds really differ
    assert m.iou_aps.shape == (7, 101) and m.pose_aps.shape == (7, 62, 22)


# ---------------------------------------------------------------- absent classes, NaN

def test_absent_class_is_reported_absent_and_mean_covers_the_rest(tmp_path):
    b1, b2 = make_rt(t=(-0.2, 0, 0.9)), make_rt(t=(0.2, 0, 0.9))
    images = [
        result([1, 6], [b1, b2], [SIZE, SIZE], [1, 6, 5], [b1, b2, make_rt(t=(0, 0.3, 1.2))],
               [SIZE] * 3, [0.9, 0.8, 0.7], hv=[1, 1]),
        result([6], [make_rt(t=(0, 0.1, 1.0))], [SIZE], [], [], [], [], hv=[1]),  # a missed mug
    ]
    m = ev.evaluate(images)
    s = m.summary()
    assert s["classes"] == ["bottle", "mug"]
    assert s["absent"] == ["bowl", "camera", "can", "laptop"]
    assert s["per_class"]["laptop"] is None and s["per_class"]["camera"] is None
    assert s["n_pred"]["laptop"] == 1 and s["n_gt"]["mug"] == 2
    assert s["per_class"]["bottle"]["IoU50"] == pytest.approx(100.0)
    assert s["per_class"]["mug"]["IoU50"] == pytest.approx(50.0, abs=1e-4)
    assert s["IoU50"] == pytest.approx(75.0, abs=1e-4)
    assert np.isnan(m.iou_aps[ID["laptop"] - 1]).all()
    path = ev.write_metrics_json(tmp_path / "metrics.json", m)
    text = path.read_text()
    assert "NaN" not in text
    doc = json.loads(text)
    assert doc["summary"]["per_class"]["laptop"] == "absent"
    assert doc["iou_aps"]["laptop"] == "absent"
    assert doc["summary"]["classes"] == ["bottle", "mug"]
    assert doc["summary"]["IoU50"] == pytest.approx(75.0, abs=1e-4)
    assert len(doc["pose_aps"]["mug"]) == 62 and len(doc["pose_aps"]["mug"][0]) == 22


def test_no_ground_truth_at_all_gives_no_means():
    s = ev.evaluate([result([], [], [], [3], [make_rt()], [SIZE], [0.5])]).summary()
    assert s["classes"] == [] and s["IoU25"] is None and s["5deg5cm"] is None


def test_nan_rotation_error_passes_thresholds_as_published():
    # An anisotropic scale folded into RT (against the convention) with the size compensated:
    # the same box, but R / cbrt(det) is not a rotation and arccos gets 1.087 -> NaN.
    gt = make_rt(rot("y", 20), 0.3, (0.0, 0.0, 0.8))
    pred = gt @ np.diag([2.0, 1.0, 1.0, 1.0])
    pred_size = SIZE / np.array([2.0, 1.0, 1.0])
    deg, cm = ev.rotation_translation_error(pred, gt, "camera", True)
    assert math.isnan(deg) and cm == pytest.approx(0.0)
    assert ev.rotation_translation_error(pred, gt, "camera", True, clip=True)[0] == 0.0
    images = [result([3], [gt], [SIZE], [3], [pred], [pred_size], [1.0])]
    published = ev.evaluate(images)
    assert published.summary()["5deg2cm"] == pytest.approx(100.0)  # NaN "passes" even 0 deg
    assert published.pose_aps[ev.MEAN_ROW, 0, 0] == pytest.approx(1.0)
    assert published.n_nan_errors == 1 and published.summary()["n_nan_errors"] == 1
    strict = ev.evaluate(images, nan_error="fail")
    assert strict.summary()["5deg2cm"] == 0.0 and strict.summary()["10deg10cm"] == 0.0
    assert strict.pose_aps[ev.MEAN_ROW, -1, -1] == 0.0  # even the 360 deg / 100 cm sentinel
    assert ev.evaluate(images, clip_arccos=True).summary()["5deg2cm"] == pytest.approx(100.0)


# ---------------------------------------------------------------- result files

def test_load_results_reads_nocs_style_pickles_and_lists(tmp_path):
    rng = np.random.default_rng(5)
    ids, RTs, sizes = random_scene(rng, 3, classes=[1, 3, 6])
    base = result(ids, RTs, sizes, ids, RTs, sizes, [0.9, 0.8, 0.7], hv=[1, 1, 0])
    nocs = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in base.items()}
    nocs.update(image_id=3, image_path="data/real/test/scene_1/0000",
                pred_masks=np.zeros((4, 4, 3), bool))
    del nocs["gt_handle_visibility"]
    with open(tmp_path / "results_real_test_scene_1_0000.pkl", "wb") as f:
        pickle.dump(nocs, f)
    with open(tmp_path / "results_real_test_scene_1_0001.pkl", "wb") as f:
        pickle.dump([base, base], f)
    with open(tmp_path / "mAP_Acc.pkl", "wb") as f:  # SPD writes this beside the results
        pickle.dump({"iou_aps": np.zeros((8, 101))}, f)
    with pytest.warns(UserWarning, match="gt_handle_visibility"):
        loaded = results_io.load_results(tmp_path)
    assert len(loaded) == 3
    assert loaded[0]["image_path"] == "data/real/test/scene_1/0000" and "pred_masks" not in loaded[0]
    np.testing.assert_array_equal(loaded[0]["gt_handle_visibility"], [1, 1, 1])
    assert loaded[0]["gt_RTs"].dtype == np.float64 and loaded[0]["pred_class_ids"].dtype == np.int64
    np.testing.assert_array_equal(loaded[1]["gt_handle_visibility"], [1, 1, 0])
    assert ev.evaluate(loaded).summary()["IoU50"] == pytest.approx(100.0)


def test_save_result_round_trip_and_atomicity(tmp_path):
    r = result([3], [make_rt()], [SIZE], [3], [make_rt()], [SIZE], [0.5])
    r["image_path"] = "scene/0001"
    path = results_io.save_result(tmp_path / "out" / "results_0001.pkl", r)
    (back,) = results_io.load_results([path])
    for key in ("gt_RTs", "pred_scales", "pred_scores"):
        np.testing.assert_array_equal(back[key], r[key])
    assert back["image_path"] == "scene/0001"
    assert sorted(os.listdir(tmp_path / "out")) == ["results_0001.pkl"]  # no temp file left
    bad = dict(r, pred_scores=np.array([0.5, 0.4]))
    with pytest.raises(ValueError, match="pred_scores has 2 rows"):
        results_io.save_result(tmp_path / "out" / "results_0002.pkl", bad)
    assert not (tmp_path / "out" / "results_0002.pkl").exists()


def test_corrupt_missing_and_malformed_result_files_name_the_file(tmp_path):
    garbage = tmp_path / "results_garbage.pkl"
    garbage.write_bytes(b"\x00not a pickle at all")
    with pytest.raises(ValueError, match="results_garbage.pkl"):
        results_io.load_results(garbage)
    good = pickle.dumps(result([3], [make_rt()], [SIZE], [3], [make_rt()], [SIZE], [0.5]))
    truncated = tmp_path / "results_truncated.pkl"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="results_truncated.pkl"):
        results_io.load_results([truncated])
    wrong = tmp_path / "results_wrong.pkl"
    wrong.write_bytes(pickle.dumps("a string"))
    with pytest.raises(ValueError, match="results_wrong.pkl.*str"):
        results_io.load_results(wrong)
    no_key = tmp_path / "results_nokey.pkl"
    no_key.write_bytes(pickle.dumps({k: v for k, v in pickle.loads(good).items() if k != "pred_RTs"}))
    with pytest.raises(ValueError, match="results_nokey.pkl.*pred_RTs"):
        results_io.load_results(no_key)
    none_rts = tmp_path / "results_none.pkl"
    none_rts.write_bytes(pickle.dumps(dict(pickle.loads(good), gt_RTs=None)))
    with pytest.raises(ValueError, match="results_none.pkl.*gt_RTs is None"):
        results_io.load_results(none_rts)
    with pytest.raises(ValueError, match="results_missing.pkl"):
        results_io.load_results(tmp_path / "results_missing.pkl")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty.*no results_"):
        results_io.load_results(tmp_path / "empty")


def test_zero_pred_bboxes_and_bad_rows_are_rejected():
    r = result([3], [make_rt()], [SIZE], [3], [make_rt()], [SIZE], [0.5])
    with pytest.raises(ValueError, match=r"results\[0\].*pred_bboxes rows \[0\] are all zeros"):
        ev.evaluate([dict(r, pred_bboxes=np.zeros((1, 4)))])
    bent = make_rt()
    bent[3] = (0, 0, 0.1, 1)
    with pytest.raises(ValueError, match="pred_RTs rows"):
        ev.evaluate([dict(r, pred_RTs=bent[None])])
    with pytest.raises(ValueError, match="non-finite"):
        ev.evaluate([dict(r, pred_scales=np.full((1, 3), np.nan))])
    with pytest.raises(ValueError, match="outside 0..6"):
        ev.evaluate([dict(r, pred_class_ids=np.array([9]))])


def test_plot_precision_curves_writes_a_png(tmp_path):
    rng = np.random.default_rng(2)
    ids, RTs, sizes = random_scene(rng, 4, classes=[1, 2, 3, 3])
    preds = RTs.copy()
    preds[:, 0, 3] += 0.01
    m = ev.evaluate([result(ids, RTs, sizes, ids, preds, sizes, [0.9, 0.8, 0.7, 0.6])])
    path = plot_precision_curves(m, tmp_path / "ap.png", title="test", dpi=50)
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (180, 500, 3)  # 10 x 3.6 inches at 50 dpi
    assert img.std() > 10  # something was drawn
    with pytest.raises(ValueError, match="metrics"):
        plot_precision_curves({"IoU25": 1}, tmp_path / "x.png")


def test_draw_pose_overlay_projects_boxes_with_K():
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    rgb = np.full((120, 160, 3), 40, np.uint8)
    size = np.array([0.5, 0.5, 0.5])
    gt = make_rt(np.eye(3), 0.4, (-0.2, 0.0, 1.0))  # corners at +-0.1 m
    pred = make_rt(np.eye(3), 0.4, (0.2, 0.0, 1.0))
    behind = make_rt(np.eye(3), 0.4, (0.0, 0.0, -1.0))
    with pytest.warns(UserWarning, match="behind the camera"):
        out = draw_pose_overlay(rgb, K, [gt], [size], [pred, behind], [size, size], draw_axes=False)
    assert out.shape == rgb.shape and (rgb == 40).all()  # the input is untouched
    # Top-face edge 0-1 of the GT: from (x, y, z) = (-0.1, 0.1, 1.1) to (-0.1, 0.1, 0.9);
    # its midpoint (-0.1, 0.1, 1.0) projects to u = 80 - 10, v = 60 + 10.
    np.testing.assert_array_equal(out[70, 70], (0, 255, 0))
    np.testing.assert_array_equal(out[70, 110], (255, 0, 0))  # same edge of the prediction
    assert (out[60, 80] == 40).all()  # between the boxes nothing is drawn
    with_axes = draw_pose_overlay(rgb, K, [gt], [size], [], [], draw_axes=True)
    # The x axis of the GT (0.3 NOCS units = 0.12 m) runs from (-0.2, 0, 1) toward +x.
    np.testing.assert_array_equal(with_axes[60, 66], (255, 0, 0))
    with pytest.raises(ValueError, match="rgb"):
        draw_pose_overlay(rgb.astype(float), K, [], [], [], [])
