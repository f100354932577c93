"""Class-0 distractors: simple non-NOCS objects of varied shape, 5-25 cm across.

Kinds (``kind`` indexes ``KINDS``; the name is accepted too). Two aspect ratios ``aspect_a``,
``aspect_b`` in (0, 1] set the proportions, then the whole is scaled so that its largest extent is
``size`` (metres):

    box            - extents (1, a, b), edges rounded by ``rounding`` x the smallest extent;
    cylinder       - standing on its axis (y): diameter a, height b;
    cylinder_lying - the same lying along x;
    cone           - diameter a, height b, top radius ``ratio`` x base radius (0: a sharp cone);
    sphere         - diameter 1;
    ellipsoid      - semi-axes (1, a, b);
    blob           - the ellipsoid with a smooth random radial bump field of relative amplitude ``noise``;
    torus          - lying flat (axis y): outer diameter 1, tube radius ``ratio`` x the ring radius;
    l_shape        - a bar along x (length 1) and one up along y (length a), thickness ``ratio``,
                     depth b along z, rounded like the box;
    capsule        - length 1 along x, diameter a.

Every kind is a single closed, watertight solid with outward normals (manifold3d, or a displaced
icosphere for the blob) with one part ``body``. Convex collision pieces are given where they are
exact and cheap (the convex kinds themselves, the L's two bars, the torus in 10 sectors); the
blob has none, so ``ShapeInstance.collision_parts`` falls back to V-HACD.
"""
from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

from simdata.shapes import Built, check_params
from simdata.shapes._geometry import (
    frustum_between,
    hull_trimesh,
    random_color,
    rounded_box,
    solid_to_trimesh,
    tagged,
)

CATEGORY = "distractor"

KINDS = (
    "box",
    "cylinder",
    "cylinder_lying",
    "cone",
    "sphere",
    "ellipsoid",
    "blob",
    "torus",
    "l_shape",
    "capsule",
)

PARAM_RANGES = {
    "kind": (0, len(KINDS) - 1),  # index into KINDS (rounded); the name is accepted too
    "size": (0.05, 0.25),  # m, largest extent
    "aspect_a": (0.15, 1.0),
    "aspect_b": (0.15, 1.0),
    "rounding": (0.0, 0.45),  # fraction of the smallest extent (box, l_shape)
    "ratio": (0.0, 0.9),  # cone top/base radius; torus tube/ring radius; l_shape bar thickness
    "noise": (0.0, 0.3),  # blob bump amplitude, fraction of the radius
}

_SEGMENTS = 40


def sample_params(rng: np.random.Generator) -> dict[str, float | int]:
    kind = int(rng.integers(len(KINDS)))
    name = KINDS[kind]
    ratio = {
        "cone": rng.uniform(0.0, 0.7),
        "torus": rng.uniform(0.15, 0.5),
        "l_shape": rng.uniform(0.2, 0.45),
    }
    return {
        "kind": kind,
        "size": float(np.exp(rng.uniform(np.log(0.05), np.log(0.25)))),  # log-uniform: as many small as big
        "aspect_a": float(rng.uniform(0.3, 1.0)),
        "aspect_b": float(rng.uniform(0.3, 1.0)),
        "rounding": float(rng.uniform(0.0, 0.3)),
        "ratio": float(ratio.get(name, 0.5)),
        "noise": float(rng.uniform(0.1, 0.25)) if name == "blob" else 0.0,
    }


def _kind(value) -> str:
    if isinstance(value, str):
        if value not in KINDS:
            raise ValueError(f"distractor: parameter kind={value!r}: expected one of {KINDS}")
        return value
    return KINDS[int(np.clip(round(float(value)), 0, len(KINDS) - 1))]


