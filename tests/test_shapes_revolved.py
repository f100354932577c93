"""Checks specific to the revolved generators: bottle, bowl, mug (and the can's collision hull).

The general per-category checks (NOCS normalisation, determinism, splits, sizes) are in
test_shapes.py; here the geometry is checked against the parameters it was built from.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from simdata import shapes
from simdata.shapes import bowl as bowl_module


def _radial(points: np.ndarray) -> np.ndarray:
    return np.hypot(points[:, 0], points[:, 2])


def _metric_from_base(inst) -> trimesh.Trimesh:
    """The metric mesh translated so the base is at y = 0 and the body axis is the y axis.

    The body axis comes from the bounding box for round objects and from ``body_shift`` for mugs.
    """
    mesh = inst.metric_mesh()
    axis_x = -inst.body_shift[0] * inst.scale_m if inst.body_shift is not None else 0.0
    mesh.apply_translation([-axis_x, -mesh.bounds[0][1], 0.0])
    return mesh


def _surface_gap(mesh: trimesh.Trimesh, points: np.ndarray) -> float:
    return float(trimesh.proximity.closest_point(mesh, points)[1].max())


@pytest.mark.parametrize("name", ["bottle", "bowl", "can"])
def test_revolved_invariant_about_y(name):
    # Rotated vertices must lie on the surface (up to the polygonal chord sag), independent of
    # any surface-sampling density.
    rot = trimesh.transformations.rotation_matrix(np.deg2rad(73.0), [0, 1, 0])[:3, :3]
    for seed in (0, 1):
        inst = shapes.generate(name, seed)
        v = inst.mesh.vertices[:: max(1, len(inst.mesh.vertices) // 300)]
        assert _surface_gap(inst.mesh, v @ rot.T) < 2e-3


def test_mug_mirror_symmetric_and_handle_on_plus_x():
    for seed in (0, 1, 2):
        inst = shapes.generate("mug", seed)
        mesh = inst.mesh
        v = mesh.vertices[:: max(1, len(mesh.vertices) // 400)]
        assert _surface_gap(mesh, v * [1, 1, -1]) < 1e-6  # invariant under z -> -z
        metric = _metric_from_base(inst)
        handle = inst.part_mask("handle")
        assert handle.any() and (~handle).any()
        centres = metric.triangles_center
        p = inst.params
        wall_r = max(p["radius_bottom"], p["radius_top"]) + p["bulge"]
        assert np.all(centres[handle, 0] > 0)  # the handle is entirely toward +x
        # the handle stands off the wall by about handle_reach (less where the path is rounded)
        reach = metric.vertices[:, 0].max() - wall_r
        assert 0.5 * p["handle_reach"] < reach < 1.5 * p["handle_reach"] + p["handle_thickness"]
        # body faces lie on the revolved cup: no body face beyond the outer wall
        assert _radial(centres[~handle]).max() < wall_r + 1e-9
        assert _radial(centres[handle]).min() > min(p["radius_bottom"], p["radius_top"]) - 1e-9


def test_mug_body_shift_matches_spd_preprocessing():
    # SPD preprocess/shape_data.py: shift_x = (min z - max z) / 2 - min x on the z-flipped NOCS
    # points, shift = (shift_x, 0, 0), scale = 1 / ||2 max |p + shift|||.
    for seed in (0, 3):
        inst = shapes.generate("mug", seed)
        pts = inst.mesh.vertices * [1.0, 1.0, -1.0]
        shift_x = (pts[:, 2].min() - pts[:, 2].max()) / 2 - pts[:, 0].min()
        scale = 1.0 / np.linalg.norm(2 * np.abs(pts + [shift_x, 0, 0]).max(axis=0))
        np.testing.assert_allclose(inst.body_shift, [shift_x, 0.0, 0.0], atol=1e-9)
        assert abs(inst.body_scale - scale) < 1e-9
        # after the shift the body axis passes through x = 0: the body's x-extent is centred
        body = inst.mesh.triangles[inst.part_mask("body")].reshape(-1, 3) + inst.body_shift
        assert abs(body[:, 0].max() + body[:, 0].min()) < 1e-9


def test_mug_is_hollow_and_handle_does_not_enter_the_cavity():
    inst = shapes.generate("mug", 4)
    metric = _metric_from_base(inst)
    p = inst.params
    inner_r = min(p["radius_bottom"], p["radius_top"]) - p["wall_thickness"]
    ys = np.linspace(p["base_thickness"] + 0.003, p["height"] - 0.005, 12)
    # probe just inside the inner wall on the handle side, at every height: empty
    probe = np.stack([np.full_like(ys, inner_r - 0.001), ys, np.zeros_like(ys)], axis=1)
    assert not metric.contains(probe).any()
    wall = np.stack([np.full_like(ys, inner_r + 0.5 * p["wall_thickness"]), ys, np.zeros_like(ys)], axis=1)
    assert metric.contains(wall).all()


def test_bottle_parts_match_their_parameters():
    for seed in range(4):
        inst = shapes.generate("bottle", seed)
        p = inst.params
        metric = _metric_from_base(inst)
        height = p["body_height"] + p["shoulder_height"] + p["neck_height"] + p["cap_height"]
        assert abs(metric.extents[1] - height) < 1e-6
        assert abs(metric.extents[0] / 2 - p["body_radius"]) < 1e-6
        assert inst.part_names == ("body", "neck", "cap")
        cap = metric.triangles[inst.part_mask("cap")].reshape(-1, 3)
        neck = metric.triangles[inst.part_mask("neck")].reshape(-1, 3)
        assert abs(_radial(cap).max() - p["cap_radius"]) < 1e-6
        assert cap[:, 1].min() > p["body_height"] + p["shoulder_height"] + p["neck_height"] - 1e-6
        assert abs(_radial(neck).min() - p["neck_radius"]) < 1e-6
        assert abs(_radial(neck).max() - p["neck_radius"] - p["ring_width"]) < 1e-6


def test_bottle_convex_pieces_cover_it_tightly():
    inst = shapes.generate("bottle", 9)  # a ribbed water bottle with a waist
    pieces = inst.collision_parts
    assert all(piece.is_convex for piece in pieces)
    pts, _ = trimesh.sample.sample_surface(inst.mesh, 400, seed=0)
    gap = np.min([np.abs(trimesh.proximity.signed_distance(pc, pts)) for pc in pieces], axis=0)
    assert gap.max() < 0.01  # every surface point lies on or near a piece
    assert sum(pc.volume for pc in pieces) / inst.mesh.volume < 1.1


def test_can_collision_is_its_hull():
    inst = shapes.generate("can", 2)
    assert len(inst.collision_parts) == 1
    np.testing.assert_allclose(inst.collision_parts[0].volume, inst.mesh.convex_hull.volume)


def test_bowl_is_hollow_with_a_foot_ring():
    inst = shapes.generate("bowl", 0)
    p = inst.params
    d = bowl_module._dims(p)
    metric = _metric_from_base(inst)
    floor = d["fh"] + p["wall_thickness"]
    on_axis = np.array([[0.0, floor + 0.002, 0.0], [0.0, d["wall_top"] - 0.002, 0.0], [0.0, 0.5 * d["fh"], 0.0]])
    assert not metric.contains(on_axis).any()  # above the floor, and the recess under it
    assert metric.contains([[0.0, d["fh"] + 0.5 * p["wall_thickness"], 0.0]]).all()  # the floor
    foot = [[d["r0"] - 0.5 * p["foot_width"], 0.5 * d["fh"], 0.0]]
    assert metric.contains(foot).all()
    assert abs(metric.extents[1] - p["height"]) < 1e-6
    rim = metric.triangles_center[inst.part_mask("rim")]
    assert rim[:, 1].min() > d["wall_top"] - 1e-9


@pytest.mark.parametrize(
    "name, params, match",
    [
        ("bottle", {"neck_radius": 0.5}, "outside"),
        ("bottle", {"body_radius": 0.02, "neck_radius": 0.019, "cap_radius": 0.0195, "ring_width": 0.0}, "0.9"),
        ("bottle", {"family": "vase"}, "family"),
        ("bottle", {"rib_count": 2.5}, "rib_count"),
        ("bowl", {"wall_thickness": 0.02}, "outside"),
        ("bowl", {"radius": 0.05, "height": 0.03, "flare": 0.6, "wall_thickness": 0.009}, "too small"),
        ("mug", {"handle_reach": float("inf")}, "outside"),
        ("mug", {"handle_width": 0.024, "radius_bottom": 0.025, "radius_top": 0.025}, "handle_width"),
        ("mug", {"handle_top": 0.55, "handle_bottom": 0.5}, "handle_bottom too small"),
    ],
)
def test_bad_overrides_raise_value_error(name, params, match):
    with pytest.raises(ValueError, match=match):
        shapes.generate(name, 0, params=params)


def test_overrides_shape_the_geometry():
    inst = shapes.generate("bottle", 0, params={"neck_radius": 0.011, "cap_radius": 0.013})
    neck = inst.metric_mesh().triangles[inst.part_mask("neck")].reshape(-1, 3)
    assert abs(_radial(neck).min() - 0.011) < 1e-6
    inst = shapes.generate("bowl", 0, params={"radius": 0.1})
    assert inst.size_m[0] > 0.2
