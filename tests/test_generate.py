"""simdata.generate / scripts/generate_scenes.py: files agree with labels, determinism, resume, Ray."""
from __future__ import annotations

import json
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import trimesh
import numpy as np
import pytest

from simdata import camera, nocs_io
from simdata.generate import GenerateConfig, run

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"scene": {"image_width": 160, "image_height": 120, "intrinsics": [144.375, 144.375, 79.5, 59.5],
                   "num_objects": [2, 4], "instances_per_category": 50}}


def _config() -> GenerateConfig:
    return GenerateConfig.from_dict(SMALL)


def _digest(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "meta.json":
            out[str(p.relative_to(root))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    result = run(root, num_scenes=2, frames_per_scene=2, seed=3, split="test", config=_config(), progress=False)
    assert result["frames"] == 4
    return root


def _frames(root: Path, split: str):
    for entry in nocs_io.read_list(root / "CAMERA" / f"{split}_list.txt"):
        yield root / "CAMERA" / entry


def test_nocs_and_depth_agree_through_label_pose(dataset):
    """Back-projected clean depth = s R c + t for every instance pixel, read back from the files."""
    K = camera.scale_intrinsics(camera.CAMERA25_K, 0.25)
    mug_meta = nocs_io.read_mug_meta(dataset / "obj_models" / "mug_meta.pkl") if (dataset / "obj_models" / "mug_meta.pkl").exists() else {}
    checked = 0
    for prefix in _frames(dataset, "test"):
        depth = nocs_io.read_depth(f"{prefix}_depth_clean.png").astype(np.float64) / 1000.0
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        coord = nocs_io.read_coord(f"{prefix}_coord.png") - 0.5
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        raw = cv2.imread(f"{prefix}_coord.png", cv2.IMREAD_UNCHANGED)
        assert not raw[mask == 255].any(), "NOCS outside every mask"
        for k, inst in enumerate(label["instance_ids"]):
            sel = (mask == inst) & (depth > 0)
            vs, us = np.nonzero(sel)
            p = camera.backproject_pixels(us, vs, depth[sel], K)
            c = coord[sel]
            s, R, t = label["scales"][k], label["rotations"][k], label["translations"][k]
            if label["class_ids"][k] == 6:  # SPD mug re-labelling: body-centred NOCS
                T0, s0 = mug_meta[label["model_list"][k]]
                c = s0 * (c + T0)
            pred = (s * (R @ c.T)).T + t
            err = np.linalg.norm(pred - p, axis=1)
            # 8-bit NOCS (half a step per axis, scaled by s) plus mm depth quantisation
            tol = s * np.sqrt(3) * 0.5 / 255 + 0.0015
            assert np.percentile(err, 99) < tol, (prefix, inst, err.max(), tol)
            checked += 1
    assert checked > 0


def test_layout_and_public_loader_rules(dataset):
    for prefix in _frames(dataset, "test"):
        text = Path(f"{prefix}_meta.txt").read_text()
        assert text.endswith("\n")
        lines = [line.split(" ") for line in text.splitlines()]
        assert [int(t[0]) for t in lines] == list(range(1, len(lines) + 1))
        assert all(len(t) == 4 for t in lines)
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        assert len(np.unique(mask)) < 20 and (mask == 255).any()
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        for key in ("size", "poses", "handle_visibility"):
            assert len(label[key]) == len(label["class_ids"])
        for line in lines:
            model_dir = dataset / "obj_models" / "test" / line[2] / line[3]
            assert (model_dir / "model.obj").exists() and (model_dir / "bbox.txt").exists()
    models = nocs_io.read_model_points(dataset / "obj_models" / "camera_test.pkl")
    assert all(v.shape == (1024, 3) for v in models.values())
    import json

    meta = json.loads((dataset / "meta.json").read_text())
    assert meta["splits"]["test"]["seed"] == 3 and meta["splits"]["test"]["status"] == "complete"
    assert meta["intrinsics"]["fx"] == 144.375


def test_same_seed_identical_files_and_workers(dataset, tmp_path):
    again = tmp_path / "again"
    run(again, num_scenes=2, frames_per_scene=2, seed=3, split="test", config=_config(), workers=2, progress=False)
    assert _digest(again) == _digest(dataset)


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, str(ROOT / "scripts" / "generate_scenes.py"), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_resume_after_kill_matches_uninterrupted_run(tmp_path):
    import yaml

    cfg = tmp_path / "small.yaml"
    cfg.write_text(yaml.safe_dump(SMALL))
    common = ["--num-scenes", 3, "--frames-per-scene", 2, "--seed", 5, "--split", "val", "--config", cfg, "--quiet"]
    full = tmp_path / "full"
    assert _cli("--out", full, *common).wait(timeout=300) == 0
    killed = tmp_path / "killed"
    proc = _cli("--out", killed, *common)
    deadline = time.time() + 300
    while time.time() < deadline and not list((killed / "CAMERA" / "val").glob("*/0000_meta.txt")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # without --resume an existing run is refused, nothing is touched
    again = _cli("--out", killed, *common)
    _, err = again.communicate(timeout=120)
    assert again.returncode == 2 and "--resume" in err
    resumed = _cli("--out", killed, *common, "--resume")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert not list(killed.rglob("*.tmp*")), "temporary files left behind"
    assert _digest(killed) == _digest(full)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--split", "holdout"], "invalid choice"),
        (["--frames-per-scene", "11"], "frames-per-scene"),
        (["--num-scenes", "0"], "num-scenes"),
    ],
)
def test_bad_arguments(tmp_path, args, message):
    base = {"--out": str(tmp_path / "o"), "--num-scenes": "1", "--frames-per-scene": "1", "--seed": "0", "--split": "train"}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    proc = _cli(*[x for kv in base.items() for x in kv])
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and message in err
    assert not (tmp_path / "o" / "CAMERA").exists()


def test_bad_config_and_unwritable_folder(tmp_path):
    with pytest.raises(ValueError, match="num_objects"):
        GenerateConfig.from_dict({"scene": {"num_objects": [0, 40]}})
    with pytest.raises(ValueError, match="unknown"):
        GenerateConfig.from_dict({"scenes": {}})
    bad = tmp_path / "bad.yaml"
    bad.write_text("scene: [1, 2")
    with pytest.raises(ValueError, match="bad.yaml"):
        GenerateConfig.from_yaml(bad)
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    try:
        if os.access(locked, os.W_OK):  # root ignores permission bits: use a path under a file instead
            target = tmp_path / "file"
            target.write_text("")
            locked = target / "sub"
        with pytest.raises((ValueError, OSError)):
            run(locked, 1, 1, 0, "train", config=_config(), progress=False)
    finally:
        os.chmod(tmp_path / "locked", 0o700)


def test_ray_local_matches_local_run(dataset, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    run(out, num_scenes=2, frames_per_scene=2, seed=3, split="test", config=_config(), ray_address="local",
        progress=False)
    assert _digest(out) == _digest(dataset)


def _main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate_scenes_cli", ROOT / "scripts" / "generate_scenes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


@pytest.mark.parametrize("case, message", [
    ("no_out", "--out"),
    ("out_is_file", "--out"),
    ("out_unwritable", "--out"),
    ("yaml_key", "num_objectz"),
    ("yaml_value", "num_objects"),
    ("yaml_syntax", "not valid YAML"),
    ("yaml_top", "unknown top-level"),
    ("yaml_intrinsics", "intrinsics"),
    ("yaml_nan", "camera_distance_m"),
    ("yaml_noise", "hole_fraction"),
    ("yaml_missing", "No such file"),
    ("workers", "--workers"),
    ("meshes_missing", "--meshes"),
    ("meshes_category", "unknown category folder"),
    ("meshes_file", "bad sidecar JSON"),
    ("mix", "--mix"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, case, message):
    """scripts/generate_scenes.py: one line on stderr naming the argument or file, status 2, no
    traceback, no output folder."""
    out = tmp_path / "out"
    args = ["--out", str(out), "--num-scenes", "1", "--frames-per-scene", "1", "--seed", "0", "--split", "val",
            "--quiet"]
    cfg = tmp_path / "c.yaml"
    meshes = tmp_path / "meshes"
    if case == "no_out":
        args = args[2:]
    elif case == "out_is_file":
        out.write_text("")
    elif case == "out_unwritable":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "sub"  # a folder cannot be made under a file (root ignores chmod)
        args[1] = str(out)
    elif case.startswith("yaml"):
        if case != "yaml_missing":
            cfg.write_text({"yaml_key": "scene:\n  num_objectz: 3\n", "yaml_value": "scene:\n  num_objects: [1, 9]\n",
                            "yaml_syntax": "scene: [1,\n", "yaml_top": "scenes: {}\n",
                            "yaml_intrinsics": "scene:\n  intrinsics: [1, 2]\n",
                            "yaml_nan": "scene:\n  camera_distance_m: [.nan, 1]\n",
                            "yaml_noise": "noise:\n  hole_fraction: 7\n"}[case])
        args += ["--config", str(cfg)]
    elif case == "workers":
        args += ["--workers", "0"]
    elif case == "meshes_missing":
        args += ["--meshes", str(meshes)]
    elif case == "meshes_category":
        (meshes / "spoon").mkdir(parents=True)
        args += ["--meshes", str(meshes)]
    elif case == "meshes_file":
        (meshes / "can").mkdir(parents=True)
        trimesh.creation.box((0.05, 0.05, 0.1)).export(meshes / "can" / "box.obj")
        (meshes / "can" / "box.json").write_text("{up: +z}")
        args += ["--meshes", str(meshes)]
    elif case == "mix":
        args += ["--mix", "procedural:0.5"]  # without --meshes
    main = _main()
    try:
        code = main(args)
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err
    assert "Traceback" not in err
    if case == "meshes_file":
        assert "box.json" in err
    if case != "out_is_file":
        assert not out.exists()


def test_finalize_takes_models_from_workers_and_earlier_pickles(tmp_path, monkeypatch):
    """Growing a split with --resume writes the model pickles of a run made at the larger size in
    one go, without rebuilding a shape: the new scenes' entries come from their workers, the
    earlier scenes' from the pickles the first run wrote; with neither, shapes are rebuilt."""
    from simdata import generate, shapes

    common = dict(frames_per_scene=1, seed=11, split="train", config=_config(), progress=False)
    full, grown = tmp_path / "full", tmp_path / "grown"
    run(full, num_scenes=3, **common)
    run(grown, num_scenes=2, **common)
    monkeypatch.setattr(generate, "_SHAPE_CACHE", {})
    monkeypatch.setattr(shapes, "from_instance_id", lambda i: pytest.fail(f"rebuilt {i}"))
    run(grown, num_scenes=3, resume=True, **common)
    assert _digest(grown) == _digest(full) and (full / "obj_models" / "mug_meta.pkl").exists()  # a mug among them
    monkeypatch.undo()
    pickles = [grown / "obj_models" / n for n in ("camera_train.pkl", "mug_meta.pkl")]
    before = [p.read_bytes() if p.exists() else None for p in pickles]
    for p in pickles:
        p.unlink(missing_ok=True)
    monkeypatch.setattr(generate, "_SHAPE_CACHE", {})
    generate.finalize(grown, "train", 3, 1, _config())
    assert [p.read_bytes() if p.exists() else None for p in pickles] == before


def test_resume_refuses_another_run_and_a_root_refuses_another_camera(tmp_path):
    """--resume completes the run meta.json records, not another one (a different seed, frame count
    or config would mix two runs' scenes under one description); the number of scenes may grow. A
    second split must be rendered with the root's camera (PoseDataset reads one per root)."""
    root = tmp_path / "d"
    common = dict(frames_per_scene=1, split="val", progress=False)
    run(root, num_scenes=1, seed=5, config=_config(), **common)
    with pytest.raises(ValueError, match="seed"):
        run(root, num_scenes=2, seed=6, config=_config(), resume=True, **common)
    with pytest.raises(ValueError, match="frames_per_scene"):
        run(root, num_scenes=2, seed=5, config=_config(), resume=True, **{**common, "frames_per_scene": 2})
    other = GenerateConfig.from_dict({"scene": {**SMALL["scene"], "num_objects": [1, 2]}})
    with pytest.raises(ValueError, match="scene.num_objects"):
        run(root, num_scenes=2, seed=5, config=other, resume=True, **common)
    assert sorted(p.name for p in (root / "CAMERA" / "val").iterdir()) == ["00000"]  # nothing written
    run(root, num_scenes=2, seed=5, config=_config(), resume=True, **common)  # growing is resuming
    assert (root / "CAMERA" / "val_list.txt").read_text().split() == ["val/00000/0000", "val/00001/0000"]
    with pytest.raises(ValueError, match="one dataset root holds one camera"):
        run(root, num_scenes=1, seed=7, config=GenerateConfig(), **{**common, "split": "test"})
    assert not (root / "CAMERA" / "test").exists()
    run(root, num_scenes=1, seed=7, config=_config(), **{**common, "split": "test"})  # the same camera: fine
    meta = json.loads((root / "meta.json").read_text())
    assert sorted(meta["splits"]) == ["test", "val"] and meta["image_size"] == [160, 120]


def test_empty_out_and_string_booleans_are_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="--out: an empty path"):
        run("", num_scenes=1, frames_per_scene=1, seed=0, split="val", config=_config(), progress=False)
    assert list(tmp_path.iterdir()) == []
    for key in ("shadows", "allow_stacking"):
        with pytest.raises(ValueError, match=f"{key} must be true or false"):
            GenerateConfig.from_dict({"scene": {key: "false"}})
    with pytest.raises(ValueError, match="finite"):
        GenerateConfig.from_dict({"scene": {"intrinsics": [float("inf"), 577.5, 319.5, 239.5]}})
