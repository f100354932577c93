"""Bad input to the smaller commands (rollout.py, compute_prior.py, predict.py's bounds,
pack_data.py): one line naming the argument, exit 2, nothing written; run in process."""
from __future__ import annotations

from pathlib import Path

import pytest

from _bad_input import expect_refusal  # noqa: E402
from _scripts import load_script  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FRAME = REPO / "tests" / "data" / "rgbd_frame"
rollout = load_script("rollout", "rollout_bad_input")
compute_prior = load_script("compute_prior", "compute_prior_bad_input")
predict = load_script("predict", "predict_bad_input_bounds")
pack_data = load_script("pack_data", "pack_data_bad_input_commands")


@pytest.mark.parametrize("extra, needles", [
    (["--noise-rot", "1e300"], ("--noise-rot", "[0, 180]")),
    (["--noise-rot", "-1"], ("--noise-rot",)),
    (["--noise-trans", "1e300"], ("--noise-trans",)),
    (["--workers", "100000"], ("--workers",)),
])
def test_rollout_bounds(extra, needles, tmp_path, capfd):
    expect_refusal(capfd, rollout.main, ["--policy", "noisy", "--episodes", "1", "--out", tmp_path / "out", *extra],
                   *needles)
    assert not (tmp_path / "out").exists()


def test_compute_prior_samples_beyond_memory(tmp_path, capfd):
    msg = expect_refusal(capfd, compute_prior.main, ["--samples", "100000000000", "--out", tmp_path / "p.npy"],
                         "--samples 100000000000", "GiB")
    assert "needs about" in msg and not (tmp_path / "p.npy").exists()


@pytest.mark.parametrize("intrinsics", ["1e308,1e308,80,60", "100,100,1e300,60"])
def test_predict_intrinsics_beyond_any_camera(intrinsics, tmp_path, capfd):
    out = tmp_path / "out"
    expect_refusal(capfd, predict.main, ["--rgb", FRAME / "color.png", "--depth", FRAME / "depth.png",
                                         "--intrinsics", intrinsics, "--masks", FRAME / "mask.png",
                                         "--classes", "can,bowl,camera", "--out", out], "--intrinsics", "at most")
    assert not [p for p in out.rglob("*") if p.is_file()] if out.exists() else True


def test_pack_data_list_entry_leading_out_of_the_root(tmp_path, capfd):
    root = tmp_path / "data"
    (root / "CAMERA").mkdir(parents=True)
    (root / "CAMERA" / "train_list.txt").write_text("/etc/passwd\n")
    expect_refusal(capfd, pack_data.main, ["--data", root, "--out", tmp_path / "pack"], "train_list.txt", "leads out")
    assert not (tmp_path / "pack").exists()
