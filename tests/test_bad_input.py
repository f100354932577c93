"""Bad input where a user touches the pose side: ``scripts/predict.py``, ``scripts/eval.py``,
``ssp_pose.Predictor.predict`` / ``from_checkpoint`` and the label, model-point and result readers.

Every broken input - missing, empty or truncated files, wrong sizes and dtypes, NaN / inf, empty
and one-pixel masks, unknown classes, malformed intrinsics, unwritable output folders, pickles and
checkpoints that would run code - is answered by a one-line error naming the file or argument
(commands: exit status 2, nothing else on stderr, no traceback, no output file written), or by a
warning and a result without a pose where the issue allows skipping the item."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from simdata import nocs_io
from simdata.generate import GenerateConfig, run
from ssp_pose.config import Config
from ssp_pose.results_io import load_results
from ssp_pose.infer import SHIPPED_CHECKPOINT, Predictor
from ssp_pose.model import SSPPose
from _scripts import load_script  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests" / "data" / "rgbd_frame"


def _load(name: str):
    return load_script(name, f"{name}_script_bad")


predict_script = _load("predict")
eval_script = _load("eval")


class RunsCode:
    """Unpickling this runs ``touch MARKER`` (what a malicious pickle does)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


def expect_cli_error(capfd, main, argv: list, *needles: str, out: Path | None = None) -> str:
    """``main(argv)`` exits 2 with exactly one stderr line, ``error: ...`` holding every needle,
    and writes no output file under ``out``."""
    rc = main([str(a) for a in argv])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    if out is not None:
        assert _files(out) == [], _files(out)
    return err[0]


def expect_reader_error(read, path: Path, needle: str, tmp_path: Path) -> None:
    """``read(path)`` raises one line starting with the path and holding ``needle``; no code ran."""
    with pytest.raises(ValueError) as e:
        read(path)
    msg = str(e.value)
    assert msg.startswith(str(path)) and needle in msg and "\n" not in msg, msg
    assert not (tmp_path / "ran").exists()


def _truncate(src: Path, dst: Path, keep: float = 0.3) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * keep)])
    return dst


# --------------------------------------------------------------------------------------------
# scripts/predict.py
# --------------------------------------------------------------------------------------------

def _predict_argv(out: Path, **over) -> list:
    args = {"--rgb": FRAME / "color.png", "--depth": FRAME / "depth.png",
            "--intrinsics": FRAME / "intrinsics.json", "--masks": FRAME / "mask.png",
            "--classes": "can,bowl,camera", "--out": out}
    args.update(over)
    argv = []
    for k, v in args.items():
        if v is not None:
            argv += [k] + (list(v) if isinstance(v, list) else [v])
    return argv


