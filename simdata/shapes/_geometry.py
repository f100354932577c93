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


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One draw of ``rng.uniform(lo, hi)`` as a Python float (a shape parameter)."""
    return float(rng.uniform(lo, hi))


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


# --- Convex pieces of hollow revolved shells and swept tubes (bowl, mug) -----------------------
# A convex piece that touches a curved inner surface must contain its chords, so tiling a cavity's
# wall with P convex pieces always fills a thin layer of the cavity (for a hemispherical shell
# about pi / P of it). The tilings below keep that layer thin: bands along the profile where it
# curves, in each band as many angular sectors as its radius needs, chosen together to leave the
# least cavity volume under the hulls for the piece budget; and the inner points are inset into
# the wall by a tolerance, so a chord stands in front of the true surface only where its sag
# exceeds the inset.


def _chord_sag(points: np.ndarray) -> np.ndarray:
    """(K, K) array: [a, b] is the largest distance of points[a..b] from the line through points[a]
    and points[b] (a < b; 0 elsewhere). ``points`` is (K, D)."""
    p = np.asarray(points, dtype=np.float64)
    k = len(p)
    v = p[None, :, :] - p[:, None, :]  # [a, i] = p_i - p_a
    u = v / np.maximum(np.linalg.norm(v, axis=-1), 1e-300)[..., None]  # [a, b]: unit chord a -> b
    along = np.einsum("abd,aid->abi", u, v)
    dist = np.sqrt(np.maximum(np.einsum("aid,aid->ai", v, v)[:, None, :] - along**2, 0.0))
    i = np.arange(k)
    between = (i[None, None, :] > i[:, None, None]) & (i[None, None, :] < i[None, :, None])
    return np.where(between, dist, 0.0).max(axis=-1)


def _greedy_runs(sag: np.ndarray, tol: float) -> list[tuple[int, int]]:
    """Split indices 0..K-1 into runs [a, b] (sharing their ends) whose chord sag is at most ``tol``;
    each run is extended as far as it can go, which gives the fewest runs."""
    k = len(sag)
    runs, a = [], 0
    while a < k - 1:
        bad = np.nonzero(sag[a, a + 1 :] > tol)[0]
        b = k - 1 if len(bad) == 0 else max(a + 1, a + int(bad[0]))
        runs.append((a, b))
        a = b
    return runs


def _min_tolerance(count, tol_min: float, tol_max: float, budget: int) -> float:
    """The smallest tolerance in [tol_min, tol_max] with ``count(tol) <= budget`` (count is
    non-increasing in tol), by bisection; ``tol_min`` when that already fits."""
    if count(tol_min) <= budget:
        return tol_min
    if count(tol_max) > budget:
        raise ValueError(f"cannot tile within {budget} convex pieces")
    lo, hi = tol_min, tol_max
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if count(mid) <= budget else (mid, hi)
    return hi


def _revolved_points(profile_ry: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(M, 3) points of (radius, height) pairs revolved to the angles ``theta``, in the convention of
    :func:`revolve_y` ((r cos t, y, -r sin t)); points on the axis appear once."""
    prof = np.asarray(profile_ry, dtype=np.float64)
    axis = prof[:, 0] <= 1e-12
    ring = np.stack(
        [
            prof[~axis, 0, None] * np.cos(theta)[None],
            np.repeat(prof[~axis, 1, None], len(theta), axis=1),
            -prof[~axis, 0, None] * np.sin(theta)[None],
        ],
        axis=-1,
    ).reshape(-1, 3)
    on_axis = np.stack([np.zeros(axis.sum()), prof[axis, 1], np.zeros(axis.sum())], axis=1)
    return np.concatenate([ring, on_axis])


def _inset(curve: np.ndarray, distance: float, side: float) -> np.ndarray:
    """(K, 2) polyline moved ``distance`` along its unit normal (tangent rotated by -90 deg, times
    ``side``)."""
    tangent = np.gradient(curve, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return curve + side * distance * np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)


