"""Bad input to scripts/ship_model.py: every input is read and checked before anything is
replaced (a malformed metrics.json leaves the shipped checkpoint and its card as they were), and
--name cannot leave --out. One line, exit 2."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ssp_pose.config import Config
from ssp_pose.model import SSPPose
from _bad_input import expect_refusal, files_under  # noqa: E402
from _scripts import load_script  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")
ship = load_script("ship_model", "ship_model_bad_input")


@pytest.fixture
def inputs(tmp_path):
    """A shipped-style checkpoint with a history (no run folder needed), a data root's meta.json,
    an eval folder, and an --out holding the current shipped files."""
    cfg = Config.from_yaml(REPO / "configs" / "tiny.yaml")
    ckpt = tmp_path / "cal.pt"
    torch.save({"config": cfg.to_dict(), "model": SSPPose(cfg).state_dict(), "step": 1,
                "history": [{"run": "r", "steps": 1, "seed": 0, "batch_size": 2, "hours": 0.0}],
                "training_data": {"frames": 1, "observations": 1, "distinct_shapes": 1, "seed": 0,
                                  "code_version": "x"}}, ckpt)
    data = tmp_path / "data"
    data.mkdir()
    (data / "meta.json").write_text(json.dumps({"splits": {"train": {"seed": 0}}}))
    ev = tmp_path / "eval"
    ev.mkdir()
    row = {m: 10.0 for m in METRICS}
    (ev / "metrics.json").write_text(json.dumps({"data": str(data), "split": "test", "n_images": 1, "n_gt": {"can": 1},
                                                 "mean": row, "per_class": {"can": row, "mug": "absent"}}))
    out = tmp_path / "shipped"
    out.mkdir()
    for name in ("ssp_pose_d_cpu.pt", "MODEL_CARD.md", "curves.png"):
        (out / name).write_bytes(b"the current " + name.encode())
    return ["--checkpoint", ckpt, "--data", data, "--eval", ev, "--out", out], ev, out


def test_a_good_reship_writes_the_files(inputs):
    argv, _, out = inputs
    assert ship.main([str(a) for a in argv]) == 0
    assert "# Model card" in (out / "MODEL_CARD.md").read_text()
    assert torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)["history"][0]["run"] == "r"


@pytest.mark.parametrize("name", ["../../ESCAPED", "/tmp/abs", "..", "sub/name", ".hidden"])
def test_a_name_cannot_leave_out(name, inputs, tmp_path, capfd):
    argv, _, out = inputs
    before = files_under(tmp_path)
    expect_refusal(capfd, ship.main, [*argv, "--name", name], "--name", repr(name))
    assert files_under(tmp_path) == before
    assert not (tmp_path.parent / "ESCAPED.pt").exists() and not (tmp_path / "ESCAPED.pt").exists()


@pytest.mark.parametrize("doc, needle", [
    ([1, 2], "not a JSON object"),
    ({"data": "d", "split": "test", "n_images": 1, "n_gt": {"can": 1}, "mean": {"IoU25": 1.0}, "per_class": {}},
     "'mean' has no number for IoU50"),
    ({"data": "d", "split": "test", "n_images": 1, "n_gt": {"can": 1}, "mean": {m: 1.0 for m in METRICS},
      "per_class": ["can"]}, "'per_class' is not an object"),
    ({"data": "d", "split": "test", "n_images": "one", "n_gt": {"can": 1}, "mean": {m: 1.0 for m in METRICS},
      "per_class": {}}, "'n_images' must be an integer"),
    ({"data": "d", "split": "test", "n_images": 1, "n_gt": [1], "mean": {m: 1.0 for m in METRICS},
      "per_class": {}}, "'n_gt'"),
])
def test_a_malformed_metrics_json_replaces_nothing(doc, needle, inputs, capfd):
    argv, ev, out = inputs
    (ev / "metrics.json").write_text(json.dumps(doc))
    expect_refusal(capfd, ship.main, argv, "--eval", "metrics.json", needle, unchanged=out)


def test_a_truncated_checkpoint_replaces_nothing(inputs, tmp_path, capfd):
    argv, _, out = inputs
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(Path(argv[1]).read_bytes()[:500])
    argv = [*argv]
    argv[1] = bad
    expect_refusal(capfd, ship.main, argv, "--checkpoint", "truncated.pt", unchanged=out)
