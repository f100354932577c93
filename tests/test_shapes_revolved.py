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


# --- Convex collision pieces of the bowl and the mug (built from the profile, no V-HACD) --------


def _inside_pieces(points: np.ndarray, pieces: list[trimesh.Trimesh], tol: float = 0.0) -> np.ndarray:
    """(N,) whether each point is inside (within ``tol`` of every face plane of) some convex piece."""
    inside = np.zeros(len(points), dtype=bool)
    for piece in pieces:
        offsets = np.einsum("fk,fk->f", piece.face_normals, piece.triangles[:, 0])
        inside |= np.all(points @ piece.face_normals.T - offsets <= tol, axis=1)
    return inside


def _cavity_points(mesh: trimesh.Trimesh, axis_x: float, n: int, rng: np.random.Generator):
    """(n, 3) points uniform in the open cavity of a cup-like mesh with its axis along y at
    (axis_x, 0), and their (n,) distances to the surface.

    Found on the mesh alone: the floor is the first hit of a ray down the axis, the inner radius at
    a height the first hit of a ray from the axis toward -x (away from a mug's handle).
    """
    top = mesh.bounds[1, 1]
    hits, _, _ = mesh.ray.intersects_location([[axis_x, top + 0.1, 0.0]], [[0.0, -1.0, 0.0]])
    floor = hits[:, 1].max()
    ys = np.linspace(floor + 1e-6, top - 1e-6, 120)
    origins = np.stack([np.full_like(ys, axis_x), ys, np.zeros_like(ys)], axis=1)
    toward = np.tile([-1.0, 0.0, 0.0], (len(ys), 1))
    hits, ray, _ = mesh.ray.intersects_location(origins, toward, multiple_hits=False)
    r_in = np.full(len(ys), np.nan)
    r_in[ray] = axis_x - hits[:, 0]
    ys, r_in = ys[~np.isnan(r_in)], r_in[~np.isnan(r_in)]
    y = rng.uniform(ys[0], ys[-1], 8 * n)
    r = r_in.max() * np.sqrt(rng.uniform(0.0, 1.0, 8 * n))
    phi = rng.uniform(0.0, 2.0 * np.pi, 8 * n)
    keep = r < np.interp(y, ys, r_in)
    pts = np.stack([axis_x + r * np.cos(phi), y, r * np.sin(phi)], axis=1)[keep][: int(1.2 * n)]
    signed = trimesh.proximity.signed_distance(mesh, pts)  # > 0 inside
    outside = signed < 0  # the interpolated radius cuts a little into the lip bead
    assert outside.sum() >= n
    return pts[outside][:n], -signed[outside][:n]


def _axis_x(inst) -> float:
    return -inst.body_shift[0] if inst.body_shift is not None else 0.0


@pytest.mark.parametrize("name, seeds", [("bowl", (0, 3, 5)), ("mug", (0, 2))])  # mug 0 is a barrel
def test_revolved_pieces_convex_few_and_cover_the_surface(name, seeds):
    for seed in seeds:
        inst = shapes.generate(name, seed)
        assert inst.convex_pieces is not None  # built from the profile, not V-HACD
        pieces = inst.collision_parts
        assert 4 <= len(pieces) <= 44
        assert all(p.is_convex and p.is_watertight and p.volume > 0 for p in pieces)
        pts, _ = trimesh.sample.sample_surface(inst.mesh, 600, seed=seed)
        dist = np.zeros(len(pts))
        out = ~_inside_pieces(pts, pieces, tol=1e-9)
        # outside every piece, the distance to the union is the distance to the nearest piece surface
        dist[out] = trimesh.proximity.closest_point(trimesh.util.concatenate(pieces), pts[out])[1]
        assert dist.max() * inst.scale_m < 1e-3  # every sample within 1 mm (the inner inset is 0.9 mm)
        assert out.mean() < 0.5  # most of the surface (outside, rim, floor) lies in a piece exactly


@pytest.mark.parametrize("name, seed", [("bowl", 5), ("mug", 0)])  # a deep soup bowl, a barrel mug
def test_revolved_pieces_fill_the_solid_and_leave_the_cavity_open(name, seed):
    inst = shapes.generate(name, seed)
    pieces, mesh, mm = inst.collision_parts, inst.mesh, 1e-3 / inst.scale_m
    rng = np.random.default_rng(seed)
    # the solid: surface points pushed into the wall (thinner than the wall) lie in some piece
    pts, faces = trimesh.sample.sample_surface(mesh, 500, seed=seed)
    depth = rng.uniform(0.1, 0.9, (len(pts), 1)) * inst.params["wall_thickness"] * 1e3 * mm
    solid = pts - depth * mesh.face_normals[faces]
    solid = solid[trimesh.proximity.signed_distance(mesh, solid) > 0]
    assert len(solid) > 300 and _inside_pieces(solid, pieces, tol=mm).all()  # inner wall inset 0.9 mm
    # the cavity: V-HACD filled 14-23 % of it; the pieces' chords only a thin layer at the wall
    cavity, dist = _cavity_points(mesh, _axis_x(inst), 1200, rng)
    inside = _inside_pieces(cavity, pieces)
    assert inside.mean() < 0.05
    assert not inside[dist > 3.0 * mm].any()  # no ledge: nothing 3 mm off the surface is in a piece


def test_mug_handle_pieces_leave_the_finger_hole_open():
    for seed in (0, 4):
        inst = shapes.generate("mug", seed)
        metric = _metric_from_base(inst)
        p = inst.params
        shift = metric.bounds[0] - inst.metric_mesh().bounds[0]  # from the box-centred metric frame
        pieces = [pc.copy().apply_scale(inst.scale_m).apply_translation(shift) for pc in inst.collision_parts]
        # the hole: points of the handle's plane off the wall and outside the mesh from which a ray
        # toward +x hits the handle
        wall = max(p["radius_bottom"], p["radius_top"]) + p["bulge"]
        y0, y1 = p["handle_bottom"] * p["height"], p["handle_top"] * p["height"]
        x, y = np.meshgrid(np.linspace(wall, wall + p["handle_reach"], 20), np.linspace(y0, y1, 20))
        grid = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
        grid = grid[trimesh.proximity.signed_distance(metric, grid) < -1e-4]
        hole = grid[metric.ray.intersects_any(grid, np.tile([1.0, 0.0, 0.0], (len(grid), 1)))]
        assert len(hole) > 40
        assert _inside_pieces(hole, pieces).mean() < 0.1


def test_revolved_pieces_reject_a_tiny_budget():
    # (their speed, ~50 ms against V-HACD's 1-2 s, is a benchmark figure: bench/shapes.py)
    from simdata.shapes import mug as mug_module

    params = [shapes.generate("bowl", 0).params, shapes.generate("mug", 1).params]
    with pytest.raises(ValueError, match="max_pieces"):
        bowl_module.convex_pieces(params[0], max_pieces=3)
    with pytest.raises(ValueError, match="max_pieces"):
        mug_module.convex_pieces(params[1], max_pieces=6)  # the handle leaves < 4 for the cup
