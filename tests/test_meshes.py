"""simdata.meshes: a folder of your own meshes (made here with trimesh, saved in several
orientations, units and formats) becomes the same NOCS-frame instances, and correct NOCS scenes."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from simdata import camera, nocs_io
from simdata.meshes import load_mesh_folder, orientation

#: canonical (NOCS orientation, metres) mug: body axis on y, handle toward +x
BODY_R, BODY_H = 0.04, 0.095


def _mug() -> trimesh.Trimesh:
    body = trimesh.creation.cylinder(radius=BODY_R, height=BODY_H, sections=40)
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # axis z -> y
    handle = trimesh.creation.box((0.035, 0.06, 0.014))
    handle.apply_translation((BODY_R + 0.012, 0.0, 0.0))
    return trimesh.boolean.union([body, handle], engine="manifold")


def _save(mesh: trimesh.Trimesh, path: Path, up: str = "+y", front: str = "+x", unit_scale: float = 1.0,
          sidecar: dict | None = None) -> None:
    """Write the canonical ``mesh`` as a file whose ``up`` / ``front`` axes are the canonical +y / +x."""
    m = mesh.copy()
    T = np.eye(4)
    T[:3, :3] = orientation(up, front).T  # file coordinates = R^T @ canonical
    m.apply_transform(T)
    m.apply_scale(unit_scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    m.export(path)
    if sidecar is not None:
        path.with_suffix(".json").write_text(json.dumps(sidecar))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("meshes")
    mug = _mug()
    _save(mug, root / "mug" / "pbmug.obj")  # default orientation, metres, no sidecar
    _save(mug, root / "mug" / "zup.stl", "+z", "+y", sidecar={"up": "+z", "front": "+y"})
    _save(mug, root / "mug" / "sideways_mm.ply", "-x", "+z", 1000.0,
          sidecar={"up": "-x", "front": "+z", "unit": "mm"})
    can = trimesh.creation.cylinder(radius=0.033, height=0.12, sections=32)
    can.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    _save(can, root / "can" / "tin.glb", "+z", "+x", 2.0, sidecar={"up": "+z", "scale_m": 0.5})
    return root


@pytest.fixture(scope="module")
def pool(folder):
    return load_mesh_folder(folder)


def test_nocs_instances_do_not_depend_on_the_files_orientation_or_unit(pool):
    mugs = {s.instance_id.split("-")[2]: s for s in pool["mug"]}
    assert set(mugs) == {"pbmug", "zup", "sideways_mm"}
    ref = mugs["pbmug"]
    expected_diag = np.linalg.norm(_mug().extents)
    for name, inst in mugs.items():
        assert inst.category == "mug" and inst.class_id == 6 and "mesh" in inst.instance_id
        assert inst.scale_m == pytest.approx(expected_diag, rel=1e-6), name
        # NOCS frame: box-centred, diagonal 1, the same surface whatever the file's axes and unit
        lo, hi = inst.mesh.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0)
        d, _ = cKDTree(ref.mesh.vertices).query(inst.mesh.vertices)
        assert d.max() < 1e-6, name
        # the handle (found along +x) and SPD's mug re-label agree
        handle_area = inst.mesh.area_faces[inst.part_mask("handle")].sum()
        assert handle_area == pytest.approx(ref.mesh.area_faces[ref.part_mask("handle")].sum(), rel=1e-6)
        np.testing.assert_allclose(inst.body_shift, ref.body_shift, atol=1e-9)
        assert inst.body_scale == pytest.approx(ref.body_scale)
    # the body axis is the cylinder's: shifting by T0 centres the body on x = z = 0
    body = ref.mesh.vertices[np.unique(ref.mesh.faces[~ref.part_mask("handle")])] + ref.body_shift
    np.testing.assert_allclose((body.min(0) + body.max(0))[[0, 2]] / 2, 0.0, atol=1e-6)
    assert ref.mesh.triangles_center[ref.part_mask("handle"), 0].min() > 0  # handle toward +x


def test_scale_and_convex_pieces(pool):
    (can,) = pool["can"]
    assert can.scale_m == pytest.approx(0.5)  # scale_m rescales the diagonal
    assert len(can.collision_parts) == 1  # a convex mesh is its own piece
    mug = pool["mug"][0]
    assert len(mug.collision_parts) > 1  # V-HACD: the handle's hole is not filled in
    assert all(p.is_convex for p in mug.collision_parts)


def test_generated_scenes_from_meshes_follow_the_nocs_contract(folder, tmp_path):
    """p = s R c + t on every instance pixel; models written as for procedural shapes."""
    from simdata.generate import GenerateConfig, run

    cfg = GenerateConfig.from_dict({"meshes": str(folder), "scene": {
        "image_width": 160, "image_height": 120, "intrinsics": [144.375, 144.375, 79.5, 59.5],
        "num_objects": [2, 3], "num_distractors": [0, 0], "categories": ["mug", "can"]}})
    run(tmp_path, num_scenes=2, frames_per_scene=2, seed=4, split="val", config=cfg, progress=False)
    K = camera.scale_intrinsics(camera.CAMERA25_K, 0.25)
    mug_meta = nocs_io.read_mug_meta(tmp_path / "obj_models" / "mug_meta.pkl")
    points = nocs_io.read_model_points(tmp_path / "obj_models" / "camera_val.pkl")
    checked = 0
    for entry in nocs_io.read_list(tmp_path / "CAMERA" / "val_list.txt"):
        prefix = tmp_path / "CAMERA" / entry
        for m in nocs_io.read_meta(f"{prefix}_meta.txt"):
            assert "-mesh-" in m.model_id and m.model_id.split("-")[2] in {"pbmug", "zup", "sideways_mm", "tin"}
            model = tmp_path / "obj_models" / "val" / m.synset / m.model_id
            assert (model / "model.obj").is_file() and (model / "bbox.txt").is_file()
            assert m.model_id in points
        depth = nocs_io.read_depth(f"{prefix}_depth_clean.png").astype(np.float64) / 1000.0
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        coord = nocs_io.read_coord(f"{prefix}_coord.png") - 0.5
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        for k, inst in enumerate(label["instance_ids"]):
            sel = (mask == inst) & (depth > 0)
            vs, us = np.nonzero(sel)
            c = coord[sel]
            if label["class_ids"][k] == 6:
                T0, s0 = mug_meta[label["model_list"][k]]
                c = s0 * (c + T0)
            s, R, t = label["scales"][k], label["rotations"][k], label["translations"][k]
            err = np.linalg.norm((s * (R @ c.T)).T + t - camera.backproject_pixels(us, vs, depth[sel], K), axis=1)
            assert np.percentile(err, 99) < s * np.sqrt(3) * 0.5 / 255 + 0.0015
            checked += 1
    assert checked > 0


@pytest.mark.parametrize("case, message", [
    ("empty", "empty mesh"),
    ("units", "wrong units"),
    ("folder", "unknown category folder 'spoon'"),
    ("json", "bad sidecar JSON"),
    ("key", "unknown sidecar key"),
    ("axes", "must be perpendicular"),
    ("handle", "no handle found"),
])
def test_unusable_meshes_name_the_file(tmp_path, case, message):
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    target = tmp_path / "can" / "thing.obj"
    if case == "empty":
        target.parent.mkdir(parents=True)
        target.write_text("# no faces\nv 0 0 0\n")
    elif case == "units":
        _save(trimesh.creation.box((80.0, 120.0, 80.0)), target)  # millimetres, unsaid
    elif case == "folder":
        target = tmp_path / "spoon" / "thing.obj"
        _save(box, target)
    elif case == "json":
        _save(box, target)
        target.with_suffix(".json").write_text("{'up': '+z'")
    elif case == "key":
        _save(box, target, sidecar={"upp": "+z"})
    elif case == "axes":
        _save(box, target, sidecar={"up": "+z", "front": "-z"})
    elif case == "handle":
        target = tmp_path / "mug" / "thing.obj"
        _save(trimesh.creation.cylinder(radius=0.04, height=0.1), target, up="+z")  # a mug without handle
        target.with_suffix(".json").write_text(json.dumps({"up": "+z"}))
    with pytest.raises(ValueError, match=message) as err:
        load_mesh_folder(tmp_path)
    assert str(target.parent if case == "folder" else target.stem) in str(err.value)
    assert "\n" not in str(err.value)


def test_units_can_be_declared_and_open_meshes_fall_back_to_their_hull(tmp_path):
    _save(trimesh.creation.box((80.0, 120.0, 80.0)), tmp_path / "can" / "big.stl", sidecar={"unit": "mm"})
    tube = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=24)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # no caps: open, not repairable
    tube.remove_unreferenced_vertices()
    _save(tube, tmp_path / "can" / "open.obj")
    with pytest.warns(UserWarning, match="open.obj: mesh is not watertight.*convex hull"):
        pool = load_mesh_folder(tmp_path)
    big, tube_inst = sorted(pool["can"], key=lambda s: s.instance_id)
    assert big.scale_m == pytest.approx(np.linalg.norm([0.08, 0.12, 0.08]))
    assert len(tube_inst.collision_parts) == 1 and tube_inst.collision_parts[0].is_watertight


def test_folder_errors(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        load_mesh_folder(tmp_path / "missing")
    with pytest.raises(ValueError, match="no mesh files"):
        load_mesh_folder(tmp_path)
    (tmp_path / "loose.obj").write_text("")
    with pytest.raises(ValueError, match="category folders"):
        load_mesh_folder(tmp_path)
    os.remove(tmp_path / "loose.obj")


def test_handle_faces_from_the_sidecar_and_a_mug_facing_elsewhere(tmp_path):
    """A mug whose handle points along the file's -z: with "front": "-z" the handle is found along
    NOCS +x; "handle_faces" names the faces directly (file face order)."""
    mug = _mug()
    _save(mug, tmp_path / "mug" / "found.obj", "+y", "-z", sidecar={"front": "-z"})
    handle_faces = np.nonzero(mug.triangles_center[:, 0] > BODY_R * 1.02)[0]
    _save(mug, tmp_path / "mug" / "named.obj", "+y", "-z",
          sidecar={"front": "-z", "handle_faces": handle_faces.tolist()})
    found, named = sorted(load_mesh_folder(tmp_path)["mug"], key=lambda s: s.instance_id)
    assert "found" in found.instance_id and "named" in named.instance_id
    np.testing.assert_array_equal(named.part_mask("handle"), found.part_mask("handle"))
    assert named.part_mask("handle").sum() == len(handle_faces)
    np.testing.assert_allclose(named.body_shift, found.body_shift, atol=1e-9)
    assert found.mesh.triangles_center[found.part_mask("handle"), 0].min() > 0


def test_mix_draws_meshes_and_procedural_shapes(folder, pool):
    """mix procedural:P: both kinds in the scenes; without mix only the folder's meshes; the
    scene types and sampler are the ordinary ones."""
    from simdata.scene import SceneConfig, sample_scene

    base = dict(categories=("mug", "can"), num_objects=(3, 4), num_distractors=(0, 0), instances_per_category=2)
    seen = {"mesh": 0, "procedural": 0}
    cache: dict = {}
    for seed in range(3):
        scene = sample_scene(np.random.default_rng(seed), "train",
                             SceneConfig(meshes=str(folder), mix="procedural:0.5", **base), cache)
        for obj in scene.objects:
            seen["mesh" if "-mesh-" in obj.shape.instance_id else "procedural"] += 1
    assert seen["mesh"] > 0 and seen["procedural"] > 0
    only = sample_scene(np.random.default_rng(0), "train", SceneConfig(meshes=str(folder), **base), cache)
    assert only.objects and all("-mesh-" in o.shape.instance_id for o in only.objects)
    with pytest.raises(ValueError, match="mix"):
        SceneConfig(mix="procedural:0.5")
    with pytest.raises(ValueError, match="no meshes of the categories"):
        sample_scene(np.random.default_rng(0), "train", SceneConfig(meshes=str(folder), categories=("bowl",)))
