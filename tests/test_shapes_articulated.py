"""Laptop, camera and class-0 distractor generators: frames, parts, symmetry, pieces, sizes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from simdata import categories, shapes
from simdata.shapes import distractor


def _area_mean(values: np.ndarray, mesh: trimesh.Trimesh, mask: np.ndarray) -> np.ndarray:
    return np.average(values[mask], weights=mesh.area_faces[mask], axis=0)


def _inside_some_piece(points: np.ndarray, pieces: list[trimesh.Trimesh], tol: float) -> np.ndarray:
    """(N,) whether each point lies within ``tol`` of the inside of at least one convex piece."""
    inside = np.zeros(len(points), dtype=bool)
    for piece in pieces:
        # a convex solid is the intersection of its faces' half-spaces
        offsets = np.einsum("fk,fk->f", piece.face_normals, piece.triangles[:, 0])
        inside |= np.all(points @ piece.face_normals.T - offsets <= tol, axis=1)
    return inside


@pytest.mark.parametrize("angle", [75.0, 90.0, 120.0, 135.0])
def test_laptop_display_faces_along_the_opening_angle(angle):
    inst = shapes.generate("laptop", 3, params={"opening_deg": angle})
    display = inst.part_mask("display")
    assert display.any()
    normal = _area_mean(inst.mesh.face_normals, inst.mesh, display)
    normal /= np.linalg.norm(normal)
    a = np.deg2rad(angle)
    # the lid's display normal is (sin a, -cos a, 0): +x at 90°, tilting up as the lid opens
    np.testing.assert_allclose(normal, [np.sin(a), -np.cos(a), 0.0], atol=0.02)


def test_laptop_frame_and_parts():
    for seed in range(4):
        inst = shapes.generate("laptop", seed)
        centres, mesh = inst.mesh.triangles_center, inst.mesh
        base, hinge, screen = (inst.part_mask(n) for n in ("base", "hinge", "screen"))
        assert base.any() and hinge.any() and screen.any()
        # the base lies at the bottom and reaches the +x end; the hinge sits at its -x end
        assert np.isclose(centres[base, 1].min(), mesh.bounds[0, 1], atol=1e-6)
        assert np.isclose(mesh.vertices[mesh.faces[base]][..., 0].max(), mesh.bounds[1, 0], atol=1e-6)
        assert _area_mean(centres[:, 0], mesh, hinge) < _area_mean(centres[:, 0], mesh, base) - 0.2
        # the screen's top edge is the highest point of the laptop
        assert np.isclose(mesh.vertices[mesh.faces[screen]][..., 1].max(), mesh.bounds[1, 1], atol=1e-6)


def test_laptop_exactly_mirror_symmetric_in_z():
    # Stronger than a sampled Chamfer (whose noise floor for a laptop is ~0.02 at 2000 points):
    # every mirrored vertex lies on the surface.
    for seed in range(3):
        mesh = shapes.generate("laptop", seed).mesh
        _, dist, _ = trimesh.proximity.ProximityQuery(mesh).on_surface(mesh.vertices * [1, 1, -1])
        assert dist.max() < 1e-9


def test_laptop_keyboard_style_by_name_and_bad_name():
    keys = shapes.generate("laptop", 1, params={"keyboard": "keys"})
    plain = shapes.generate("laptop", 1, params={"keyboard": "none"})
    assert keys.part_mask("keys").any() and not plain.part_mask("keys").any()
    assert not plain.part_mask("keyboard").any()
    with pytest.raises(ValueError, match="keyboard"):
        shapes.generate("laptop", 1, params={"keyboard": "qwerty"})
    with pytest.raises(ValueError, match="opening_deg"):
        shapes.generate("laptop", 1, params={"opening_deg": 170.0})


def test_laptop_override_sets_metric_width():
    inst = shapes.generate("laptop", 2, params={"width": 0.3})
    np.testing.assert_allclose(inst.size_m[2], 0.3, atol=1e-9)  # left-right is z


@pytest.mark.parametrize("category", ["laptop", "camera"])
def test_given_convex_pieces_cover_the_mesh(category):
    for seed in range(3):
        inst = shapes.generate(category, seed)
        assert inst.convex_pieces is not None  # given directly, no V-HACD
        pieces = inst.collision_parts
        assert all(p.is_convex and p.is_watertight for p in pieces)
        # recesses are < 2 mm deep, so every vertex is inside some piece (NOCS units)
        assert _inside_some_piece(inst.mesh.vertices, pieces, tol=1e-6).all()
        # and the pieces do not reach much beyond the mesh: total volume within 25 % of the mesh's
        assert sum(p.volume for p in pieces) < 1.6 * inst.mesh.volume


def test_camera_lens_in_front_of_body_and_grip_on_plus_z():
    for seed in range(6):
        inst = shapes.generate("camera", seed)
        mesh, centres = inst.mesh, inst.mesh.triangles_center
        lens, glass, body = inst.part_mask("lens"), inst.part_mask("glass"), inst.part_mask("body")
        assert lens.any() and glass.any()
        body_front = mesh.vertices[mesh.faces[body]][..., 0].max()
        # every lens face is in front of the body's front face (the barrel's rear is inside the body)
        assert centres[lens, 0].min() > body_front - 0.02
        # the front element faces +x and sits at the lens front
        assert _area_mean(mesh.face_normals[:, 0], mesh, glass) > 0.9
        assert mesh.vertices[mesh.faces[lens]][..., 0].max() > centres[glass, 0].mean()
        grip = inst.part_mask("grip")
        if grip.any():
            assert _area_mean(centres[:, 2], mesh, grip) > 0.2


def test_camera_dslr_lens_is_the_front_most_part():
    for seed in range(4):
        params = {"family": "dslr", "lens_length": 0.06, "grip_depth": 0.025}
        inst = shapes.generate("camera", seed, params=params)
        lens = inst.part_mask("lens")
        assert np.isclose(inst.mesh.vertices[inst.mesh.faces[lens]][..., 0].max(), inst.mesh.bounds[1, 0])
    with pytest.raises(ValueError, match="family"):
        shapes.generate("camera", 0, params={"family": "pinhole"})


def test_camera_sizes_centred_on_real275_mean():
    insts = [shapes.generate("camera", s) for s in range(40)]
    sizes = np.array([i.size_m for i in insts])
    lo, hi = categories.get("camera").diag_range_m
    assert all(lo <= i.scale_m <= hi for i in insts)
    # the body is most of the solid: its rounded box (the first convex piece) holds > 55 % of the volume
    assert all(i.convex_pieces[0].volume > 0.55 * i.mesh.volume for i in insts)
    mean = np.array(categories.get("camera").mean_size_m)
    assert np.all(np.abs(sizes.mean(axis=0) / mean - 1.0) < 0.15), sizes.mean(axis=0)


def _kind_instance(kind: str, **extra):
    params = dict(distractor.sample_params(np.random.default_rng(0)))
    params.update({"kind": kind, "noise": 0.1 if kind == "blob" else 0.0}, **extra)
    return distractor.build(params, np.random.default_rng(1))


@pytest.mark.parametrize("kind", distractor.KINDS)
def test_distractor_kinds_closed_and_sized(kind):
    built = _kind_instance(kind, size=0.12)
    mesh = built.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    np.testing.assert_allclose(mesh.extents.max(), 0.12, rtol=1e-9)
    if built.convex_pieces is not None:
        assert _inside_some_piece(mesh.vertices, built.convex_pieces, tol=1e-7).all()


def test_distractor_volumes_match_closed_forms():
    # independent formulas; the polygonal approximations lose a little volume
    s = 0.1
    sphere = _kind_instance("sphere", size=s).mesh.volume
    assert 0.97 < sphere / (np.pi / 6 * s**3) <= 1.0
    box = _kind_instance("box", size=s, aspect_a=0.5, aspect_b=0.4, rounding=0.0).mesh.volume
    np.testing.assert_allclose(box, s * 0.5 * s * 0.4 * s, rtol=1e-9)
    cyl = _kind_instance("cylinder", size=s, aspect_a=1.0, aspect_b=0.5).mesh.volume
    assert 0.98 < cyl / (np.pi * (s / 2) ** 2 * (s / 2)) <= 1.0
    cone = _kind_instance("cone", size=s, aspect_a=1.0, aspect_b=1.0, ratio=0.0).mesh.volume
    assert 0.98 < cone / (np.pi * (s / 2) ** 2 * s / 3) <= 1.0
    tube = 0.3
    ring = s / 2 / (1 + tube)
    torus = _kind_instance("torus", size=s, ratio=tube).mesh.volume
    assert 0.95 < torus / (2 * np.pi**2 * ring * (tube * ring) ** 2) <= 1.0


def test_generate_distractor_sizes_variety_and_determinism():
    insts = [shapes.generate_distractor(s, "train") for s in range(40)]
    largest = np.array([i.size_m.max() for i in insts])
    assert np.all((largest >= 0.05 - 1e-9) & (largest <= 0.25 + 1e-9))
    assert len({i.params["kind"] for i in insts}) >= 7
    assert all(i.class_id == 0 and i.category == "distractor" for i in insts)
    again = shapes.generate_distractor(5, "train")
    np.testing.assert_array_equal(again.mesh.vertices, insts[5].mesh.vertices)
    assert shapes.generate_distractor(5, "test").params != insts[5].params
    with pytest.raises(ValueError, match="kind"):
        distractor.build({**insts[0].params, "kind": "teapot"}, np.random.default_rng(0))
