"""scripts/eval.py end to end on a generated test set with a tiny random-init checkpoint: result
pickles in the interchange format the NOCS / SPD scoring code reads, metrics.json, figures; GT,
perturbed and external (SPD Mask R-CNN format) masks; scoring existing pickles (a perfect
predictor scores 100); errors that name the file."""
from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from simdata import nocs_io
from simdata.generate import GenerateConfig, run
from ssp_pose.config import Config
from ssp_pose.evaluate import evaluate
from ssp_pose.results_io import load_results
from ssp_pose.model import SSPPose
from _scripts import load_script, write_tiny_detector  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"scene": {"image_width": 320, "image_height": 240, "intrinsics": [288.75, 288.75, 159.5, 119.5],
                   "num_objects": [4, 6]}}
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")
CLASSES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
FRAMES = ("0000", "0001")


eval_script = load_script("eval")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_data")
    run(root, num_scenes=1, frames_per_scene=2, seed=0, split="test",
        config=GenerateConfig.from_dict(SMALL), progress=False)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    cfg = Config.from_yaml(ROOT / "configs" / "tiny.yaml")
    path = tmp_path_factory.mktemp("ckpt") / "final.pt"
    torch.save({"config": cfg.to_dict(), "model": SSPPose(cfg).state_dict()}, path)
    return path


def label_of(data: Path, frame: str) -> dict:
    return nocs_io.read_label(data / "CAMERA" / "test" / "00000" / f"{frame}_label.pkl")


@pytest.fixture(scope="module")
def gt_run(data, checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_gt")
    rc = eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                           "--overlays", "1"])
    assert rc == 0
    return out


def test_results_pickles_have_the_interchange_keys_and_shapes(data, gt_run):
    files = sorted((gt_run / "results").iterdir())
    assert [f.name for f in files] == [f"results_test_00000_{f}.pkl" for f in FRAMES]
    for f, frame in zip(files, FRAMES):
        raw = f.read_bytes()
        assert b"numpy._core" not in raw  # loadable by the NumPy 1.x the NOCS / SPD code runs on
        r = pickle.loads(raw)
        label = label_of(data, frame)
        g = len(label["instance_ids"])
        shapes = {"gt_class_ids": (g,), "gt_bboxes": (g, 4), "gt_RTs": (g, 4, 4), "gt_scales": (g, 3),
                  "gt_handle_visibility": (g,), "pred_class_ids": (g,), "pred_bboxes": (g, 4),
                  "pred_RTs": (g, 4, 4), "pred_scales": (g, 3), "pred_scores": (g,)}
        for key, shape in shapes.items():
            assert isinstance(r[key], np.ndarray) and r[key].shape == shape, key
        assert r["gt_class_ids"].dtype.kind == "i" and r["pred_class_ids"].dtype.kind == "i"
        np.testing.assert_array_equal(r["gt_class_ids"], label["class_ids"])
        np.testing.assert_allclose(r["gt_RTs"], label["poses"])
        np.testing.assert_allclose(r["gt_scales"], label["size"])
        np.testing.assert_array_equal(r["gt_handle_visibility"], label["handle_visibility"])
        np.testing.assert_array_equal(r["pred_class_ids"], label["class_ids"])
        np.testing.assert_array_equal(r["pred_scores"], 1.0)
        # GT masks: the predicted 2D boxes are the masks' boxes, i.e. the label's.
        np.testing.assert_array_equal(r["pred_bboxes"], label["bboxes"])
        np.testing.assert_allclose(r["pred_RTs"][:, 3], np.tile([0, 0, 0, 1.0], (g, 1)))
        # Scale folded into RT, NOCS-unit (unit-diagonal) scales.
        s = np.cbrt(np.linalg.det(r["pred_RTs"][:, :3, :3]))
        np.testing.assert_allclose(np.linalg.norm(r["pred_scales"], axis=1), 1.0)
        assert np.all(s > 0.05) and np.all(s < 1.0)  # metres: a diagonal of a tabletop object


