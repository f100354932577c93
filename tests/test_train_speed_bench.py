"""bench/train_speed.py prints the training-step ratio to the default baseline commit: the
baseline tree is exported from the clone's git history (or named as a folder or revision)."""
import subprocess
import sys
from pathlib import Path

import pytest

from _scripts import generate_frames, load_script

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench" / "train_speed.py"


def _bench():
    return load_script("train_speed", "train_speed_bench", folder="bench")


def _has_revision(rev: str) -> bool:
    try:
        return subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{rev}^{{commit}}"],
                              capture_output=True).returncode == 0
    except FileNotFoundError:
        return False


def test_baseline_argument_resolves_to_a_tree(tmp_path):
    bench = _bench()
    assert bench.resolve_baseline("none", tmp_path) == (None, "--baseline none")
    (tmp_path / "not_a_checkout").mkdir()
    with pytest.raises(ValueError, match="not_a_checkout.*no ssp_pose/model.py"):
        bench.resolve_baseline(str(tmp_path / "not_a_checkout"), tmp_path)
    with pytest.raises(ValueError, match="no-such-revision"):
        bench.resolve_baseline("no-such-revision", tmp_path / "x")
    if not _has_revision("HEAD"):
        pytest.skip("not a git clone: no revision to export")
    tree, name = bench.resolve_baseline("HEAD", tmp_path / "head")
    assert name == "revision HEAD"
    assert (tree / "ssp_pose" / "model.py").read_bytes() == subprocess.run(
        ["git", "-C", str(REPO), "show", "HEAD:ssp_pose/model.py"], capture_output=True, check=True).stdout
    assert bench.resolve_baseline(str(tree), tmp_path) == (tree.resolve(), str(tree))


@pytest.mark.skipif(not _has_revision(_bench().BASELINE_COMMIT),
                    reason="the baseline commit is not in this clone (shallow, or no git)")
def test_default_run_prints_the_ratio_to_the_code_before_the_issue(tmp_path):
    bench = _bench()
    tree, name = bench.resolve_baseline(None, tmp_path)
    assert bench.BASELINE_COMMIT[:7] in name
    assert not (tree / "ssp_pose" / "ensemble.py").exists()  # the earlier code, not this tree's
    data = generate_frames(tmp_path, "train", scenes=1, frames=2, seed=0)
    out = subprocess.run([sys.executable, str(BENCH), "--config", str(REPO / "configs" / "tiny.yaml"),
                          "--data", str(data), "--steps", "1", "--rounds", "1", "--repeats", "1",
                          "--device", "cpu", "--threads", "1"], capture_output=True, text=True, cwd=str(tmp_path))
    assert out.returncode == 0, out.stderr
    step = next(line for line in out.stdout.splitlines() if line.startswith("step  :"))
    assert f"the baseline commit ({bench.BASELINE_COMMIT[:7]})" in step
    ratio = float(step.split("):")[-1].split("x")[0])
    assert ratio > 0


def test_bad_baseline_is_one_line_exit_2(tmp_path):
    out = subprocess.run([sys.executable, str(BENCH), "--config", str(REPO / "configs" / "tiny.yaml"),
                          "--baseline", "no-such-revision", "--device", "cpu"],
                         capture_output=True, text=True, cwd=str(tmp_path))
    assert out.returncode == 2
    assert "no-such-revision" in out.stderr.strip().splitlines()[-1]


def test_bf16_line_times_both_precisions_on_one_batch():
    import torch
    from test_model import make_batch
    from ssp_pose.config import Config

    bench = _bench()
    cfg = Config.from_yaml(REPO / "configs" / "tiny.yaml")
    batch = make_batch(b=4, n=cfg.model.n_points, m=cfg.model.n_prior_points)
    line = bench.bench_bf16(cfg, batch, torch.device("cpu"), steps=1, rounds=1)
    assert line.startswith("bf16  :") and "fp32 eager" in line and "config tiny" in line
    assert float(line.split("eager:")[1].split("x")[0]) > 0
