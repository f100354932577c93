"""Generation's textures, room, worker thread caps and --preview contact sheet (tiny images)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from simdata import nocs_io, shapes
from simdata.generate import GenerateConfig, generate_scene, worker_pool
from simdata.threads import THREAD_ENV, thread_limits, worker_share

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

ROOT = Path(__file__).resolve().parents[1]
TINY = {"image_width": 160, "image_height": 120, "intrinsics": [144.375, 144.375, 79.5, 59.5],
        "instances_per_category": 5, "num_objects": [2, 3]}


@pytest.mark.parametrize("category", ["can", "camera"])
def test_textured_model_written_with_mtl_and_image_read_back_by_trimesh(tmp_path, category):
    inst = shapes.generate(category, 1, "val")
    tex = inst.texture
    assert tex.uv.shape == (len(inst.mesh.faces), 3, 2) and tex.image.shape[2] == 3
    assert len(tex.materials) == len(inst.part_names)
    folder = nocs_io.write_model(tmp_path, "val", "02946921", inst.instance_id, inst.mesh, tex)
    assert (folder / "model.mtl").is_file() and (folder / "texture.png").is_file()
    assert "map_Kd texture.png" in (folder / "model.mtl").read_text()
    loaded = trimesh.load(folder / "model.obj", process=False)
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    assert sum(len(g.faces) for g in geoms) == len(inst.mesh.faces)
    for g in geoms:  # every part carries the texture image and UVs
        assert g.visual.kind == "texture" and len(g.visual.uv) == len(g.vertices)
        np.testing.assert_array_equal(np.asarray(g.visual.material.image.convert("RGB")), tex.image)
    # the geometry is the z-flipped NOCS mesh, as without a texture
    v = np.concatenate([g.vertices for g in geoms])
    np.testing.assert_allclose(np.sort(v * [1, 1, -1], axis=0)[[0, -1]],
                               np.sort(inst.mesh.vertices, axis=0)[[0, -1]], atol=1e-6)
    mesh = inst.textured_mesh()
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals) and len(mesh.faces) == len(inst.mesh.faces)


def test_texture_is_deterministic_and_leaves_the_shape_alone():
    a, b = shapes.generate("mug", 4, "train"), shapes.generate("mug", 4, "train")
    np.testing.assert_array_equal(a.texture.image, b.texture.image)
    np.testing.assert_array_equal(a.texture.uv, b.texture.uv)
    assert a.texture.styles == ("glaze", "glaze")
    assert not np.array_equal(a.texture.image, shapes.generate("mug", 5, "train").texture.image)


def test_worker_process_reports_its_thread_caps():
    with worker_pool(2) as pool:
        limits = pool.apply(thread_limits)
    share = worker_share(2)
    assert {k: limits[k] for k in THREAD_ENV} == dict.fromkeys(THREAD_ENV, share)
    assert limits["cv2"] == share
    assert "LP_NUM_THREADS" not in os.environ or os.environ["LP_NUM_THREADS"] != "-1"  # parent restored
    assert worker_share(2, cores=2) == 1 and worker_share(1, cores=2) == 2 and worker_share(4, cores=2) == 1


def _frames(root: Path, room: bool):
    config = GenerateConfig.from_dict({"scene": {**TINY, "room": room}})
    generate_scene(root, "val", 0, 3, 3, config)
    d = root / "CAMERA" / "val" / "00000"
    out = []
    for f in range(3):
        depth = cv2.imread(str(d / f"{f:04d}_depth.png"), cv2.IMREAD_UNCHANGED)
        clean = cv2.imread(str(d / f"{f:04d}_depth_clean.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(d / f"{f:04d}_mask.png"), cv2.IMREAD_UNCHANGED)
        coord = cv2.imread(str(d / f"{f:04d}_coord.png"), cv2.IMREAD_UNCHANGED)
        out.append((depth, clean, mask, coord))
    return out


def test_room_gives_depth_beyond_the_table_and_stays_background(tmp_path):
    with_room, without = _frames(tmp_path / "room", True), _frames(tmp_path / "none", False)
    for (depth, clean, mask, coord), (_, clean0, mask0, coord0) in zip(with_room, without):
        beyond = clean0 == 0  # what the table and the objects do not cover
        assert beyond.any()
        assert (clean[beyond] > 0).mean() > 0.99  # the room is there, farther than the table
        assert np.median(clean[beyond]) > np.percentile(clean0[clean0 > 0], 90)
        noisy = depth[beyond].astype(np.int64) - clean[beyond]
        assert np.count_nonzero(noisy) > 0.3 * beyond.sum()  # the noise model applies to it
        np.testing.assert_array_equal(mask, mask0)  # masks and NOCS do not see the room
        np.testing.assert_array_equal(coord, coord0)
        assert (mask[beyond] == nocs_io.BACKGROUND).all()


def test_preview_writes_a_contact_sheet_beside_meta(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("scene: {image_width: 160, image_height: 120, intrinsics: [144.375, 144.375, 79.5, 59.5], "
                      "instances_per_category: 5}\n")
    out = tmp_path / "data"
    cmd = [sys.executable, str(ROOT / "scripts" / "generate_scenes.py"), "--out", str(out), "--num-scenes", "1",
           "--frames-per-scene", "3", "--seed", "2", "--split", "val", "--config", str(config), "--quiet"]
    bad = subprocess.run(cmd + ["--preview", "0"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and "--preview" in bad.stderr and not out.exists()
    proc = subprocess.run(cmd + ["--preview", "2"], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, PYOPENGL_PLATFORM="osmesa"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    sheet = cv2.imread(str(out / "preview.png"), cv2.IMREAD_COLOR)
    assert (out / "meta.json").is_file() and sheet.shape == (2 * 120, 4 * 160, 3)
    first = cv2.imread(str(out / "CAMERA" / "val" / "00000" / "0000_color.png"), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(sheet[:120, :160], first)
    assert not list(out.glob(".*tmp"))