def test_metrics_json_and_figures(gt_run):
    doc = json.loads((gt_run / "metrics.json").read_text())
    assert doc["label"] == "GT masks" and doc["masks"] == "gt"
    assert set(doc["mean"]) == set(METRICS)
    assert set(doc["per_class"]) == set(CLASSES)
    assert sorted(doc["classes"]) == ["camera", "can", "laptop"]
    assert all(doc["per_class"][c] == "absent" for c in doc["absent"])
    for c in doc["classes"]:
        assert set(doc["per_class"][c]) == set(METRICS)
    # The JSON holds what the evaluator computes from the written pickles.
    again = evaluate(load_results(gt_run / "results")).summary()
    for m in METRICS:
        assert doc["mean"][m] == pytest.approx(again[m])
    assert (gt_run / "precision.png").stat().st_size > 1000
    assert [p.name for p in (gt_run / "overlays").iterdir()] == ["test_00000_0000.png"]


def test_perfect_predictions_score_100_through_the_results_path(data, tmp_path, capsys):
    folder = tmp_path / "perfect"
    for frame in FRAMES:
        label = label_of(data, frame)
        g = len(label["instance_ids"])
        r = {"gt_class_ids": np.asarray(label["class_ids"]), "gt_bboxes": label["bboxes"],
             "gt_RTs": label["poses"], "gt_scales": label["size"],
             "gt_handle_visibility": label["handle_visibility"],
             "pred_class_ids": np.asarray(label["class_ids"]), "pred_bboxes": label["bboxes"],
             "pred_RTs": label["poses"], "pred_scales": label["size"], "pred_scores": np.ones(g)}
        nocs_io.write_pickle(folder / f"results_test_00000_{frame}.pkl", r)
    out = tmp_path / "out"
    assert eval_script.main(["--results", str(folder), "--out", str(out)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["label"] == "GT masks"
    for m in METRICS:
        assert doc["mean"][m] == pytest.approx(100.0)
        for c in doc["classes"]:
            assert doc["per_class"][c][m] == pytest.approx(100.0)
    assert "100.0" in capsys.readouterr().out  # the table is printed


def _write_detections(data: Path, folder: Path, scores: dict) -> None:
    """SPD's Mask R-CNN pickles (masks (H, W, K), class_ids, scores, rois) from the GT masks."""
    for frame in FRAMES:
        prefix = data / "CAMERA" / "test" / "00000" / frame
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        masks = np.stack([mask == i for i in label["instance_ids"]], axis=-1)
        rois = np.asarray(label["bboxes"]) + np.array([-1, -1, 1, 1])
        nocs_io.write_pickle(folder / f"results_test_00000_{frame}.pkl",
                             {"masks": masks, "class_ids": np.asarray(label["class_ids"]),
                              "scores": scores[frame], "rois": rois})


def test_external_detections_give_scores_and_boxes(data, checkpoint, tmp_path):
    det = tmp_path / "mrcnn_results" / "val"
    scores = {f: np.linspace(0.9, 0.5, len(label_of(data, f)["instance_ids"])) for f in FRAMES}
    _write_detections(data, det, scores)
    out = tmp_path / "out"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                             "--masks", str(det.parent), "--overlays", "0"]) == 0  # sub-folder search
    for frame in FRAMES:
        r = pickle.loads((out / "results" / f"results_test_00000_{frame}.pkl").read_bytes())
        np.testing.assert_allclose(r["pred_scores"], scores[frame], rtol=1e-6)
        np.testing.assert_array_equal(r["pred_bboxes"], label_of(data, frame)["bboxes"] + [-1, -1, 1, 1])
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["label"].startswith("detections")
    # the detection metric: the GT masks as detections are perfect
    assert doc["detection"]["AP50"] == pytest.approx(100) and doc["detection"]["AP75"] == pytest.approx(100)
    assert json.loads((out / "detection.json").read_text()) == doc["detection"]
    # One file for a one-frame run; for a longer run it is an error that says so.
    one = det / "results_test_00000_0000.pkl"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out",
                             str(tmp_path / "one"), "--masks", str(one), "--limit", "1",
                             "--overlays", "0"]) == 0
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out",
                             str(tmp_path / "two"), "--masks", str(one), "--overlays", "0"]) == 2


