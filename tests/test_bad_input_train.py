"""Bad input to scripts/train.py: one line naming the argument or file, exit 2, nothing written
(the README's promise), run in process on one generated frame."""
from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from simdata import nocs_io
from _bad_input import expect_refusal  # noqa: E402
from _scripts import generate_frames, load_script, one_torch_thread  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"
SETS = ["--set", "model.n_points=128", "--set", "model.n_prior_points=256", "--set", "train.num_workers=0"]
train = load_script("train", "train_bad_input")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return generate_frames(tmp_path_factory.mktemp("bad_train"), "train", scenes=1, frames=2, seed=0)


def _argv(data: Path, out: Path, *extra) -> list:
    return ["--config", TINY, "--data", data, "--out", out, "--no-progress", "--max-steps", "1", *SETS, *extra]


def _copy(data: Path, dst: Path) -> Path:
    shutil.copytree(data.parent, dst)
    return dst / data.name


def test_out_is_a_file(data, tmp_path, capfd):
    (tmp_path / "file").write_text("mine")
    expect_refusal(capfd, train.main, _argv(data, tmp_path / "file"), "--out", "not a folder", unchanged=tmp_path)


def test_init_with_a_state_dict_that_does_not_fit(data, tmp_path, capfd):
    assert train.main([str(a) for a in _argv(data, tmp_path / "a")]) == 0
    ckpt = torch.load(tmp_path / "a" / "final.pt", weights_only=True)
    key = next(k for k, v in ckpt["model"].items() if v.ndim == 2)
    ckpt["model"][key] = torch.zeros(3, 3)
    torch.save(ckpt, tmp_path / "misfit.pt")
    expect_refusal(capfd, train.main, _argv(data, tmp_path / "b", "--init", tmp_path / "misfit.pt"),
                   "--init", "misfit.pt", "does not fit", key)
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("override, needle", [
    ("model.n_points=100000000", "model.n_points=100000000"),
    ("train.batch_size=10000000", "train.batch_size=10000000"),
])
def test_sizes_beyond_this_machines_memory_are_refused_up_front(override, needle, data, tmp_path, capfd):
    msg = expect_refusal(capfd, train.main, _argv(data, tmp_path / "run", "--set", override), needle, "GiB")
    assert "needs about" in msg
    assert not (tmp_path / "run").exists()


def test_too_many_loader_workers(data, tmp_path, capfd):
    expect_refusal(capfd, train.main, _argv(data, tmp_path / "run", "--num-workers", "100000"), "--num-workers")
    assert not (tmp_path / "run").exists()


def test_a_prior_that_is_an_object_array(data, tmp_path, capfd):
    np.save(tmp_path / "prior.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    msg = expect_refusal(capfd, train.main, _argv(data, tmp_path / "run", "--prior", tmp_path / "prior.npy"),
                         "prior.npy", "object array")
    assert "allow_pickle" not in msg
    assert not (tmp_path / "run").exists()


def test_nan_labels_leave_no_run_folder(data, tmp_path, capfd):
    bad = _copy(data, tmp_path / "nan")
    label = bad / "CAMERA" / "train" / "00000" / "0000_label.pkl"
    d = nocs_io.read_label(label)
    d["scales"] = np.full_like(np.asarray(d["scales"], dtype=np.float64), np.nan)
    label.write_bytes(pickle.dumps(d))
    expect_refusal(capfd, train.main, _argv(bad, tmp_path / "run", "--max-steps", "2"), "NaN")
    assert not (tmp_path / "run").exists()


def test_a_list_entry_leading_out_of_the_root(data, tmp_path, capfd):
    bad = _copy(data, tmp_path / "escape")
    lst = bad / "CAMERA" / "train_list.txt"
    lst.write_text(lst.read_text() + "../../../outside/00000/0000\n")
    expect_refusal(capfd, train.main, _argv(bad, tmp_path / "run"), "train_list.txt", "line 3", "leads out")
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def pack(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bad_pack") / "pack"
    assert load_script("pack_data", "pack_data_bad_input").main(["--data", str(data), "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("change, needles", [
    (lambda m: m.update(image_size=[m["image_size"][0], 0]), ("image_size", "[1, 16384]")),
    (lambda m: m["shards"][0].update(file="/etc/passwd"), ("shard file", "'/etc/passwd'")),
    (lambda m: m["shards"][0].update(file="../other/shard_000.npz"), ("shard file", "'..")),
    (lambda m: m.update(pool=0), ("'pool'",)),
])
def test_a_pack_with_a_bad_manifest(change, needles, pack, tmp_path, capfd):
    bad = tmp_path / "pack"
    shutil.copytree(pack, bad)
    manifest = json.loads((bad / "pack.json").read_text())
    change(manifest)
    (bad / "pack.json").write_text(json.dumps(manifest))
    expect_refusal(capfd, train.main, _argv(bad, tmp_path / "run"), "pack.json", *needles)
    assert not (tmp_path / "run").exists()
