"""Every path that loads a checkpoint reads it with torch.load(weights_only=True): a file whose
pickle would run code (a ``__reduce__`` that touches a marker file) is refused before anything is
called, with one line naming the file, exit status 2, and nothing written. The hostile files are
real checkpoints of their kind (config and weights intact) with one object added.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from ssp_pose.config import Config
from ssp_pose.infer import Predictor
from ssp_pose.model import SSPPose
from _scripts import generate_frames, load_script, one_torch_thread  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"
SETS = ["--set", "model.n_points=128", "--set", "model.n_prior_points=256", "--set", "train.steps_per_epoch=2",
        "--set", "train.epochs=2", "--set", "train.num_workers=0"]
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")


class RunsCode:
    """Unpickling this runs ``touch MARKER`` (what a malicious pickle does)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else {}


def _one_error_line(capfd, *needles: str) -> str:
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: " in err[0] and "Traceback" not in err[0], err
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    return err[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    generate_frames(root, "train", scenes=1, frames=1, seed=0)
    return generate_frames(root, "test", scenes=1, frames=1, seed=1)


@pytest.fixture(scope="module")
def run(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("hostile_run") / "run"
    train = load_script("train", "train_hostile")
    assert train.main(["--config", str(TINY), "--data", str(data), "--out", str(out), "--no-progress",
                       "--max-steps", "1", *SETS]) == 0
    return out


def _hostile(src: Path, dst: Path, marker: Path) -> Path:
    ckpt = torch.load(src, weights_only=True)
    ckpt["extra"] = RunsCode(marker)
    torch.save(ckpt, dst)
    return dst


def test_resume_refuses_a_hostile_last_pt(run, data, tmp_path, capfd):
    folder = tmp_path / "sent_to_me"
    folder.mkdir()
    for f in run.iterdir():
        if f.is_file() and f.name != "final.pt":
            (folder / f.name).write_bytes(f.read_bytes())
    marker = tmp_path / "ran"
    _hostile(run / "last.pt", folder / "last.pt", marker)
    before = _files(folder)
    train = load_script("train", "train_hostile")
    capfd.readouterr()
    assert train.main(["--config", str(TINY), "--data", str(data), "--out", str(folder), "--no-progress",
                       "--max-steps", "2", "--resume", *SETS]) == 2
    _one_error_line(capfd, "--resume", "last.pt", "weights_only=True")
    assert not marker.exists()
    assert _files(folder) == before


def test_init_refuses_a_hostile_checkpoint(run, data, tmp_path, capfd):
    marker = tmp_path / "ran"
    evil = _hostile(run / "final.pt", tmp_path / "evil.pt", marker)
    train = load_script("train", "train_hostile")
    capfd.readouterr()
    assert train.main(["--config", str(TINY), "--data", str(data), "--out", str(tmp_path / "warm"), "--no-progress",
                       "--max-steps", "1", "--init", str(evil), *SETS]) == 2
    _one_error_line(capfd, "--init", "evil.pt")
    assert not marker.exists() and not (tmp_path / "warm").exists()


def test_predictor_and_eval_refuse_a_hostile_checkpoint(run, data, tmp_path, capfd):
    marker = tmp_path / "ran"
    evil = _hostile(run / "final.pt", tmp_path / "evil.pt", marker)
    with pytest.raises(ValueError, match="weights_only=True") as e:
        Predictor.from_checkpoint(evil)
    assert "\n" not in str(e.value)
    eval_script = load_script("eval", "eval_hostile")
    out = tmp_path / "eval"
    capfd.readouterr()
    assert eval_script.main(["--checkpoint", str(evil), "--data", str(data), "--out", str(out)]) == 2
    _one_error_line(capfd, "evil.pt", "weights_only=True")
    assert not marker.exists() and [p for p in out.rglob("*") if p.is_file()] == []


def test_predict_refuses_a_hostile_checkpoint(run, tmp_path, capfd):
    marker = tmp_path / "ran"
    evil = _hostile(run / "final.pt", tmp_path / "evil.pt", marker)
    frame = REPO / "tests" / "data" / "rgbd_frame"
    predict = load_script("predict", "predict_hostile")
    out = tmp_path / "out"
    capfd.readouterr()
    assert predict.main(["--rgb", str(frame / "color.png"), "--depth", str(frame / "depth.png"), "--intrinsics",
                         str(frame / "intrinsics.json"), "--masks", str(frame / "mask.png"), "--classes",
                         "can,bowl,camera", "--checkpoint", str(evil), "--out", str(out)]) == 2
    _one_error_line(capfd, "evil.pt", "weights_only=True")
    assert not marker.exists() and _files(out) == {}


def test_demo_refuses_a_hostile_or_truncated_checkpoint_before_any_work(run, tmp_path, capfd):
    marker = tmp_path / "ran"
    evil = _hostile(run / "final.pt", tmp_path / "evil.pt", marker)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((run / "final.pt").read_bytes()[:2000])
    demo = load_script("demo", "demo_hostile")
    for ckpt, needle in ((evil, "weights_only=True"), (truncated, "truncated.pt")):
        out = tmp_path / f"demo_{ckpt.stem}"
        capfd.readouterr()
        with pytest.raises(SystemExit) as e:
            demo.main(["--out", str(out), "--checkpoint", str(ckpt)])
        assert e.value.code == 2
        _one_error_line(capfd, "--checkpoint", str(ckpt), needle)
        assert not out.exists()
    assert not marker.exists()


def _eval_folder(tmp_path: Path, data: Path) -> Path:
    ev = tmp_path / "eval"
    ev.mkdir()
    row = {m: 10.0 for m in METRICS}
    (ev / "metrics.json").write_text(json.dumps({"data": str(data), "split": "test", "n_images": 1,
                                                 "n_gt": {"can": 1}, "mean": row, "per_class": {"can": row}}))
    return ev


def test_ship_model_refuses_a_hostile_checkpoint_and_writes_nothing(run, data, tmp_path, capfd):
    marker = tmp_path / "ran"
    ev = _eval_folder(tmp_path, data)
    ship = load_script("ship_model", "ship_model_hostile")
    out = tmp_path / "shipped"
    out.mkdir()
    (out / "ssp_pose_d_cpu.pt").write_bytes(b"the shipped model")
    # --checkpoint FILE
    evil = _hostile(run / "final.pt", tmp_path / "evil.pt", marker)
    capfd.readouterr()
    assert ship.main(["--checkpoint", str(evil), "--data", str(data), "--eval", str(ev), "--out", str(out)]) == 2
    _one_error_line(capfd, "--checkpoint", "evil.pt", "weights_only=True")
    # --run RUN (its final.pt)
    hostile_run = tmp_path / "hostile_run"
    hostile_run.mkdir()
    for f in run.iterdir():
        if f.is_file():
            (hostile_run / f.name).write_bytes(f.read_bytes())
    _hostile(run / "final.pt", hostile_run / "final.pt", marker)
    assert ship.main(["--run", str(hostile_run), "--data", str(data), "--eval", str(ev), "--out", str(out)]) == 2
    _one_error_line(capfd, "--run", "final.pt", "weights_only=True")
    assert not marker.exists()
    assert _files(out) == {"ssp_pose_d_cpu.pt": b"the shipped model"}


def test_a_fresh_tiny_checkpoint_still_loads(tmp_path):
    """Control: the same loaders take a plain checkpoint (tensors, numbers, strings, containers)."""
    cfg = Config.from_yaml(TINY)
    torch.save({"config": cfg.to_dict(), "model": SSPPose(cfg).state_dict()}, tmp_path / "plain.pt")
    assert Predictor.from_checkpoint(tmp_path / "plain.pt") is not None