def test_perturbed_masks_are_seeded(data, checkpoint, tmp_path):
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                                 "--masks", "perturbed", "--limit", "1", "--overlays", "0",
                                 "--iou-mode", "per_axis"]) == 0
        outs.append(pickle.loads((out / "results" / "results_test_00000_0000.pkl").read_bytes()))
    np.testing.assert_array_equal(outs[0]["pred_RTs"], outs[1]["pred_RTs"])
    assert not np.array_equal(outs[0]["pred_bboxes"], label_of(data, "0000")["bboxes"])
    doc = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert doc["iou_mode"] == "per_axis" and doc["label"] != "GT masks"


def test_a_reused_out_holds_only_this_runs_results(data, checkpoint, tmp_path):
    out = tmp_path / "reused"
    common = ["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out)]
    assert eval_script.main([*common, "--overlays", "2"]) == 0
    assert len(list((out / "results").glob("*.pkl"))) == 2 and len(list((out / "overlays").glob("*.png"))) == 2
    (out / "results" / "notes.txt").write_text("mine")  # not eval.py's: kept
    assert eval_script.main([*common, "--limit", "1", "--overlays", "0"]) == 0
    assert sorted(f.name for f in (out / "results").iterdir()) == ["notes.txt", "results_test_00000_0000.pkl"]
    assert not list((out / "overlays").glob("*.png"))
    assert json.loads((out / "metrics.json").read_text())["n_images"] == len(load_results(out / "results")) == 1


def test_a_reused_out_keeps_files_no_eval_run_wrote(data, checkpoint, tmp_path, capsys):
    """Only what an earlier eval.py run recorded writing goes: a user's own overlays/*.png and a
    results_*.pkl that no run wrote stay."""
    out = tmp_path / "reused"
    (out / "overlays").mkdir(parents=True)
    (out / "results").mkdir()
    (out / "overlays" / "holiday_photo.png").write_bytes(b"png")
    (out / "results" / "results_other_run_0000.pkl").write_bytes(b"pkl")
    common = ["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out)]
    assert eval_script.main([*common, "--overlays", "2"]) == 0
    assert eval_script.main([*common, "--limit", "1", "--overlays", "0"]) == 0
    assert sorted(f.name for f in (out / "overlays").iterdir()) == ["holiday_photo.png"]
    assert sorted(f.name for f in (out / "results").iterdir()) == ["results_other_run_0000.pkl",
                                                                   "results_test_00000_0000.pkl"]
    # a record naming files outside its own patterns is not followed
    (out / ".eval_written.json").write_text(json.dumps({"files": ["../x.pkl", "metrics.json",
                                                                  "overlays/holiday_photo.png"]}))
    (tmp_path / "x.pkl").write_bytes(b"x")
    assert eval_script.main([*common, "--limit", "1", "--overlays", "0"]) == 0
    assert (tmp_path / "x.pkl").exists() and (out / "metrics.json").exists()
    assert not (out / "overlays" / "holiday_photo.png").exists()  # named by the record: eval's own name


@pytest.mark.parametrize("sub", ["results", "overlays"])
def test_a_symlinked_results_or_overlays_folder_is_refused(sub, data, checkpoint, tmp_path, capsys):
    """eval.py never writes or removes through a link: another run's folder linked in stays whole."""
    other = tmp_path / "other_run"
    other.mkdir()
    for name in ("results_test_00000_0000.pkl", "results_test_00000_0001.pkl", "a.png"):
        (other / name).write_bytes(b"theirs")
    out = tmp_path / "out"
    out.mkdir()
    (out / sub).symlink_to(other, target_is_directory=True)
    capsys.readouterr()
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                             "--overlays", "1"]) == 2
    err = capsys.readouterr().err
    assert "symbolic link" in err and str(out / sub) in err and err.count("\n") == 1, err
    assert sorted(f.name for f in other.iterdir()) == ["a.png", "results_test_00000_0000.pkl",
                                                       "results_test_00000_0001.pkl"]
    assert all(f.read_bytes() == b"theirs" for f in other.iterdir())
    assert sorted(f.name for f in out.iterdir()) == [sub]


