"""Mesh-building helpers shared by the category generators (plain functions on NumPy arrays).

All helpers build in an arbitrary metric-like frame; :func:`to_nocs` then centres the mesh on its
tight axis-aligned bounding box and scales the box diagonal to 1 (the NOCS frame).
"""
from __future__ import annotations

import numpy as np
import trimesh

#: Rotation taking trimesh's revolve axis (+z) to the NOCS up axis (+y), keeping a right-handed frame.
_Z_TO_Y = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def revolve_y(profile_ry: np.ndarray, sections: int = 64) -> trimesh.Trimesh:
    """Revolve a profile about the +y axis.

    Args:
        profile_ry: (N, 2) polyline of (radius, height) pairs. A closed solid needs the profile to
            start and end on the axis (radius 0); trimesh then produces a watertight mesh.
        sections: number of angular sections.

    Returns:
        The surface of revolution with y up and outward normals.
    """
    profile_ry = np.asarray(profile_ry, dtype=np.float64)
    if profile_ry.ndim != 2 or profile_ry.shape[1] != 2:
        raise ValueError(f"profile must be (N, 2) (radius, height), got {profile_ry.shape}")
    if np.any(profile_ry[:, 0] < 0):
        raise ValueError("profile radii must be non-negative")
    mesh = trimesh.creation.revolve(profile_ry, sections=sections)
    mesh.apply_transform(_Z_TO_Y)
    mesh.fix_normals()
    return mesh


def to_nocs(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, float, np.ndarray]:
    """Centre ``mesh`` on its tight bounding box and scale its diagonal to 1.

    Returns:
        (nocs_mesh, diagonal, centre): the NOCS-frame mesh (a copy), the original box diagonal and
        the original box centre (3,), so that ``original = nocs * diagonal + centre``.
    """
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2.0
    diagonal = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diagonal) or diagonal <= 0:
        raise ValueError("cannot normalise a degenerate mesh")
    out = mesh.copy()
    out.apply_translation(-centre)
    out.apply_scale(1.0 / diagonal)
    return out, diagonal, centre


def concatenate_parts(
    parts: list[tuple[str, trimesh.Trimesh, np.ndarray]],
) -> tuple[trimesh.Trimesh, np.ndarray, tuple[str, ...]]:
    """Join named, coloured parts into one mesh.

    Args:
        parts: list of (part_name, mesh, rgba uint8 (4,)) triples; several parts may share a name.

    Returns:
        (mesh, face_parts, part_names): the joined mesh with per-face colours, an (F,) int array
        giving each face's index into ``part_names``.
    """
    names: list[str] = []
    meshes = []
    labels = []
    for name, part, rgba in parts:
        if name not in names:
            names.append(name)
        part = part.copy()
        part.visual = trimesh.visual.ColorVisuals(
            part, face_colors=np.tile(np.asarray(rgba, dtype=np.uint8), (len(part.faces), 1))
        )
        meshes.append(part)
        labels.append(np.full(len(part.faces), names.index(name), dtype=np.int32))
    mesh = trimesh.util.concatenate(meshes)
    return mesh, np.concatenate(labels), tuple(names)


def random_color(rng: np.random.Generator, saturation=(0.2, 0.9), value=(0.25, 0.95)) -> np.ndarray:
    """A random opaque RGBA uint8 colour drawn in HSV space."""
    import colorsys

    h = rng.uniform(0, 1)
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return np.array([r * 255, g * 255, b * 255, 255], dtype=np.uint8)


# --- Labelled constructive solid geometry (manifold3d) ----------------------------------------
# Boolean unions of the parts are what make a multi-part object watertight. manifold3d keeps, for
# every output triangle, the id of the input solid it came from (``run_original_id``), so part
# labels survive the booleans: tag each primitive with :func:`tagged`, combine, then convert with
# :func:`solid_to_trimesh`.


def tagged(solid):
    """Mark a manifold3d solid as an original; returns (solid, original_id) for part labelling."""
    solid = solid.as_original()
    return solid, int(solid.original_id())


