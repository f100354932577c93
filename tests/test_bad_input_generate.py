"""Bad input to scripts/generate_scenes.py: one line naming the argument or file, exit 2, and the
output folder as it was (nothing written, no meta.json claiming a run)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import trimesh

from _bad_input import expect_refusal, files_under  # noqa: E402
from _scripts import load_script  # noqa: E402

generate = load_script("generate_scenes", "generate_scenes_bad_input")
CONFIG = "scene: {image_width: 64, image_height: 48, intrinsics: [57.75, 57.75, 31.5, 23.5], num_objects: [1, 2]}\n"


def _argv(out: Path, cfg: Path, *extra, scenes: str = "1") -> list:
    return ["--out", out, "--num-scenes", scenes, "--frames-per-scene", "1", "--seed", "0", "--split", "val",
            "--config", cfg, "--quiet", *extra]


@pytest.fixture
def cfg(tmp_path) -> Path:
    (tmp_path / "gen.yaml").write_text(CONFIG)
    return tmp_path / "gen.yaml"


def test_more_scenes_than_memory_holds_are_refused_before_meta_json(cfg, tmp_path, capfd):
    msg = expect_refusal(capfd, generate.main, _argv(tmp_path / "out", cfg, scenes="10000000000"),
                         "--num-scenes 10000000000", "GiB")
    assert "needs about" in msg
    assert not (tmp_path / "out").exists()


def test_more_workers_than_four_per_core(cfg, tmp_path, capfd):
    expect_refusal(capfd, generate.main, _argv(tmp_path / "out", cfg, "--workers", "100000"), "--workers")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text", ["[1, 2]", '{"splits": [1]}', '{"splits": {"train": 3}}'])
def test_a_foreign_meta_json(text, cfg, tmp_path, capfd):
    out = tmp_path / "out"
    out.mkdir()
    (out / "meta.json").write_text(text)
    expect_refusal(capfd, generate.main, _argv(out, cfg), "meta.json", "not a meta.json of this generator",
                   unchanged=out)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json"]


def _meshes(tmp_path: Path, category: str, mesh: trimesh.Trimesh, sidecar: dict | None = None) -> Path:
    folder = tmp_path / "meshes" / category
    folder.mkdir(parents=True)
    mesh.export(folder / "thing.obj")
    if sidecar is not None:
        (folder / "thing.json").write_text(json.dumps(sidecar))
    return tmp_path / "meshes"


@pytest.mark.parametrize("category, mesh, sidecar, needles", [
    ("mug", trimesh.creation.cylinder(0.04, 0.1), {"handle_faces": [10**30]}, ("thing.json", "handle_faces")),
    ("can", trimesh.creation.cylinder(40.0, 100.0), None, ("thing.obj", "wrong units")),  # millimetres as metres
])
def test_bad_meshes(category, mesh, sidecar, needles, cfg, tmp_path, capfd):
    meshes = _meshes(tmp_path, category, mesh, sidecar)
    expect_refusal(capfd, generate.main, _argv(tmp_path / "out", cfg, "--meshes", meshes), *needles)
    assert files_under(tmp_path / "out") == {}


def test_a_flat_mesh_is_one_line(cfg, tmp_path, capfd):
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]], faces=[[0, 1, 2], [1, 3, 2]])
    meshes = _meshes(tmp_path, "can", flat)
    msg = expect_refusal(capfd, generate.main, _argv(tmp_path / "out", cfg, "--meshes", meshes), "thing")
    assert "QH" not in msg and "qhull" not in msg.lower(), msg
    assert files_under(tmp_path / "out") == {}