def _band_fill_costs(inner: np.ndarray, cand: np.ndarray, sectors: np.ndarray, inset: float) -> np.ndarray:
    """(C, C, S) estimated cavity volume (m^3) under the hulls of band [cand[a], cand[b]] of the
    inset inner wall ``inner`` (K, 2) cut into ``sectors[s]`` angular sectors (inf where a >= b).

    Within a band at profile point i the hull's face stands in front of the true surface by about
    the profile chord sag plus the angular chord sag, which falls off as 1 - v^2 across a sector
    (v in [-1, 1]), less the inset; the positive part, averaged over v in closed form, times the
    surface area 2 pi r ds is the volume.
    """
    tangent = np.gradient(inner, axis=0)
    ds = np.linalg.norm(tangent, axis=1)
    # a sector of n at radius r sags r (1 - cos(pi / n)) radially; along the surface normal that is
    # scaled by the normal's radial part, the unit tangent's vertical part
    weight = inner[:, 0] * np.abs(tangent[:, 1]) / ds
    area = 2.0 * np.pi * inner[:, 0] * ds
    k = len(inner)
    i = np.arange(k)
    v = inner[None, :, :] - inner[:, None, :]  # [a, i] = p_i - p_a
    u = v / np.maximum(np.linalg.norm(v, axis=-1), 1e-300)[..., None]
    # [a, b, i]: how far p_i lies behind the chord a -> b, on the wall's side (its right)
    behind = u[:, :, None, 1] * v[:, None, :, 0] - u[:, :, None, 0] * v[:, None, :, 1]
    # A bump toward the cavity (a lip bead) carries the hull's face over it: take the face as the
    # two chords through the point most in front of the chord.
    within = (i[None, None, :] >= i[:, None, None]) & (i[None, None, :] <= i[None, :, None])
    apex = np.where(within, behind, np.inf).argmin(axis=2)  # [a, b]
    a_, b_ = np.meshgrid(i, i, indexing="ij")
    bump = behind[a_, b_, apex] < 0.0
    two = np.where(i[None, None, :] <= apex[..., None], behind[a_, apex], behind[apex, b_])
    profile_sag = np.maximum(np.where(bump[..., None], two, behind), 0.0)[np.ix_(cand, cand)]  # C, C, K
    in_band = (i[None, None, :] >= cand[:, None, None]) & (i[None, None, :] <= cand[None, :, None])
    ends = (i[None, None, :] == cand[:, None, None]) | (i[None, None, :] == cand[None, :, None])
    w_area = np.where(in_band, np.where(ends, 0.5, 1.0) * area[None, None, :], 0.0)
    lo = profile_sag[..., None] - inset  # (C, C, K, 1): A
    hi = weight[None, None, :, None] * (1.0 - np.cos(np.pi / sectors))[None, None, None, :]  # B
    # mean over v in [0, 1] of max(A + B (1 - v^2), 0)
    reach = np.sqrt(np.clip(1.0 + lo / np.maximum(hi, 1e-300), 0.0, 1.0))
    mean = np.where(lo >= 0.0, lo + 2.0 * hi / 3.0, (lo + hi) * reach - hi * reach**3 / 3.0)
    cost = np.einsum("abk,abks->abs", w_area, mean)
    a, b = np.meshgrid(np.arange(len(cand)), np.arange(len(cand)), indexing="ij")
    cost[a >= b] = np.inf
    return cost


def _chord_depth(inner: np.ndarray, sectors: np.ndarray) -> np.ndarray:
    """(K, S) how far a chord of ``sectors[s]`` sectors through inner-wall point i stands from the
    surface: r (1 - cos(pi / n)) inward, or less where the wall or floor lies under the cut point
    (the highest lower point of ``inner`` (K, 2) at or inside the cut radius, else the floor)."""
    r, y = inner[:, 0], inner[:, 1]
    cut = r[:, None] * (1.0 - np.cos(np.pi / sectors))[None, :]  # (K, S)
    below = np.tril(np.ones((len(r), len(r)), dtype=bool), k=-1)  # [i, j]: j below i
    under = below[:, :, None] & (r[None, :, None] <= (r[:, None] - cut)[:, None, :])  # (K, K, S)
    support = np.maximum(np.where(under, y[None, :, None], -np.inf).max(axis=1), y[0])
    return np.minimum(cut, y[:, None] - support)