def _torus(ring_r: float, tube_r: float):
    """Torus about the y axis (a revolved circle), unit-free; returns a manifold."""
    circle = manifold3d.CrossSection.circle(tube_r, _SEGMENTS // 2).translate([ring_r, 0.0])
    solid = manifold3d.Manifold.revolve(circle, _SEGMENTS)  # about z
    return solid.rotate([90.0, 0.0, 0.0])


def _torus_pieces(solid, rings_per_piece: int = 4) -> list[trimesh.Trimesh]:
    """Convex hulls of angular sectors of a torus about y revolved with ``_SEGMENTS`` sections.

    Neighbouring sectors share their boundary ring of vertices, so the pieces cover the whole ring.
    """
    verts = np.asarray(solid.to_mesh64().vert_properties)[:, :3]
    ring = np.round(np.arctan2(verts[:, 2], verts[:, 0]) / (2 * np.pi / _SEGMENTS)).astype(int) % _SEGMENTS
    pieces = []
    for start in range(0, _SEGMENTS, rings_per_piece):
        chosen = np.mod(ring - start, _SEGMENTS) <= rings_per_piece
        pieces.append(trimesh.convex.convex_hull(verts[chosen]))
    return pieces


def _blob(semi_axes: np.ndarray, noise: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """A star-shaped blob: icosphere with a smooth random radial field, scaled to ``semi_axes``."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    dirs = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    field = np.zeros(len(dirs))
    for _ in range(4):  # a few low-frequency waves over the sphere
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        field += np.cos(rng.uniform(1.5, 3.5) * dirs @ axis + rng.uniform(0, 2 * np.pi))
    radius = 1.0 + noise * field / 2.0  # >= 1 - 2 * noise > 0: stays star-shaped and closed
    mesh = trimesh.Trimesh(dirs * radius[:, None] * semi_axes, sphere.faces, process=False)
    return mesh


def _star_pieces(mesh: trimesh.Trimesh, subdivisions: int = 0) -> list[trimesh.Trimesh]:
    """Convex pieces of a mesh star-shaped about the origin: one hull per cone of directions (the
    faces nearest each vertex of an icosphere, 12 at ``subdivisions=0``) with the origin as apex.
    Neighbouring cones share their boundary vertices, so the pieces cover the whole solid; each
    fills in its own patch's dents only. Milliseconds, where V-HACD takes seconds."""
    axes = trimesh.creation.icosphere(subdivisions=subdivisions).vertices
    centres = mesh.triangles_center
    nearest = np.argmax(centres @ axes.T / np.linalg.norm(centres, axis=1, keepdims=True), axis=1)
    pieces = []
    for k in np.unique(nearest):
        verts = mesh.vertices[np.unique(mesh.faces[nearest == k])]
        pieces.append(trimesh.convex.convex_hull(np.vstack([verts, np.zeros((1, 3))])))
    return pieces


def build(p: dict, rng: np.random.Generator) -> Built:
    """Build one distractor from ``p`` (see ``PARAM_RANGES``) in metres, centred near the origin."""
    check_params({k: v for k, v in p.items()}, PARAM_RANGES, CATEGORY)
    kind = _kind(p["kind"])
    a, b, ratio = p["aspect_a"], p["aspect_b"], p["ratio"]
    pieces: list | None = None
    mesh = None
    if kind == "box":
        ext = np.array([1.0, a, b])
        solid = rounded_box(ext, p["rounding"] * ext.min())
    elif kind in ("cylinder", "cylinder_lying"):
        axis = np.array([0.0, 1.0, 0.0]) if kind == "cylinder" else np.array([1.0, 0.0, 0.0])
        solid = frustum_between(-axis * b / 2, axis * b / 2, a / 2, segments=_SEGMENTS)
    elif kind == "cone":
        solid = frustum_between([0, -b / 2, 0], [0, b / 2, 0], a / 2, ratio * a / 2, segments=_SEGMENTS)
    elif kind == "sphere":
        solid = manifold3d.Manifold.sphere(0.5, _SEGMENTS)
    elif kind == "ellipsoid":
        solid = manifold3d.Manifold.sphere(1.0, _SEGMENTS).scale([1.0, a, b])
    elif kind == "torus":
        tube = float(np.clip(ratio, 0.1, 0.7))
        ring = 0.5 / (1.0 + tube)  # outer diameter 1
        solid = _torus(ring, tube * ring)
        pieces = _torus_pieces(solid)
    elif kind == "l_shape":
        t = float(np.clip(ratio, 0.1, 0.6))
        height = max(a, t + 0.05)  # the upright bar must stand above the horizontal one
        r = p["rounding"] * min(t, b)
        bar_x = rounded_box([1.0, t, b], r).translate([0.5, t / 2, 0.0])
        bar_y = rounded_box([t, height, b], r).translate([t / 2, height / 2, 0.0])
        solid = bar_x + bar_y
        pieces = [hull_trimesh(bar_x), hull_trimesh(bar_y)]
    elif kind == "capsule":
        radius = a / 2
        ball = manifold3d.Manifold.sphere(radius, _SEGMENTS)
        ends = [ball.translate([-0.5 + radius, 0, 0]), ball.translate([0.5 - radius, 0, 0])]
        solid = manifold3d.Manifold.batch_hull(ends)
    else:  # blob
        mesh = _blob(np.array([0.5, 0.5 * a, 0.5 * b]), p["noise"], rng)
        pieces = _star_pieces(mesh)
        solid = None

    color = random_color(rng)
    if solid is not None:
        solid, sid = tagged(solid)
        if pieces is None:
            pieces = [hull_trimesh(solid)]
        mesh, face_parts = solid_to_trimesh(solid, {sid: 0}, color[None, :])
    else:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.tile(color, (len(mesh.faces), 1)))
        face_parts = np.zeros(len(mesh.faces), dtype=np.int32)
    # scale so the largest extent is `size`
    scale = p["size"] / float(mesh.extents.max())
    mesh.apply_scale(scale)
    if pieces is not None:
        pieces = [piece.copy() for piece in pieces]
        for piece in pieces:
            piece.apply_scale(scale)
    return Built(
        mesh=mesh,
        face_parts=face_parts,
        part_names=("body",),
        material={"metallic": float(rng.choice([0.0, rng.uniform(0.3, 0.9)], p=[0.7, 0.3])),
                  "roughness": float(rng.uniform(0.2, 0.9))},
        convex_pieces=pieces,
    )