def solid_to_trimesh(
    solid, part_of_id: dict[int, int], part_colors: np.ndarray, default_part: int = 0
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Convert a manifold3d solid into a coloured trimesh with per-face part labels.

    Args:
        solid: ``manifold3d.Manifold`` built from :func:`tagged` primitives.
        part_of_id: original id -> part index (the tool of a subtraction labels the faces it cut).
        part_colors: (P, 4) uint8 RGBA colour of each part index.
        default_part: part of faces whose original id is not in ``part_of_id``.

    Returns:
        (mesh, face_parts): the mesh (same units as the solid, outward normals, watertight as the
        solid is a manifold) and its (F,) int32 part index per face.
    """
    if solid.is_empty():
        raise ValueError("solid_to_trimesh: the solid is empty (degenerate parameters?)")
    out = solid.to_mesh64()
    verts = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    face_parts = np.full(len(faces), default_part, dtype=np.int32)
    run_index = np.asarray(out.run_index, dtype=np.int64) // 3  # tri_verts index -> triangle index
    for k, original in enumerate(np.asarray(out.run_original_id)):
        face_parts[run_index[k] : run_index[k + 1]] = part_of_id.get(int(original), default_part)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    colors = np.asarray(part_colors, dtype=np.uint8)[face_parts]
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colors)
    return mesh, face_parts


def hull_trimesh(solid) -> trimesh.Trimesh:
    """Convex hull of a manifold3d solid's vertices as a trimesh (a convex collision piece)."""
    verts = np.asarray(solid.to_mesh64().vert_properties, dtype=np.float64)[:, :3]
    return trimesh.convex.convex_hull(verts)


def frustum_between(p0, p1, r0: float, r1: float | None = None, *, segments: int = 32):
    """A closed cylinder (or cone frustum) from point ``p0`` (radius r0) to ``p1`` (radius r1).

    Points are (3,) in metres; returns a ``manifold3d.Manifold``.
    """
    import manifold3d

    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length <= 0 or r0 < 0:
        raise ValueError("frustum_between: needs p0 != p1 and non-negative radii")
    r1 = r0 if r1 is None else r1
    cyl = manifold3d.Manifold.cylinder(length, r0, r1, circular_segments=segments)
    return cyl.transform(_frame_to(axis / length, p0))


def _frame_to(direction: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(3, 4) affine transform taking +z to the unit ``direction`` and the origin to ``origin``."""
    z = direction
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z, origin])


def rounded_rect_prism(size_x: float, size_y: float, height: float, radius: float, segments: int = 32):
    """A box whose four edges parallel to z are rounded with ``radius``; centred on the origin.

    (size_x, size_y) is the rectangle in the xy plane, ``height`` the extent along z. radius 0 gives
    a plain box. Returns a ``manifold3d.Manifold`` (convex).
    """
    import manifold3d

    radius = float(min(radius, 0.499 * size_x, 0.499 * size_y))
    if radius > 1e-6:
        section = manifold3d.CrossSection.square([size_x - 2 * radius, size_y - 2 * radius], center=True)
        section = section.offset(radius, manifold3d.JoinType.Round, circular_segments=segments)
    else:
        section = manifold3d.CrossSection.square([size_x, size_y], center=True)
    return manifold3d.Manifold.extrude(section, height).translate([0.0, 0.0, -height / 2.0])


def rounded_box(extents, radius: float, segments: int = 12):
    """A box with all edges and corners rounded (hull of 8 spheres); centred on the origin.

    Returns a ``manifold3d.Manifold`` (convex); ``radius`` is capped at just under half the
    smallest extent.
    """
    import manifold3d

    ext = np.asarray(extents, dtype=np.float64)
    radius = float(min(radius, 0.499 * ext.min()))
    if radius <= 1e-6:
        return manifold3d.Manifold.cube(ext, center=True)
    ball = np.asarray(manifold3d.Manifold.sphere(radius, segments).to_mesh64().vert_properties)[:, :3]
    half = ext / 2.0 - radius
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    return manifold3d.Manifold.hull_points((corners[:, None, :] + ball[None, :, :]).reshape(-1, 3))


def arc_points(centre, radius: float, angle0: float, angle1: float, n: int) -> np.ndarray:
    """(n, 2) points on a circular arc from ``angle0`` to ``angle1`` (radians, counter-clockwise
    for angle1 > angle0) about ``centre`` (2,); both ends included. Used for profile fillets/lips."""
    t = np.linspace(angle0, angle1, n)
    return np.asarray(centre, dtype=np.float64) + radius * np.stack([np.cos(t), np.sin(t)], axis=1)


def elliptic_tube(
    path: np.ndarray, side: np.ndarray, half_widths: tuple[float, float], sections: int = 16
) -> trimesh.Trimesh:
    """A closed tube with an elliptic cross-section swept along a planar polyline.

    Args:
        path: (N, 3) polyline, N >= 2, lying in a plane whose normal is ``side``.
        side: (3,) unit normal of the path's plane (the tube's constant binormal).
        half_widths: (a, b): semi-axis in the plane (perpendicular to the path) and along ``side``.
        sections: points per cross-section ring. Even counts make the ring mirror-symmetric
            through the path's plane.

    Returns:
        A watertight tube with flat end caps and outward normals (same units as ``path``). The
        ends are not rounded: callers sink them into another solid before a union.
    """
    path = np.asarray(path, dtype=np.float64)
    side = np.asarray(side, dtype=np.float64)
    side = side / np.linalg.norm(side)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2:
        raise ValueError(f"path must be (N >= 2, 3), got {path.shape}")
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.cross(side, tangent)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    a, b = half_widths
    alpha = 2.0 * np.pi * np.arange(sections) / sections
    rings = (
        path[:, None, :]
        + a * np.cos(alpha)[None, :, None] * normal[:, None, :]
        + b * np.sin(alpha)[None, :, None] * side[None, None, :]
    )
    n, m = len(path), sections
    vertices = np.concatenate([rings.reshape(-1, 3), path[[0, -1]]])
    i = np.arange(n - 1)[:, None] * m
    j = np.arange(m)[None, :]
    j1 = (j + 1) % m
    v00, v01, v10, v11 = i + j, i + j1, i + m + j, i + m + j1
    side_faces = np.concatenate(
        [np.stack([v00, v10, v11], -1).reshape(-1, 3), np.stack([v00, v11, v01], -1).reshape(-1, 3)]
    )
    start, end = n * m, n * m + 1
    # Cap windings match the side strips' boundary edges (ring 0 runs j1 -> j, the last j -> j1).
    cap0 = np.stack([np.full(m, start), j.ravel(), j1.ravel()], axis=1)
    cap1 = np.stack([np.full(m, end), (n - 1) * m + j1.ravel(), (n - 1) * m + j.ravel()], axis=1)
    tube = trimesh.Trimesh(vertices, np.concatenate([side_faces, cap0, cap1]), process=False)
    if tube.volume < 0:
        tube.invert()
    return tube


def union_labelled(meshes: list[trimesh.Trimesh]) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Boolean union of watertight meshes with manifold3d, keeping each face's provenance.

    Returns:
        (mesh, source): the union (watertight, outward normals) and an (F,) int array giving, for
        every face, the index into ``meshes`` of the input it came from. Provenance comes from
        manifold's run ids, so it is exact, unlike guessing parts from face positions afterwards.
    """
    import manifold3d

    solids, ids = [], []
    for k, mesh in enumerate(meshes):
        if not mesh.is_watertight:
            raise ValueError(f"meshes[{k}] is not watertight; a boolean union needs closed solids")
        m = manifold3d.Manifold(
            manifold3d.Mesh64(
                vert_properties=np.asarray(mesh.vertices, dtype=np.float64),
                tri_verts=np.asarray(mesh.faces, dtype=np.uint64),
            )
        ).as_original()
        if m.status() != manifold3d.Error.NoError:
            raise ValueError(f"meshes[{k}] is not a valid manifold: {m.status()}")
        solids.append(m)
        ids.append(m.original_id())
    result = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    out = result.to_mesh64()
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    vertices = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    source = np.full(len(faces), -1, dtype=np.int64)
    run_index = np.asarray(out.run_index, dtype=np.int64) // 3  # run_index counts tri_verts entries
    for run, original in enumerate(np.asarray(out.run_original_id)):
        source[run_index[run] : run_index[run + 1]] = ids.index(int(original))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return mesh, source


def lathe_convex_pieces(
    profile_ry: np.ndarray, cuts_y: np.ndarray, sections: int = 24
) -> list[trimesh.Trimesh]:
    """Convex pieces of a solid of revolution about +y, one hull per slab between cut heights.

    Args:
        profile_ry: (N, 2) (radius, height) profile of a solid whose outline is a single-valued
            radius r(y) (flat steps allowed), as given to :func:`revolve_y`.
        cuts_y: (K,) increasing heights; slabs [cuts_y[k], cuts_y[k+1]]. Cut where the profile
            turns from convex to concave (shoulder, neck, waist) so each hull stays close.
        sections: angular samples of each ring (inscribed in the true circle).

    Returns:
        K - 1 convex meshes in the frame of ``revolve_y(profile_ry)``.
    """
    prof = np.asarray(profile_ry, dtype=np.float64)
    cuts = np.asarray(cuts_y, dtype=np.float64)
    if np.any(np.diff(cuts) <= 0):
        raise ValueError("cuts_y must be strictly increasing")
    theta = 2.0 * np.pi * np.arange(sections) / sections
    pieces = []
    for y0, y1 in zip(cuts[:-1], cuts[1:]):
        radii, heights = [], []
        for (ra, ya), (rb, yb) in zip(prof[:-1], prof[1:]):
            if y0 <= ya <= y1:
                radii.append(ra), heights.append(ya)
            lo, hi = min(ya, yb), max(ya, yb)
            for yc in (y0, y1):  # where the segment crosses a cut, add the crossing ring
                if lo < yc < hi:
                    radii.append(ra + (rb - ra) * (yc - ya) / (yb - ya)), heights.append(yc)
        radii, heights = np.asarray(radii), np.asarray(heights)
        keep = radii > 1e-9
        ring = np.stack(
            [
                radii[keep, None] * np.cos(theta)[None],
                np.repeat(heights[keep, None], sections, axis=1),
                -radii[keep, None] * np.sin(theta)[None],
            ],
            axis=-1,
        ).reshape(-1, 3)
        pieces.append(_hull(ring))
    return pieces


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    """Convex hull of (N, 3) points with outward faces; cheaper than trimesh's repairing hull."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    tri = points[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # qhull's simplices are unoriented; its facet equations give the outward normal.
    flip = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    used = np.unique(faces)  # drop interior points
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return trimesh.Trimesh(points[used], remap[faces], process=False)


def paint_faces(mesh: trimesh.Trimesh, face_parts: np.ndarray, part_rgba: np.ndarray) -> trimesh.Trimesh:
    """Colour each face of ``mesh`` (in place) by its part: ``part_rgba[face_parts[f]]``.

    Args:
        face_parts: (F,) int part index per face.
        part_rgba: (P, 4) uint8 colour per part.
    """
    colors = np.asarray(part_rgba, dtype=np.uint8)[np.asarray(face_parts)]
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colors)
    return mesh