def _depth_m() -> np.ndarray:
    return cv2.imread(str(FRAME / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0


def _npy(tmp: Path, name: str, arr, allow_pickle: bool = False) -> Path:
    np.save(tmp / name, arr, allow_pickle=allow_pickle)
    return tmp / name


def _png(tmp: Path, name: str, img) -> Path:
    assert cv2.imwrite(str(tmp / name), img)
    return tmp / name


def _json(tmp: Path, name: str, obj) -> Path:
    (tmp / name).write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return tmp / name


def _mask() -> np.ndarray:
    return cv2.imread(str(FRAME / "mask.png"), cv2.IMREAD_UNCHANGED)


# Each case: (id, function tmp -> argument overrides, substrings of the error line).
PREDICT_CASES = [
    ("rgb missing", lambda t: {"--rgb": t / "nope.png"}, ["--rgb", "nope.png", "not found"]),
    ("rgb truncated", lambda t: {"--rgb": _truncate(FRAME / "color.png", t / "c.png")}, ["--rgb", "c.png", "not a readable image"]),
    ("rgb empty file", lambda t: {"--rgb": _truncate(FRAME / "color.png", t / "c.png", 0)}, ["--rgb", "c.png"]),
    ("rgb 16-bit", lambda t: {"--rgb": _png(t, "c16.png", np.zeros((120, 160, 3), np.uint16))}, ["--rgb", "8-bit"]),
    ("rgb other size", lambda t: {"--rgb": _png(t, "c.png", np.zeros((60, 80, 3), np.uint8))}, ["--rgb", "80x60", "160x120"]),
    ("depth missing", lambda t: {"--depth": t / "d.png"}, ["--depth", "d.png", "not found"]),
    ("depth truncated", lambda t: {"--depth": _truncate(FRAME / "depth.png", t / "d.png")}, ["--depth", "d.png"]),
    ("depth 8-bit png", lambda t: {"--depth": _png(t, "d.png", np.full((120, 160), 9, np.uint8))}, ["--depth", "d.png", "unsupported depth"]),
    ("depth npy integers", lambda t: {"--depth": _npy(t, "d.npy", np.full((120, 160), 600, np.int32))}, ["--depth", "d.npy", "metres", "uint16 PNG"]),
    ("depth npy 3-d", lambda t: {"--depth": _npy(t, "d.npy", _depth_m()[..., None])}, ["--depth", "d.npy", "(H, W) float"]),
    ("depth npy inf", lambda t: {"--depth": _npy(t, "d.npy", np.where(_depth_m() > 0.5, np.inf, _depth_m()))}, ["--depth", "infinite"]),
    ("depth npy negative", lambda t: {"--depth": _npy(t, "d.npy", -_depth_m())}, ["--depth", "negative"]),
    ("depth npy millimetres", lambda t: {"--depth": _npy(t, "d.npy", _depth_m() * 1000)}, ["--depth", "millimetres"]),
    ("depth npy all NaN", lambda t: {"--depth": _npy(t, "d.npy", np.full((120, 160), np.nan, np.float32))}, ["--depth", "no pixel has depth"]),
    ("depth npy object pickle", lambda t: {"--depth": _npy(t, "d.npy", np.array([RunsCode(t / "m")], dtype=object), True)}, ["--depth", "d.npy", "not a readable .npy"]),
    ("depth npy truncated", lambda t: {"--depth": _truncate(_npy(t, "full.npy", _depth_m()), t / "d.npy", 0.5)}, ["--depth", "d.npy"]),
    ("depth other size", lambda t: {"--depth": _npy(t, "d.npy", _depth_m()[:60, :80])}, ["--depth", "80x60"]),
    ("intrinsics three numbers", lambda t: {"--intrinsics": "577.5,577.5,319.5"}, ["--intrinsics", "577.5,577.5,319.5"]),
    ("intrinsics words", lambda t: {"--intrinsics": "a,b,c,d"}, ["--intrinsics", "four numbers"]),
    ("intrinsics zero focal", lambda t: {"--intrinsics": "0,144,79.5,59.5"}, ["--intrinsics", "positive focal"]),
    ("intrinsics NaN", lambda t: {"--intrinsics": "nan,144,79.5,59.5"}, ["--intrinsics", "finite"]),
    ("intrinsics json lacks cy", lambda t: {"--intrinsics": _json(t, "k.json", {"fx": 1, "fy": 1, "cx": 1})}, ["--intrinsics", "k.json", "cy"]),
    ("intrinsics json 2x3", lambda t: {"--intrinsics": _json(t, "k.json", {"K": [[1, 0, 1], [0, 1, 1]]})}, ["--intrinsics", "k.json", "(3, 3)"]),
    ("intrinsics json strings", lambda t: {"--intrinsics": _json(t, "k.json", {"fx": "a", "fy": 1, "cx": 1, "cy": 1})}, ["--intrinsics", "k.json", "numbers"]),
    ("intrinsics json broken", lambda t: {"--intrinsics": _json(t, "k.json", '{"fx": 1,')}, ["--intrinsics", "k.json", "not valid JSON"]),
    ("intrinsics missing file", lambda t: {"--intrinsics": t / "k.json"}, ["--intrinsics", "k.json"]),
    ("masks missing", lambda t: {"--masks": t / "m.png"}, ["--masks", "m.png"]),
    ("masks truncated", lambda t: {"--masks": _truncate(FRAME / "mask.png", t / "m.png")}, ["--masks", "m.png", "not a readable image"]),
    ("masks other size", lambda t: {"--masks": _png(t, "m.png", _mask()[:60, :80])}, ["--masks", "m.png", "80x60"]),
    ("masks all background", lambda t: {"--masks": _png(t, "m.png", np.full((120, 160), 255, np.uint8))}, ["--masks", "m.png", "no instance"]),
    ("mask folder empty", lambda t: {"--masks": (t / "empty").mkdir() or t / "empty"}, ["--masks", "empty", "no .png"]),
    ("mask folder other size", lambda t: {"--masks": (t / "ms").mkdir() or _png(t / "ms", "a.png", np.ones((60, 80), np.uint8)).parent,
                                          "--classes": "can"}, ["--masks", "a.png", "80x60"]),
    ("classes too few", lambda t: {"--classes": "can,bowl"}, ["--classes", "2 given for 3 instances"]),
    ("classes unknown name", lambda t: {"--classes": "can,cup,camera"}, ["--classes", "'cup'", "unknown class"]),
    ("classes id 0", lambda t: {"--classes": ["4", "0", "3"]}, ["--classes", "'0'"]),
    ("classes id 7", lambda t: {"--classes": "4,2,7"}, ["--classes", "'7'"]),
    ("points without segment", lambda t: {"--points": ["10,10"]}, ["--points", "segment"]),
    ("segment without points", lambda t: {"--masks": "segment"}, ["--points"]),
    ("points malformed", lambda t: {"--masks": "segment", "--points": ["10;10"], "--classes": "can"}, ["--points", "10;10"]),
    ("checkpoint missing", lambda t: {"--checkpoint": t / "none.pt"}, ["none.pt", "not found"]),
    ("checkpoint truncated", lambda t: {"--checkpoint": _truncate(SHIPPED_CHECKPOINT, t / "c.pt", 0.2)}, ["c.pt"]),
    ("checkpoint not torch", lambda t: {"--checkpoint": _json(t, "c.pt", "not a checkpoint")}, ["c.pt"]),
]


@pytest.mark.parametrize("case, make, needles", PREDICT_CASES, ids=[c[0] for c in PREDICT_CASES])
def test_predict_rejects(case, make, needles, tmp_path, capfd):
    out = tmp_path / "out"
    expect_cli_error(capfd, predict_script.main, _predict_argv(out, **make(tmp_path)), *needles, out=out)


def test_predict_refuses_an_unwritable_out_before_any_work(tmp_path, capfd):
    (tmp_path / "file").write_text("a file, not a folder")
    expect_cli_error(capfd, predict_script.main, _predict_argv(tmp_path / "file" / "out"), "--out",
                     "not a writable folder")
    expect_cli_error(capfd, predict_script.main, _predict_argv(tmp_path / "file"), "--out", "not a folder")


def test_predict_checkpoint_that_would_run_code_is_refused(tmp_path, capfd):
    marker = tmp_path / "ran"
    torch.save({"config": {}, "model": RunsCode(marker)}, tmp_path / "evil.pt")
    expect_cli_error(capfd, predict_script.main, _predict_argv(tmp_path / "out", **{"--checkpoint": tmp_path / "evil.pt"}),
                     "evil.pt", "weights_only=True", out=tmp_path / "out")
    assert not marker.exists()


def test_predict_point_outside_the_image(tmp_path, capfd):
    pytest.importorskip("ssp_pose.detect", reason="ssp_pose.detect is not in this version")
    expect_cli_error(capfd, predict_script.main,
                     _predict_argv(tmp_path / "out", **{"--masks": "segment", "--points": ["500,10"], "--classes": "can"}),
                     "--points 500,10", "outside the 160x120 image", out=tmp_path / "out")


def test_predict_empty_mask_in_a_folder_is_skipped_with_a_warning(tmp_path):
    folder = tmp_path / "masks"
    folder.mkdir()
    _png(folder, "1.png", np.where(_mask() == 1, 255, 0).astype(np.uint8))
    _png(folder, "2.png", np.zeros((120, 160), np.uint8))  # the detector gave an empty mask
    with pytest.warns(UserWarning, match=r"instance 2 .*2\.png.*no pose"):
        assert predict_script.main([str(a) for a in _predict_argv(tmp_path / "out", **{"--masks": folder, "--classes": "can,mug"})]) == 0
    inst = json.loads((tmp_path / "out" / "poses.json").read_text())["instances"]
    assert [(r["class"], r["valid"], r["score"]) for r in inst] == [("can", True, 1.0), ("mug", False, 0.0)]
    assert inst[1]["T_cam_obj"] is None and inst[1]["n_points"] == 0


def test_predict_cli_prints_one_line_and_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "predict.py"),
                           *map(str, _predict_argv(tmp_path / "out", **{"--classes": "can,cup,camera"}))],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --classes 'cup': unknown class; expected one of "
                                               "['bottle', 'bowl', 'camera', 'can', 'laptop', 'mug'] or ids 1..6"]
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# ssp_pose.Predictor
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    cfg = Config.from_yaml(ROOT / "configs" / "tiny.yaml")
    path = tmp_path_factory.mktemp("ckpt") / "final.pt"
    torch.save({"config": cfg.to_dict(), "model": SSPPose(cfg).state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def predictor(tiny_checkpoint) -> Predictor:
    return Predictor.from_checkpoint(tiny_checkpoint)


def _frame(h=48, w=64, k=2):
    rng = np.random.default_rng(0)
    depth = np.full((h, w), 700, np.uint16)
    masks = np.zeros((k, h, w), bool)
    for i in range(k):
        masks[i, 10:30, 5 + 25 * i: 25 + 25 * i] = True
    K = np.array([[60.0, 0, w / 2], [0, 60, h / 2], [0, 0, 1]])
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth, masks, np.array([4, 1]), K


PREDICTOR_CASES = [
    ("depth float metres", lambda f: {"depth_mm": f["depth_mm"] / 1000.0}, "depth_mm"),
    ("depth 3-d", lambda f: {"depth_mm": f["depth_mm"][..., None]}, "depth_mm"),
    ("depth list", lambda f: {"depth_mm": f["depth_mm"].tolist()}, "depth_mm"),
    ("rgb other size", lambda f: {"rgb": f["rgb"][:20]}, "rgb"),
    ("rgb float", lambda f: {"rgb": f["rgb"] / 255.0}, "rgb"),
    ("masks uint8", lambda f: {"masks": f["masks"].astype(np.uint8)}, "masks"),
    ("masks other size", lambda f: {"masks": f["masks"][:, :20]}, "masks"),
    ("masks 2-d", lambda f: {"masks": f["masks"][0]}, "masks"),
    ("class ids too few", lambda f: {"class_ids": [4]}, "class_ids"),
    ("class id 0", lambda f: {"class_ids": [0, 1]}, "class_ids"),
    ("class id 7", lambda f: {"class_ids": [4, 7]}, "class_ids"),
    ("class ids float", lambda f: {"class_ids": [4.0, 1.0]}, "class_ids"),
    ("class ids names", lambda f: {"class_ids": ["can", "bottle"]}, "class_ids"),
    ("K 2x3", lambda f: {"K": f["K"][:2]}, "K"),
    ("K NaN", lambda f: {"K": np.where(np.eye(3, dtype=bool), np.nan, f["K"])}, "K"),
    ("K ragged", lambda f: {"K": [[60, 0, 32], [0, 60], [0, 0, 1]]}, "K"),
    ("K zero focal", lambda f: {"K": np.diag([0.0, 60.0, 1.0])}, "K"),
    ("K skew", lambda f: {"K": f["K"] + np.array([[0, 1.0, 0], [0, 0, 0], [0, 0, 0]])}, "K"),
    ("K principal point outside", lambda f: {"K": f["K"] + np.array([[0, 0, -5000.0], [0, 0, 0], [0, 0, 0]])}, "K"),
    ("scores NaN", lambda f: {"scores": [np.nan, 1.0]}, "scores"),
    ("scores too many", lambda f: {"scores": [1.0, 1.0, 1.0]}, "scores"),
]


@pytest.mark.parametrize("case, change, name", PREDICTOR_CASES, ids=[c[0] for c in PREDICTOR_CASES])
def test_predictor_predict_rejects(case, change, name, predictor):
    rgb, depth, masks, ids, K = _frame()
    frame = {"rgb": rgb, "depth_mm": depth, "masks": masks, "class_ids": ids, "K": K, "scores": None}
    frame.update(change(frame))
    with pytest.raises(ValueError, match=rf"^{name}\b") as e:
        predictor.predict(**frame)
    assert "\n" not in str(e.value)


def test_predictor_keeps_empty_and_one_pixel_masks_without_a_pose(predictor):
    rgb, depth, masks, ids, K = _frame(k=2)
    masks[0] = False
    masks[1] = False
    masks[1, 5, 5] = True
    depth[20, 20] = 0
    res = predictor.predict(rgb, depth, masks, ids, K)
    assert [(r["valid"], r["score"], r["n_pixels"]) for r in res] == [(False, 0.0, 0), (False, 0.0, 1)]
    assert predictor.predict(rgb, depth, masks[:0], np.zeros(0, int), K) == []


def test_predictor_pixels_without_depth_do_not_count(predictor):
    rgb, depth, masks, ids, K = _frame(k=2)
    depth[masks[0]] = 0  # a mask over a hole of the depth sensor
    res = predictor.predict(rgb, depth, masks, ids, K)
    assert [r["valid"] for r in res] == [False, True]
    assert np.all(np.isfinite(res[1]["t"])) and res[1]["t"][2] == pytest.approx(0.7, abs=0.2)


CHECKPOINT_CASES = [
    ("missing", lambda t: t / "none.pt", "not found"),
    ("truncated", lambda t: _truncate(SHIPPED_CHECKPOINT, t / "c.pt", 0.5), "cannot read checkpoint"),
    ("empty", lambda t: _truncate(SHIPPED_CHECKPOINT, t / "c.pt", 0), "c.pt"),
    ("not a dict", lambda t: (torch.save([1, 2], t / "c.pt"), t / "c.pt")[1], "expected a dict"),
    ("state dict of another config", lambda t: (torch.save({"config": Config.from_yaml(ROOT / "configs" / "tiny.yaml").to_dict(),
                                                             "model": {"x": torch.zeros(1)}}, t / "c.pt"), t / "c.pt")[1],
     "does not fit"),
    ("tensor shapes of another config", lambda t: _reshaped(t / "c.pt"), "tensor shapes differ"),
]


def _reshaped(path):
    """The tiny config's state dict with one weight of another shape (a width changed by hand)."""
    cfg = Config.from_yaml(ROOT / "configs" / "tiny.yaml")
    state = SSPPose(cfg).state_dict()
    name = next(k for k, v in state.items() if v.ndim == 2)
    state[name] = torch.zeros(3, 3)
    torch.save({"config": cfg.to_dict(), "model": state}, path)
    return path


@pytest.mark.parametrize("device, needle", [("banana", "not a torch device"), ("cuda", "CUDA is not available")])
def test_predictor_refuses_a_device_it_cannot_use(device, needle):
    if device == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    cfg = Config.from_yaml(ROOT / "configs" / "tiny.yaml")
    with pytest.raises(ValueError, match=needle):
        Predictor(SSPPose(cfg), cfg, device=device)


@pytest.mark.parametrize("case, make, needle", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_checkpoint_reader_rejects(case, make, needle, tmp_path):
    expect_reader_error(Predictor.from_checkpoint, make(tmp_path), needle, tmp_path)


def test_checkpoint_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "ran"
    torch.save({"config": {}, "model": {"w": torch.zeros(1)}, "extra": RunsCode(marker)}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="weights_only=True"):
        Predictor.from_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()


# --------------------------------------------------------------------------------------------
# Readers: labels, model points, mug meta, result pickles
# --------------------------------------------------------------------------------------------

def _label(n=2) -> dict:
    return {"class_ids": [4, 1][:n], "bboxes": np.array([[1, 1, 5, 5], [2, 2, 9, 9]][:n], np.int32),
            "scales": np.full(n, 0.2, np.float32), "rotations": np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
            "translations": np.tile(np.float32([0, 0, 0.6]), (n, 1)), "instance_ids": [1, 2][:n],
            "model_list": ["a", "b"][:n], "size": np.tile([0.4, 0.8, 0.4], (n, 1)),
            "poses": np.tile(np.eye(4, dtype=np.float32), (n, 1, 1)), "handle_visibility": np.ones(n, np.int64)}


def _pickle(path: Path, obj) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=3))
    return path


LABEL_CASES = [
    ("missing", lambda t: t / "none_label.pkl", "not found"),
    ("empty", lambda t: _truncate(_pickle(t / "x.pkl", _label()), t / "l.pkl", 0), "empty or truncated"),
    ("truncated", lambda t: _truncate(_pickle(t / "x.pkl", _label()), t / "l.pkl", 0.5), "corrupt pickle"),
    ("not a pickle", lambda t: _json(t, "l.pkl", "class_ids: [1]"), "corrupt pickle"),
    ("a list", lambda t: _pickle(t / "l.pkl", [1, 2]), "expected a dict"),
    ("keys missing", lambda t: _pickle(t / "l.pkl", {"class_ids": [1]}), "lacks keys"),
    ("lengths differ", lambda t: _pickle(t / "l.pkl", {**_label(), "model_list": ["a"]}), "'model_list'"),
    ("would run code", lambda t: _pickle(t / "l.pkl", {**_label(), "x": RunsCode(t / "ran")}), "refused"),
]


@pytest.mark.parametrize("case, make, needle", LABEL_CASES, ids=[c[0] for c in LABEL_CASES])
def test_label_reader_rejects(case, make, needle, tmp_path):
    expect_reader_error(nocs_io.read_label, make(tmp_path), needle, tmp_path)


@pytest.mark.parametrize("value, needle", [
    ([1, 2], "expected a dict"),
    ({"m1": np.zeros((10, 2))}, "'m1'"),
    ({"m1": np.full((10, 3), np.nan)}, "'m1'"),
    ({"m1": "points"}, "'m1'"),
    ({"m1": [[0, 0, 0], [1, 1]]}, "'m1'"),
])
def test_model_points_reader_rejects(value, needle, tmp_path):
    expect_reader_error(nocs_io.read_model_points, _pickle(tmp_path / "camera_test.pkl", value), needle, tmp_path)


def test_model_and_mug_meta_pickles_that_would_run_code_are_refused(tmp_path):
    marker = tmp_path / "ran"
    for reader, name in ((nocs_io.read_model_points, "camera_test.pkl"), (nocs_io.read_mug_meta, "mug_meta.pkl")):
        path = _pickle(tmp_path / name, {"m1": RunsCode(marker)})
        with pytest.raises(ValueError, match=rf"^{path}: refused: .*system"):
            reader(path)
    assert not marker.exists()


def _result(**over) -> dict:
    r = {"gt_class_ids": np.array([4]), "gt_RTs": np.eye(4)[None], "gt_scales": np.array([[0.4, 0.8, 0.4]]),
         "gt_handle_visibility": np.ones(1), "pred_class_ids": np.array([4]),
         "pred_bboxes": np.array([[1, 1, 5, 5]]), "pred_RTs": np.eye(4)[None],
         "pred_scales": np.array([[0.4, 0.8, 0.4]]), "pred_scores": np.ones(1)}
    r.update(over)
    return r


RESULT_CASES = [
    ("empty folder", lambda t: (t / "res").mkdir() or t / "res", "holds no results_"),
    ("missing", lambda t: t / "results_x.pkl", "no such result file"),
    ("truncated", lambda t: _truncate(_pickle(t / "a.pkl", _result()), t / "results_x.pkl", 0.5), "corrupt pickle"),
    ("NaN pose", lambda t: _pickle(t / "results_x.pkl", _result(pred_RTs=np.full((1, 4, 4), np.nan))), "pred_RTs contains non-finite"),
    ("inf scale", lambda t: _pickle(t / "results_x.pkl", _result(gt_scales=np.full((1, 3), np.inf))), "gt_scales contains non-finite"),
    ("unknown class", lambda t: _pickle(t / "results_x.pkl", _result(gt_class_ids=np.array([9]))), "ids [9]"),
    ("wrong shape", lambda t: _pickle(t / "results_x.pkl", _result(pred_RTs=np.eye(3)[None])), "pred_RTs must have shape"),
    ("rows differ", lambda t: _pickle(t / "results_x.pkl", _result(pred_scores=np.ones(2))), "pred_scores has 2 rows"),
    ("a string", lambda t: _pickle(t / "results_x.pkl", "results"), "expected a dict or a list"),
    ("would run code", lambda t: _pickle(t / "results_x.pkl", _result(image_path=RunsCode(t / "ran"))), "refused"),
]


@pytest.mark.parametrize("case, make, needle", RESULT_CASES, ids=[c[0] for c in RESULT_CASES])
def test_result_reader_rejects(case, make, needle, tmp_path):
    expect_reader_error(load_results, make(tmp_path), needle, tmp_path)


# --------------------------------------------------------------------------------------------
# scripts/eval.py
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def nocs_data(tmp_path_factory) -> Path:
    """A two-frame test split in the NOCS layout, 80 x 60."""
    root = tmp_path_factory.mktemp("bad_eval_data")
    cfg = GenerateConfig.from_dict({"scene": {"image_width": 80, "image_height": 60,
                                              "intrinsics": [72.1875, 72.1875, 39.5, 29.5],
                                              "num_objects": [2, 2], "num_distractors": [0, 0],
                                              "camera_distance_m": [0.45, 0.6]}})
    run(root, num_scenes=1, frames_per_scene=2, seed=5, split="test", config=cfg, progress=False)
    return root


def _frame_file(data: Path, frame: str, suffix: str) -> Path:
    return data / "CAMERA" / "test" / "00000" / f"{frame}_{suffix}"


def _relabel(path: Path, **over) -> Path:
    label = nocs_io.read_label(path)
    label.update({k: v(label) for k, v in over.items()})
    nocs_io.write_label(path, label)
    return path


# Each case breaks the *second* frame, so a partial output would show as frame 1's result pickle.
EVAL_CASES = [
    ("label NaN pose", lambda d: _relabel(_frame_file(d, "0001", "label.pkl"),
                                          poses=lambda l: np.where(np.eye(4, dtype=bool), np.nan, l["poses"])),
     ["0001_label.pkl", "NaN"]),
    ("label unknown class", lambda d: _relabel(_frame_file(d, "0001", "label.pkl"),
                                               class_ids=lambda l: np.array([9] + list(l["class_ids"][1:]))),
     ["0001_label.pkl", "class ids [9]"]),
    ("label truncated", lambda d: _truncate(_frame_file(d, "0001", "label.pkl"), _frame_file(d, "0001", "label.pkl")),
     ["0001_label.pkl", "corrupt pickle"]),
    ("label would run code", lambda d: _pickle(_frame_file(d, "0001", "label.pkl"), {"x": RunsCode(d / "ran")}),
     ["0001_label.pkl", "refused"]),
    ("label missing", lambda d: _frame_file(d, "0001", "label.pkl").unlink(), ["0001_label.pkl", "not found"]),
    ("depth truncated", lambda d: _truncate(_frame_file(d, "0001", "depth.png"), _frame_file(d, "0001", "depth.png")),
     ["0001_depth.png"]),
    ("depth 8-bit", lambda d: cv2.imwrite(str(_frame_file(d, "0001", "depth.png")), np.full((60, 80), 7, np.uint8)),
     ["0001_depth.png", "unsupported depth image"]),
    ("depth a colour picture", lambda d: cv2.imwrite(str(_frame_file(d, "0001", "depth.png")),
                                                     cv2.imread(str(_frame_file(d, "0001", "color.png")))),
     ["0001_depth.png", "colour picture"]),
    ("list entry leaving the root", lambda d: (d / "CAMERA" / "test_list.txt").write_text("../../elsewhere/0000\n"),
     ["test_list.txt", "leads out"]),
    ("mask other size", lambda d: cv2.imwrite(str(_frame_file(d, "0001", "mask.png")), np.full((30, 40), 255, np.uint8)),
     ["0001", "differ in size"]),
    ("colour missing", lambda d: _frame_file(d, "0001", "color.png").unlink(), ["0001_color.png", "not found"]),
    ("list missing", lambda d: (d / "CAMERA" / "test_list.txt").unlink(), ["test_list.txt", "not found"]),
]


@pytest.mark.parametrize("case, breaks, needles", EVAL_CASES, ids=[c[0] for c in EVAL_CASES])
def test_eval_rejects_bad_data_and_writes_nothing(case, breaks, needles, nocs_data, tiny_checkpoint, tmp_path, capfd):
    data = tmp_path / "data"
    shutil.copytree(nocs_data, data)
    breaks(data)
    out = tmp_path / "out"
    expect_cli_error(capfd, eval_script.main, ["--checkpoint", tiny_checkpoint, "--data", data, "--out", out],
                     *needles, out=out)
    assert not (data / "ran").exists()


def test_eval_rejects_bad_arguments(nocs_data, tiny_checkpoint, tmp_path, capfd):
    out = tmp_path / "out"
    base = ["--checkpoint", tiny_checkpoint, "--data", nocs_data, "--out", out]
    expect_cli_error(capfd, eval_script.main, base + ["--limit", "0"], "--limit", out=out)
    expect_cli_error(capfd, eval_script.main, base + ["--threads", "0"], "--threads", out=out)
    expect_cli_error(capfd, eval_script.main, base + ["--masks", tmp_path / "none"], "--masks", out=out)
    (tmp_path / "file").write_text("x")
    expect_cli_error(capfd, eval_script.main, base[:-1] + [tmp_path / "file" / "out"], "--out", "not a writable folder")
    expect_cli_error(capfd, eval_script.main, ["--checkpoint", tmp_path / "none.pt", "--data", nocs_data, "--out", out],
                     "none.pt", out=out)
    det = _pickle(tmp_path / "results_test_00000_0000.pkl", {"masks": np.zeros((5, 5, 1), bool), "class_ids": [4],
                                                             "scores": [1.0], "rois": [[0, 0, 5, 5]]})
    expect_cli_error(capfd, eval_script.main, base + ["--masks", det, "--limit", "1"], str(det), "'masks' must be", out=out)


def test_eval_scoring_results_that_would_run_code_refuses_them(tmp_path, capfd):
    marker = tmp_path / "ran"
    folder = tmp_path / "theirs"
    folder.mkdir()
    _pickle(folder / "results_a.pkl", _result())
    evil = _pickle(folder / "results_b.pkl", _result(image_path=RunsCode(marker)))
    out = tmp_path / "out"
    expect_cli_error(capfd, eval_script.main, ["--results", folder, "--out", out], str(evil), "refused",
                     "posix.system", out=out)
    assert not marker.exists()
    _pickle(evil, _result(pred_RTs=np.full((1, 4, 4), np.inf)))
    expect_cli_error(capfd, eval_script.main, ["--results", folder, "--out", out], str(evil), "non-finite", out=out)


def test_eval_cli_prints_one_line_and_no_traceback(tmp_path):
    (tmp_path / "results_a.pkl").write_bytes(b"\x80\x03not really a pickle")
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "eval.py"), "--results",
                           str(tmp_path / "results_a.pkl"), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'results_a.pkl'}: corrupt pickle"), lines
    assert _files(tmp_path / "out") == []