def test_rotation_search_is_recorded(data, checkpoint, tmp_path):
    out = tmp_path / "rs"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                             "--limit", "1", "--overlays", "0", "--rotation-search"]) == 0
    assert json.loads((out / "metrics.json").read_text())["rotation_search"] is True
    off = tmp_path / "no_rs"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(off),
                             "--limit", "1", "--overlays", "0", "--no-rotation-search"]) == 0
    assert json.loads((off / "metrics.json").read_text())["rotation_search"] is False
    assert eval_script.main(["--results", str(out / "results"), "--out", str(tmp_path / "scored"),
                             "--rotation-search"]) == 2  # a search needs the network, not pickles


def test_resamples_are_recorded(data, checkpoint, tmp_path):
    out = tmp_path / "r2"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                             "--limit", "1", "--overlays", "0", "--resamples", "2"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["resamples"] == 2 and doc["rotation_search"] is True  # the Predictor's default
    one = tmp_path / "r1"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(one),
                             "--limit", "1", "--overlays", "0"]) == 0
    (two_res,), (one_res,) = load_results(out / "results"), load_results(one / "results")
    assert not np.allclose(two_res["pred_RTs"], one_res["pred_RTs"], atol=1e-7)  # the draws reach the predictor
    assert eval_script.main(["--results", str(out / "results"), "--out", str(tmp_path / "scored"),
                             "--resamples", "2"]) == 2  # draws need the network, not pickles
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(tmp_path / "z"),
                             "--resamples", "0"]) == 2


