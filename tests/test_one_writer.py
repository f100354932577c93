"""One writer per output, and failed runs leave their folder as they found it.

Generation holds an ``fcntl.flock`` on its split's folder and training one on ``RUN/.lock`` for the
whole run: a second writer is refused at once (one line naming the holder's pid, exit 2). Two
processes are started together on tiny inputs (one 64 x 48 scene of one frame; two steps of
configs/tiny.yaml), and the refusal is also checked against a lock this test holds itself.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from simdata.utils.lock import exclusive_lock
from _scripts import generate_frames, load_script, one_torch_thread  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"
GEN_CONFIG = "scene: {image_width: 64, image_height: 48, intrinsics: [57.75, 57.75, 31.5, 23.5], num_objects: [1, 2]}\n"
TRAIN_SETS = ["--set", "model.n_points=128", "--set", "model.n_prior_points=256", "--set", "train.steps_per_epoch=2",
              "--set", "train.epochs=2", "--set", "train.num_workers=0"]
generate_cli = load_script("generate_scenes", "generate_scenes_one_writer")
train_cli = load_script("train", "train_one_writer")


def _gen_argv(out: Path, cfg: Path, seed: int, *extra) -> list[str]:
    return ["--out", str(out), "--num-scenes", "1", "--frames-per-scene", "1", "--seed", str(seed),
            "--split", "val", "--config", str(cfg), "--quiet", *extra]


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _together(cmds: list[list[str]], with_pids: bool = False):
    """Start every command at once; their results (and pids)."""
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "OMP_NUM_THREADS": "1"}) for c in cmds]
    outs = [p.communicate(timeout=300) for p in procs]
    results = [subprocess.CompletedProcess(p.args, p.returncode, o, e) for p, (o, e) in zip(procs, outs)]
    return (results, [p.pid for p in procs]) if with_pids else results


def _one_won(results, refusals: tuple[str, ...]) -> tuple[int, subprocess.CompletedProcess]:
    """Exactly one exit 0; the other exit 2 with one line: the lock's refusal naming the winner's
    pid, or (if it started after the winner had finished) the refusal of a folder already used."""
    codes = sorted(r.returncode for r in results)
    assert codes == [0, 2], [(r.returncode, r.stderr[-500:]) for r in results]
    winner = next(i for i, r in enumerate(results) if r.returncode == 0)
    loser = results[1 - winner]
    lines = loser.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in loser.stderr, loser.stderr
    assert "another writer" in lines[0] or any(r in lines[0] for r in refusals), lines[0]
    return winner, loser


def test_two_generations_of_one_split_started_together(tmp_path):
    cfg = tmp_path / "gen.yaml"
    cfg.write_text(GEN_CONFIG)
    out = tmp_path / "data"
    script = str(REPO / "scripts" / "generate_scenes.py")
    results, pids = _together([[sys.executable, script, *_gen_argv(out, cfg, seed)] for seed in (0, 5)],
                              with_pids=True)
    winner, loser = _one_won(results, ("already holds scenes",))
    m = re.search(r"process (\d+)", loser.stderr)
    if m:
        assert int(m.group(1)) == pids[winner], (m.group(0), pids)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["splits"]["val"]["seed"] == (0, 5)[winner] and meta["splits"]["val"]["status"] == "complete"
    # the dataset is the winner's alone: byte for byte a generation of its seed by itself
    alone = tmp_path / "alone"
    assert generate_cli.main(_gen_argv(alone, cfg, (0, 5)[winner])) == 0
    a, b = _files(out), _files(alone)
    a.pop("meta.json"), b.pop("meta.json")
    assert a == b


def test_a_generation_is_refused_while_another_holds_its_split(tmp_path, capsys):
    cfg = tmp_path / "gen.yaml"
    cfg.write_text(GEN_CONFIG)
    out = tmp_path / "data"
    (out / "CAMERA" / "val").mkdir(parents=True)
    with exclusive_lock(out / "CAMERA" / "val", "test"):
        assert generate_cli.main(_gen_argv(out, cfg, 0)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"process {os.getpid()}" in err[0] and "--split val" in err[0], err
    assert _files(out) == {}
    # another split of the same root is not held
    with exclusive_lock(out / "CAMERA" / "val", "test"):
        argv = _gen_argv(out, cfg, 0)
        argv[argv.index("val")] = "test"
        assert generate_cli.main(argv) == 0


def test_a_failed_generation_leaves_the_root_as_it_found_it(tmp_path, capsys):
    """A corrupt background image fails the run in its first scene: a fresh split's run takes
    back all it wrote (the root it made included); in a root holding another split, that split
    and meta.json stay byte for byte; a --resume records status failed and keeps its frames."""
    backgrounds = tmp_path / "backgrounds"
    backgrounds.mkdir()
    (backgrounds / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # a PNG header, no image
    bad = tmp_path / "bad.yaml"
    bad.write_text(GEN_CONFIG.rstrip("}\n") + f", background: images, background_dir: {backgrounds}}}\n")
    good = tmp_path / "gen.yaml"
    good.write_text(GEN_CONFIG)
    fresh = tmp_path / "fresh" / "data"
    assert generate_cli.main(_gen_argv(fresh, bad, 0)) == 2
    assert "broken.png" in capsys.readouterr().err
    assert not (tmp_path / "fresh").exists()

    root = tmp_path / "root"
    assert generate_cli.main(_gen_argv(root, good, 0)) == 0
    before = _files(root)
    argv = _gen_argv(root, bad, 0)
    argv[argv.index("val")] = "test"
    assert generate_cli.main(argv) == 2
    capsys.readouterr()
    assert _files(root) == before
    assert sorted(p.name for p in (root / "CAMERA").iterdir()) == ["val", "val_list.txt"]


def test_two_trainings_into_one_folder_started_together(tmp_path):
    data = generate_frames(tmp_path, "train", scenes=1, frames=1, seed=0)
    run = tmp_path / "run"
    script = str(REPO / "scripts" / "train.py")
    cmd = [sys.executable, script, "--config", str(TINY), "--data", str(data), "--out", str(run), "--no-progress",
           "--threads", "1", "--max-steps", "2", *TRAIN_SETS]
    results, pids = _together([cmd + ["--seed", str(s)] for s in (1, 2)], with_pids=True)
    winner, loser = _one_won(results, ("holds a checkpoint", "did not write"))
    m = re.search(r"process (\d+)", loser.stderr)
    if m:  # the lock's refusal names the process that held it
        assert int(m.group(1)) == pids[winner], (m.group(0), pids)
    assert "seed: %d" % (1, 2)[winner] in (run / "config.yaml").read_text()


def test_training_refuses_a_held_folder_and_one_of_other_files(tmp_path, capsys):
    data = generate_frames(tmp_path, "train", scenes=1, frames=1, seed=0)
    base = ["--config", str(TINY), "--data", str(data), "--no-progress", "--max-steps", "2", *TRAIN_SETS]
    run = tmp_path / "run"
    run.mkdir()
    with exclusive_lock(run / ".lock", "test"):
        assert train_cli.main([*base, "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"process {os.getpid()}" in err[0] and f"--out {run}" in err[0], err
    # a folder holding the user's own files is not taken over (and they are not touched)
    mine = tmp_path / "mine"
    mine.mkdir()
    for name, text in (("config.yaml", "my notes"), ("log.csv", "a,b\n"), ("run.json", "{}")):
        (mine / name).write_text(text)
    assert train_cli.main([*base, "--out", str(mine)]) == 2
    err = capsys.readouterr().err
    assert "did not write" in err and "config.yaml" in err and err.count("\n") == 1, err
    assert {p.name: p.read_text() for p in mine.iterdir() if p.name != ".lock"} == {
        "config.yaml": "my notes", "log.csv": "a,b\n", "run.json": "{}"}
    # --out a file
    (tmp_path / "file").write_text("x")
    assert train_cli.main([*base, "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "x"


def test_training_failures_leave_the_folder_and_resume_clears_stray_temporaries(tmp_path, capsys):
    data = generate_frames(tmp_path, "train", scenes=1, frames=1, seed=0)
    base = ["--config", str(TINY), "--data", str(data), "--no-progress", *TRAIN_SETS]
    # a run that fails before its first checkpoint (its --init does not fit) leaves an empty folder empty
    empty = tmp_path / "empty"
    empty.mkdir()
    other = tmp_path / "other"
    assert train_cli.main([*base, "--out", str(other), "--max-steps", "1", "--set", "model.support_num=5"]) == 0
    assert train_cli.main([*base, "--out", str(empty), "--max-steps", "1", "--init", str(other / "final.pt")]) == 2
    assert "model config differs" in capsys.readouterr().err
    assert [p.name for p in empty.iterdir() if p.name != ".lock"] == []
    # killed mid-write: temporaries of the run's own files are removed on --resume, others kept
    run = tmp_path / "run"
    assert train_cli.main([*base, "--out", str(run), "--max-steps", "2", "--ckpt-every", "1"]) == 0
    strays = [run / ".curves.png.k1l2m3.tmp", run / ".last.pt.x9y8.tmp"]
    for f in strays:
        f.write_bytes(b"half")
    (run / "final.pt").unlink()
    assert train_cli.main([*base, "--out", str(run), "--max-steps", "3", "--ckpt-every", "1", "--resume"]) == 0
    assert not any(f.exists() for f in strays)
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]