# --------------------------------------------------------------------------------------------
# simdata.utils.pickles: what the formats hold loads, nothing else does
# --------------------------------------------------------------------------------------------

ALLOWED_CONTENT = [np.arange(5.0), np.float32(3), np.int64(-2), np.bool_(True), np.array(["a", "bc"]),
                   np.zeros((2, 3), dtype=[("a", "<i4"), ("b", "f8")]), np.array([1, "x"], dtype=object),
                   np.dtype("f4"), {1, 2}, frozenset([3]), complex(1, 2), bytearray(b"ab"), b"xy", range(3),
                   slice(1, 2), {"k": [1, 2.0, None, (True, "s")]}]


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_safe_pickles_read_what_the_formats_hold(protocol):
    from simdata.utils import pickles

    for obj in ALLOWED_CONTENT:
        back = pickles.loads(pickle.dumps(obj, protocol=protocol))
        assert type(back) is type(obj)
        if isinstance(obj, np.ndarray):
            np.testing.assert_array_equal(back, obj)
        else:
            assert back == obj


def test_safe_pickles_read_numpy1_names_without_a_warning(recwarn):
    from simdata.utils import pickles

    data = nocs_io.dumps_pickle({"poses": np.eye(4, dtype=np.float32)[None], "scales": np.float32(0.2)})
    assert b"numpy.core.multiarray" in data and b"numpy._core" not in data  # NumPy 1.x names
    back = pickles.loads(data)
    np.testing.assert_array_equal(back["poses"], np.eye(4)[None])
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)]