def test_errors_name_the_file(data, checkpoint, tmp_path, capsys):
    def fails(args, needle):
        assert eval_script.main(args) == 2
        err = capsys.readouterr().err
        assert needle in err, err

    out = str(tmp_path / "out")
    fails(["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data), "--out", out], "missing.pt")
    fails(["--checkpoint", str(checkpoint), "--data", str(tmp_path / "nodata"), "--out", out], "test_list.txt")
    broken = tmp_path / "broken"
    shutil.copytree(data, broken)
    bad_label = broken / "CAMERA" / "test" / "00000" / "0001_label.pkl"
    bad_label.write_bytes(b"\x80\x03garbage")
    fails(["--checkpoint", str(checkpoint), "--data", str(broken), "--out", out], str(bad_label))
    (broken / "CAMERA" / "test" / "00000" / "0000_depth.png").unlink()
    fails(["--checkpoint", str(checkpoint), "--data", str(broken), "--out", out], "0000_depth.png")
    fails(["--checkpoint", str(checkpoint), "--data", str(data), "--out", out, "--masks",
           str(tmp_path)], "results_*_00000_0000.pkl")
    det = tmp_path / "det"
    det.mkdir()
    nocs_io.write_pickle(det / "results_test_00000_0000.pkl", {"masks": np.zeros((240, 320, 0), bool)})
    fails(["--checkpoint", str(checkpoint), "--data", str(data), "--out", out, "--masks", str(det)],
          "results_test_00000_0000.pkl")
    res = tmp_path / "res"
    res.mkdir()
    (res / "results_test_00000_0000.pkl").write_bytes(b"not a pickle")
    fails(["--results", str(res), "--out", out], "results_test_00000_0000.pkl")
    fails(["--results", str(tmp_path / "none.pkl"), "--out", out], "none.pkl")


def test_ablation_table_prints_ours_beside_the_paper(tmp_path, capsys):
    mod = load_script("ablation_table")
    keys = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")
    (tmp_path / "metrics.json").write_text(json.dumps({"mean": {k: 12.345 for k in keys}}))
    assert mod.main([f"A2={tmp_path}"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| **A2** ours |  | ✓ |  |  |  | " + " | ".join(["12.3"] * 6) + " |"
    assert out[3].startswith("| A2 paper (REAL275) |") and "81.1 | 48.3 | 10.6 | 19.8 | 55.9 | 59.3" in out[3]
    assert mod.main([f"A1={tmp_path / 'none'}"]) == 2
    err = capsys.readouterr().err
    assert "metrics.json" in err and err.count("\n") == 1
    assert mod.main(["A1"]) == 2 and "expected ROW=DIR" in capsys.readouterr().err


def test_ablation_table_gives_mean_and_spread_over_seeds(tmp_path, capsys):
    mod = load_script("ablation_table")
    keys = ("IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm")
    for seed, value in ((1, 10.0), (2, 13.0)):
        (tmp_path / f"s{seed}").mkdir()
        (tmp_path / f"s{seed}" / "metrics.json").write_text(json.dumps({"mean": {k: value for k in keys}}))
    assert mod.main([f"D={tmp_path / 's1'},{tmp_path / 's2'}"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| **D** ours (2 seeds) | ✓ | ✓ | ✓ | ✓ | ✓ | " + " | ".join(["11.5 ± 1.5"] * 6) + " |"
    (tmp_path / "s2" / "metrics.json").write_text(json.dumps({"mean": {"IoU50": 1.0}}))
    assert mod.main([f"D={tmp_path / 's1'},{tmp_path / 's2'}"]) == 2
    assert "lacks the metric" in capsys.readouterr().err


def test_detect_masks_write_detection_files_that_the_reader_takes(data, checkpoint, tmp_path):
    """--masks detect: the detector's masks, classes and scores; its output in SPD's Mask R-CNN
    format under OUT/mrcnn_results, which --masks DIR reads back to the same results; the mask AP."""
    detector = write_tiny_detector(tmp_path / "det.pt", class_id=4)  # everything is a can
    out = tmp_path / "out"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                             "--masks", "detect", "--detector", str(detector), "--overlays", "0"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["masks"] == "detect" and doc["label"].startswith("detected masks")
    assert set(doc["detection"]) >= {"AP50", "AP75", "AP", "per_class"} and doc["detection"]["n_det"] > 0
    assert doc["detection"]["per_class"]["bottle"] in ("absent",) or doc["detection"]["per_class"]["bottle"]["AP50"] == 0
    for frame in FRAMES:
        det = pickle.loads((out / "mrcnn_results" / f"results_test_00000_{frame}.pkl").read_bytes())
        k = len(det["class_ids"])
        assert det["masks"].shape == (240, 320, k) and det["masks"].dtype == bool
        assert set(det["class_ids"].tolist()) <= {4} and det["scores"].shape == (k,) and det["rois"].shape == (k, 4)
    again = tmp_path / "again"
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(again),
                             "--masks", str(out / "mrcnn_results"), "--overlays", "0"]) == 0
    for frame in FRAMES:
        a = pickle.loads((out / "results" / f"results_test_00000_{frame}.pkl").read_bytes())
        b = pickle.loads((again / "results" / f"results_test_00000_{frame}.pkl").read_bytes())
        for key in ("pred_class_ids", "pred_scores", "pred_bboxes", "pred_RTs"):
            np.testing.assert_allclose(a[key], b[key], err_msg=key)
    assert json.loads((again / "metrics.json").read_text())["detection"] == doc["detection"]
    assert eval_script.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(tmp_path / "x"),
                             "--detector", str(detector)]) == 2  # --detector without --masks detect