def revolved_shell_pieces(
    floor_ry: np.ndarray,
    outer_ry: np.ndarray,
    inner_ry: np.ndarray,
    *,
    sections: int = 64,
    max_pieces: int = 40,
    inset: float = 0.0,
    min_gain: float = 1e-3,
    max_depth: float = 0.003,
) -> list[trimesh.Trimesh]:
    """Convex pieces of a hollow solid of revolution (bowl, cup), in the frame of :func:`revolve_y`.

    The closed profile given to ``revolve_y`` is ``floor_ry`` (axis, foot, base) -> ``outer_ry``
    (outer wall bottom-up, over the lip to its top point) -> ``inner_ry`` reversed (from the lip's
    top down the inner wall) -> back to the floor. Pieces: one hull of the floor revolved all round
    (it fills a foot recess under the floor: harmless for physics), then the wall in bands along
    the profile, each band cut into angular sectors whose edges are meridians of the mesh. Bands
    and sector counts minimise the estimated cavity volume under the hulls within ``max_pieces``
    (dynamic programming over the band ends), a piece being added only if it saves ``min_gain`` of
    the cavity, and no sector's chord cutting more than ``max_depth`` into the cavity.

    The floor, outer wall and lip top are hulls of the mesh's own vertices, so those faces lie in a
    piece exactly; the inner wall's vertices are moved ``inset`` into the wall first, so a piece's
    chord stands less far into the cavity and the inner surface lies within ``inset`` of a piece.

    Args:
        floor_ry: (F, 2) (radius, height) metres: the profile points before ``outer_ry[0]`` and
            after ``inner_ry[0]`` (e.g. the axis points and the foot ring).
        outer_ry: (K_o, 2) outer wall from its lowest point up to the lip's top point.
        inner_ry: (K_i, 2) inner wall from the floor up to the lip, ending just before the lip's top
            point (the last ``outer_ry`` point), with y increasing.
        sections: the ``sections`` the mesh was revolved with.
        max_pieces: budget including the floor piece, at least 4.
        inset: metres the inner-wall points move into the wall; below the wall thickness.
        min_gain: fraction of the cavity volume a piece must save to be worth adding.
        max_depth: metres; the most a sector's chord may cut into a horizontal slice of the cavity.

    Returns:
        Convex, watertight trimeshes with outward faces: the floor first, then the bands bottom-up.
    """
    floor_ry, outer, inner = (
        np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in (floor_ry, outer_ry, inner_ry)
    )
    if len(outer) < 2 or len(inner) < 3:
        raise ValueError("revolved_shell_pieces: outer_ry needs >= 2 points and inner_ry >= 3")
    if np.any(np.diff(inner[:, 1]) <= 0):
        raise ValueError("revolved_shell_pieces: inner_ry must rise strictly (bottom-up)")
    if max_pieces < 4:
        raise ValueError(f"revolved_shell_pieces: max_pieces must be >= 4, got {max_pieces}")
    if inset < 0 or min_gain < 0 or max_depth <= 0:
        raise ValueError("revolved_shell_pieces: needs inset >= 0, min_gain >= 0 and max_depth > 0")
    # Walked bottom-up, the wall lies to the right of the inner wall (below it, or outward).
    inner_in = _inset(inner, inset, side=1.0) if inset > 0 else inner
    k = len(inner)
    cand = np.unique(np.r_[np.arange(0, k, 2), k - 1])  # band ends: every other point suffices
    budget = max_pieces - 1
    # sector counts to choose from: every count up to 12, then coarser (the estimate is flat there)
    choices = (*range(3, 13), 14, 16, 18, 20, 22, 24, 28, 32, 40, 48, 64)
    sectors = np.array([n for n in choices if n <= min(sections, budget)])
    cost = _band_fill_costs(inner_in, cand, sectors, inset)
    # A sector's chord cuts r (1 - cos(pi / n)) into the horizontal slice of the cavity at each
    # height of the band, whatever the wall's slope: a thin band (a lip) cut into few sectors is a
    # small volume but a ledge across the cavity. Where the wall below reaches under the cut (the
    # floor, a fillet, a wall flaring out) the cut only raises that surface, by the height between.
    depth = _chord_depth(inner_in, sectors)  # (K, S)
    i = np.arange(k)
    in_band = (i[None, None, :] >= cand[:, None, None]) & (i[None, None, :] <= cand[None, :, None])
    band_depth = np.where(in_band[..., None], depth[None, None], 0.0).max(axis=2)
    cost[band_depth > max_depth] = np.inf
    cavity = float(np.sum(np.pi * 0.5 * (inner[1:, 0] ** 2 + inner[:-1, 0] ** 2) * np.diff(inner[:, 1])))
    # best[c, m]: least fill of the wall up to cand[c] using m pieces
    c_n = len(cand)
    best = np.full((c_n, budget + 1), np.inf)
    best[0, 0] = 0.0
    came_from = np.zeros((c_n, budget + 1, 2), dtype=np.int64)
    used = np.arange(budget + 1)[None, :] - sectors[:, None]  # (S, M) pieces before the band
    valid = used >= 0
    for b in range(1, c_n):
        for a in range(b):
            total = np.where(valid, best[a][np.maximum(used, 0)] + cost[a, b][:, None], np.inf)
            s = np.argmin(total, axis=0)
            value = total[s, np.arange(budget + 1)]
            better = value < best[b]
            best[b, better] = value[better]
            came_from[b, better] = np.stack([np.full(better.sum(), a), s[better]], axis=1)
    m = int(np.argmin(best[-1] + min_gain * cavity * np.arange(budget + 1)))
    if not np.isfinite(best[-1, m]):
        raise ValueError(f"revolved_shell_pieces: cannot tile the wall within {max_pieces} pieces")
    bands, b = [], c_n - 1
    while b > 0:
        a, s = came_from[b, m]
        bands.append((int(cand[a]), int(cand[b]), int(sectors[s])))
        b, m = int(a), m - int(sectors[s])
    theta = 2.0 * np.pi * np.arange(sections + 1) / sections
    pieces = [_hull(_revolved_points(np.concatenate([floor_ry, outer[:1], inner[:1]]), theta[:-1]))]
    # Outer-wall runs follow the inner-wall runs at the same fraction of arc length.
    s_in = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(inner, axis=0), axis=1))])
    s_out = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(outer, axis=0), axis=1))])
    to_outer = np.abs(s_out[None, :] / s_out[-1] - s_in[:, None] / s_in[-1]).argmin(axis=1)
    to_outer[-1] = len(outer) - 1
    for a, b, n in reversed(bands):
        band = np.concatenate([outer[to_outer[a] : to_outer[b] + 1], inner_in[a : b + 1]])
        edges = np.round(np.linspace(0, sections, n + 1)).astype(int)
        for j0, j1 in zip(edges[:-1], edges[1:]):
            pieces.append(_hull(_revolved_points(band, theta[j0 : j1 + 1])))
    return pieces