@pytest.mark.parametrize("module, name", [("os", "system"), ("posix", "system"), ("builtins", "eval"),
                                          ("builtins", "getattr"), ("subprocess", "Popen"), ("numpy", "load"),
                                          ("numpy", "frombuffer"), ("torch", "load"), ("numpy.dtypes", "os")])
def test_safe_pickles_refuse_any_other_global(module, name, tmp_path):
    from simdata.utils import pickles

    path = tmp_path / "x.pkl"
    path.write_bytes(f"c{module}\n{name}\n(S'true'\ntR.".encode())  # protocol 0: module.name('true')
    with pytest.raises(pickles.UnsafePickleError, match=rf"^{path}: refused: .*{module}\.{name}"):
        pickles.load(path)


@pytest.mark.parametrize("script, argv, needle", [
    ("predict", ["--rgb", "x.png"], "the following arguments are required: --depth"),
    ("predict", ["--seed", "one"], "argument --seed: invalid int value: 'one'"),
    ("eval", ["--out", "o"], "one of the arguments --checkpoint --results is required"),
    ("eval", ["--results", "r", "--out", "o", "--iou-mode", "box"], "argument --iou-mode: invalid choice"),
])
def test_usage_mistakes_are_one_line_too(script, argv, needle, capfd):
    main = {"predict": predict_script.main, "eval": eval_script.main}[script]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err


