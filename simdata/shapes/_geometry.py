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