def tube_convex_pieces(rings: np.ndarray, max_sag: float, max_pieces: int = 8) -> list[trimesh.Trimesh]:
    """Convex pieces of a swept tube: hulls of runs of consecutive cross-section rings.

    Args:
        rings: (N, M, 3) the tube's cross-section rings in path order (N >= 2); consecutive runs
            share their end ring, so every side face of the tube lies in a piece.
        max_sag: metres; a run ends where the centre line leaves the run's chord by more than this
            (the hull fills about that much of the inside of a bend).
        max_pieces: budget; the sag tolerance grows until the runs fit.

    Returns:
        Convex, watertight trimeshes with outward faces, in path order.
    """
    rings = np.asarray(rings, dtype=np.float64)
    if rings.ndim != 3 or rings.shape[2] != 3 or len(rings) < 2:
        raise ValueError(f"rings must be (N >= 2, M, 3), got {rings.shape}")
    if max_pieces < 1 or max_sag < 0:
        raise ValueError("tube_convex_pieces: needs max_pieces >= 1 and max_sag >= 0")
    sag = _chord_sag(rings.mean(axis=1))
    span = float(np.ptp(rings.reshape(-1, 3), axis=0).max())
    tol = _min_tolerance(lambda t: len(_greedy_runs(sag, t)), max(max_sag, 1e-9), 4.0 * span, max_pieces)
    return [_hull(rings[a : b + 1].reshape(-1, 3)) for a, b in _greedy_runs(sag, tol)]


def revolved_cup_pieces(floor_ry, outer_ry, inner_ry, lip_ry, *, sections: int, max_pieces: int,
                        inset: float) -> list[trimesh.Trimesh]:
    """:func:`revolved_shell_pieces` of a cup-like profile (bowl, mug) whose lip polyline runs from
    the top of the outer wall over the rim to the top of the inner wall: the lip is split at its
    highest point and each half joins its wall."""
    lip_ry = np.asarray(lip_ry)
    top = int(np.argmax(lip_ry[:, 1]))
    return revolved_shell_pieces(
        np.asarray(floor_ry),
        np.concatenate([outer_ry, lip_ry[: top + 1]]),
        np.concatenate([inner_ry, lip_ry[top + 1:][::-1]]),
        sections=sections, max_pieces=max_pieces, inset=inset,
    )