@pytest.mark.parametrize("change, needle", [
    (lambda l: l.update(poses=np.full((2, 4, 4), np.inf)), "the poses of instance(s) [1, 2] hold NaN or inf"),
    (lambda l: (l.pop("poses"), l.update(translations=np.array([[0, 0, 0.6], [np.nan, 0, 0.6]]))),
     "the scales / rotations / translations of instance(s) [2] hold NaN or inf"),
    (lambda l: l.update(class_ids=[4, 0]), "label class ids [0] are not object classes 1..6"),
    (lambda l: l.update(size=np.array([[0.4, 0.8, 0.4], [0.4, -1, 0.4]])), "the size of instance(s) [2]"),
    (lambda l: l.update(bboxes=[[1, 2, 3], [1, 2, 3]]), "label['bboxes'] must hold 2 numeric entries of shape (4,)"),
    (lambda l: l.pop("size"), "label has no 'size'"),
])
def test_ground_truth_from_a_bad_label_names_the_label(change, needle):
    from ssp_pose.evaluate import ground_truth_from_label

    label = _label()
    change(label)
    with pytest.raises(ValueError) as e:
        ground_truth_from_label(label, "scene/0001_label.pkl")
    assert str(e.value).startswith("scene/0001_label.pkl: ") and needle in str(e.value), str(e.value)
