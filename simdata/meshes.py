"""Scenes from your own meshes: a folder of mesh files turned into NOCS-frame shape instances.

Layout (one object per file)::

    DIR/<category>/<name>.{obj,ply,glb,stl}     category: bottle, bowl, camera, can, laptop, mug,
    DIR/<category>/<name>.json                  or distractor (class 0); the sidecar is optional

The sidecar says how the file is oriented and sized (every key optional)::

    {"up": "+z", "front": "+y", "unit": "mm", "scale_m": 0.12, "handle_faces": [10, 11, ...]}

* ``up``: the file's axis that becomes NOCS +y (default ``"+y"``); ``front``: the file's axis
  that becomes NOCS +x, the category's front (the mug's handle, the camera's lens, the laptop's
  opening side; default ``"+x"``). One of ``+x -x +y -y +z -z`` each, perpendicular.
* ``unit``: the file's length unit, ``"m"`` (default) or ``"mm"``. Without ``unit`` (and without
  ``scale_m``), a box diagonal over 2 m or under 1 cm is refused as "wrong units".
* ``scale_m``: the metric box diagonal to rescale the object to (after ``unit``).
* ``handle_faces`` (mugs): indices of the handle's faces, in the file's face order (as
  ``trimesh.load(file, force="mesh", process=False)`` reads it). Without it the handle is found
  geometrically: in the NOCS orientation the body's radius is half the mesh's extent along z (the
  handle is thin across z), its axis lies that radius inside the -x end of the box, and the faces
  whose centroid lies farther than 1.02 radii from the axis toward +x are the handle. This suits
  a mug whose handle sticks out along +x (give ``front`` if it sticks out elsewhere).

:func:`load_mesh_folder` returns ``{category: [ShapeInstance, ...]}``: each mesh rotated into the
NOCS orientation, centred on its tight box and scaled to diagonal 1 (``scale_m`` = the metric
diagonal), with convex collision pieces from V-HACD (``vhacdx`` through trimesh). A mesh that is
not watertight is repaired with trimesh (merge vertices, fill holes, fix winding) if it can be,
otherwise physics uses its convex hull; either is said with a ``UserWarning``. A mug gets SPD's
body shift and scale (``mug_meta``) from its body axis, exactly as the procedural mugs do. Model
ids are ``<category>-mesh-<stem>-<8 hex digits of the file path>``, so ``mug/pbmug.obj`` gives
``mug-mesh-pbmug-1a2b3c4d``. Meshes that cannot be used raise ``ValueError`` naming the file.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from simdata import categories, shapes
from simdata.shapes import Built, ShapeInstance
from simdata.utils.checks import check_integer, check_number

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".stl")
#: Files besides meshes and sidecars that may sit in a category folder (materials, textures).
COMPANION_SUFFIXES = (".mtl", ".png", ".jpg", ".jpeg", ".bmp", ".tga", ".txt", ".md")
FOLDER_CATEGORIES = tuple(categories.NAMES) + ("distractor",)
SIDECAR_KEYS = ("up", "front", "unit", "scale_m", "handle_faces")
UNITS = {"m": 1.0, "mm": 0.001}
#: Box diagonal (m) outside which a file without "unit" or "scale_m" is refused as wrong units.
DIAGONAL_RANGE_M = (0.01, 2.0)
AXES = {f"{sign}{name}": (1.0 if sign == "+" else -1.0) * np.eye(3)[i]
        for i, name in enumerate("xyz") for sign in "+-"}
HANDLE_MARGIN = 1.02

_CACHE: dict[tuple, dict[str, list[ShapeInstance]]] = {}


def load_mesh_folder(root: str | os.PathLike, split: str = "train") -> dict[str, list[ShapeInstance]]:
    """Category name -> shape instances of every mesh under ``root`` (see the module docstring).

    Instances are listed in file-name order per category; ``split`` is recorded on them (the
    scene's split). Loading is cached per process (keyed by the folder's file names, sizes and
    modification times), since the convex decomposition costs about a second a mesh.

    Raises:
        ValueError: naming the folder or file: not a folder, no meshes, an unknown category folder,
            a file that cannot be read, an empty mesh, wrong units, a bad sidecar.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"meshes folder {root}: not a folder")
    if split not in shapes.SPLITS:
        raise ValueError(f"split must be one of {list(shapes.SPLITS)}, got {split!r}")
    files = _mesh_files(root)
    signature = tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file())
    key = (str(root.resolve()), split, signature)
    if key not in _CACHE:
        pool: dict[str, list[ShapeInstance]] = {}
        for category, path in files:
            pool.setdefault(category, []).append(load_mesh(path, category, split, root))
        _CACHE[key] = pool
    return {c: list(v) for c, v in _CACHE[key].items()}


def _mesh_files(root: Path) -> list[tuple[str, Path]]:
    out = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith("."):
            continue
        if not entry.is_dir():
            raise ValueError(f"{entry}: meshes go into category folders, {root}/<category>/<name>.obj "
                             f"(categories: {', '.join(FOLDER_CATEGORIES)})")
        if entry.name not in FOLDER_CATEGORIES:
            raise ValueError(f"{entry}: unknown category folder {entry.name!r}; expected one of "
                             f"{list(FOLDER_CATEGORIES)}")
        for path in sorted(entry.iterdir()):
            suffix = path.suffix.lower()
            if path.name.startswith(".") or path.is_dir():
                continue
            if suffix in MESH_SUFFIXES:
                out.append((entry.name, path))
            elif suffix == ".json":
                if not any(path.with_suffix(s).exists() or path.with_suffix(s.upper()).exists()
                           for s in MESH_SUFFIXES):
                    raise ValueError(f"{path}: sidecar without a mesh file of the same name "
                                     f"({', '.join(MESH_SUFFIXES)})")
            elif suffix not in COMPANION_SUFFIXES:
                raise ValueError(f"{path}: unsupported file type {suffix!r}; meshes are "
                                 f"{', '.join(MESH_SUFFIXES)}")
    if not out:
        raise ValueError(f"meshes folder {root}: no mesh files ({', '.join(MESH_SUFFIXES)}) in "
                         f"{root}/<category>/")
    return out


def read_sidecar(mesh_path: str | os.PathLike) -> dict[str, Any]:
    """The validated sidecar of ``mesh_path`` (``<name>.json`` beside it), {} if there is none."""
    path = Path(mesh_path).with_suffix(".json")
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: bad sidecar JSON: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: bad sidecar JSON: expected an object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SIDECAR_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown sidecar key(s) {unknown}; known: {list(SIDECAR_KEYS)}")
    for name in ("up", "front"):
        if name in data and data[name] not in AXES:
            raise ValueError(f"{path}: {name!r} must be one of {list(AXES)}, got {data[name]!r}")
    up, front = AXES[data.get("up", "+y")], AXES[data.get("front", "+x")]
    if abs(up @ front) > 0.5:
        raise ValueError(f"{path}: 'up' ({data.get('up', '+y')}) and 'front' ({data.get('front', '+x')}) "
                         "must be perpendicular axes")
    if "unit" in data and data["unit"] not in UNITS:
        raise ValueError(f"{path}: 'unit' must be one of {list(UNITS)}, got {data['unit']!r}")
    if "scale_m" in data:
        v = data["scale_m"]
        check_number(v, f"{path}: 'scale_m' (a box diagonal in metres)", 0.001, 10.0)
    if "handle_faces" in data:
        v = data["handle_faces"]
        if not isinstance(v, list) or not v:
            raise ValueError(f"{path}: 'handle_faces' must be a non-empty list of face indices, got {v!r}")
        for i in v:
            check_integer(i, f"{path}: 'handle_faces' entry", lo=0, hi=2**31 - 1)
    return data


def orientation(up: str = "+y", front: str = "+x") -> np.ndarray:
    """(3, 3) rotation taking the file's ``front`` axis to NOCS +x and its ``up`` axis to +y."""
    f, u = AXES[front], AXES[up]
    return np.stack([f, u, np.cross(f, u)])


def load_mesh(path: str | os.PathLike, category: str, split: str = "train",
              root: str | os.PathLike | None = None) -> ShapeInstance:
    """One mesh file as a NOCS-frame :class:`ShapeInstance` of ``category`` (module docstring).

    ``root`` only shapes the model id's digest (the path relative to it), so a folder gives the
    same ids wherever it is mounted. A mesh the geometry cannot use (flat: no volume for a hull
    or a collision shape) raises a one-line ValueError naming the file, as every other bad file.
    """
    try:
        return _load_mesh(Path(path), category, split, root)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - qhull / V-HACD / trimesh on a degenerate mesh
        text = " ".join(str(e).split())
        raise ValueError(f"{path}: a mesh without volume (flat or degenerate?): its convex hull or collision "
                         f"shape cannot be built ({type(e).__name__}: {text[:200]})") from None


def _load_mesh(path: Path, category: str, split: str, root) -> ShapeInstance:
    if category not in FOLDER_CATEGORIES:
        raise ValueError(f"{path}: unknown category {category!r}; expected one of {list(FOLDER_CATEGORIES)}")
    side = read_sidecar(path)
    mesh = _read(path)
    handle = _handle_mask_from_sidecar(path, side, len(mesh.faces)) if category == "mug" else None
    convex_hull_only = _make_watertight(mesh, path)
    if not abs(float(mesh.convex_hull.volume)) > 0:  # no hull, no collision shape, no mass
        raise ValueError(f"{path}: a flat mesh (its convex hull has no volume): a physics body needs a solid")
    if handle is not None and len(mesh.faces) > len(handle):  # faces added by hole filling: body
        handle = np.r_[handle, np.zeros(len(mesh.faces) - len(handle), dtype=bool)]

    mesh.apply_transform(_homogeneous(orientation(side.get("up", "+y"), side.get("front", "+x"))))
    mesh.apply_scale(UNITS[side.get("unit", "m")])
    diag = float(np.linalg.norm(mesh.extents))
    if "scale_m" in side:
        mesh.apply_scale(side["scale_m"] / diag)
    elif "unit" not in side and not DIAGONAL_RANGE_M[0] <= diag <= DIAGONAL_RANGE_M[1]:
        raise ValueError(
            f"{path}: box diagonal {diag:.4g} m is outside [{DIAGONAL_RANGE_M[0]}, {DIAGONAL_RANGE_M[1]}] m: "
            f"wrong units? say so in {path.with_suffix('.json').name}: {{\"unit\": \"mm\"}} (or \"m\"), "
            "or {\"scale_m\": <diagonal in m>}")

    face_parts = np.zeros(len(mesh.faces), dtype=np.int32)
    part_names: tuple[str, ...] = ("body",)
    axis_x = axis_z = None
    if category == "mug":
        if handle is None:
            handle = _find_handle(mesh, path)
        axis_x, axis_z = _body_axis(mesh, handle)
        face_parts = handle.astype(np.int32)
        part_names = ("body", "handle")
    rel = path.relative_to(root) if root is not None and path.is_relative_to(root) else path.name
    digest = hashlib.sha1(str(rel).replace(os.sep, "/").encode()).hexdigest()[:8]
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", path.stem).strip("_") or "mesh"
    model_id = f"{category}-mesh-{stem}-{digest}"
    _paint(mesh, model_id)
    built = Built(
        mesh=mesh, face_parts=face_parts, part_names=part_names,
        material={"metallic": 0.0, "roughness": 0.5}, body_axis_x=axis_x, body_axis_z=axis_z,
        # a convex mesh is its own single piece; an open one falls back to its hull; else V-HACD
        convex_pieces=[mesh.convex_hull] if convex_hull_only else ([mesh.copy()] if mesh.is_convex else None),
    )
    seed = zlib.crc32(model_id.encode()) & 0x7FFFFFFF
    inst = shapes.from_built(built, category, split, seed, {"source_file": str(path)}, model_id)
    inst.collision_parts  # noqa: B018  (V-HACD now, once: cached on the instance)
    return inst


def _homogeneous(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _read(path: Path) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: cannot read the mesh: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: empty mesh (no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{path}: vertices hold NaN or inf")
    if not np.linalg.norm(mesh.extents) > 0:
        raise ValueError(f"{path}: empty mesh (all vertices in one point)")
    mesh.merge_vertices()  # keeps the faces (and their order), joins duplicated corners
    return mesh


def _make_watertight(mesh: trimesh.Trimesh, path: Path) -> bool:
    """Repair in place where trimesh can; True if the mesh stays open (physics: convex hull)."""
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
        if mesh.is_watertight:
            warnings.warn(f"{path}: mesh was not watertight; repaired (holes filled)", UserWarning, stacklevel=3)
        else:
            warnings.warn(f"{path}: mesh is not watertight and cannot be repaired; physics uses its "
                          "convex hull", UserWarning, stacklevel=3)
            return True
    trimesh.repair.fix_normals(mesh)  # consistent, outward winding: the renderer culls back faces
    if mesh.volume <= 0:
        warnings.warn(f"{path}: mesh encloses no volume; physics uses its convex hull", UserWarning, stacklevel=3)
        return True
    return False


def _handle_mask_from_sidecar(path: Path, side: dict, n_faces: int) -> np.ndarray | None:
    if "handle_faces" not in side:
        return None
    idx = np.asarray(side["handle_faces"], dtype=np.int64)
    if idx.max() >= n_faces:
        raise ValueError(f"{path.with_suffix('.json')}: handle_faces index {int(idx.max())} out of range "
                         f"(the mesh has {n_faces} faces)")
    mask = np.zeros(n_faces, dtype=bool)
    mask[idx] = True
    return mask


def _find_handle(mesh: trimesh.Trimesh, path: Path) -> np.ndarray:
    """Faces of the part sticking out along +x beyond the body (metric, NOCS orientation)."""
    lo, hi = mesh.bounds
    radius = (hi[2] - lo[2]) / 2
    axis_x = lo[0] + radius
    handle = mesh.triangles_center[:, 0] > axis_x + HANDLE_MARGIN * radius
    if not handle.any() or handle.all():
        raise ValueError(f"{path}: no handle found (no faces stick out along +x beyond the body); "
                         "name them in the sidecar's \"handle_faces\", or give \"front\" (the handle's side)")
    return handle


def _body_axis(mesh: trimesh.Trimesh, handle: np.ndarray) -> tuple[float, float]:
    """(x, z) of the body's axis: the centre of the body faces' box."""
    body = mesh.vertices[np.unique(mesh.faces[~handle])]
    lo, hi = body.min(axis=0), body.max(axis=0)
    return float((lo[0] + hi[0]) / 2), float((lo[2] + hi[2]) / 2)


def _paint(mesh: trimesh.Trimesh, model_id: str) -> None:
    """Per-face RGBA colours: the file's own (vertex colours or a texture's average), else one
    colour drawn from the model id."""
    kind = mesh.visual.kind
    if kind == "texture":
        try:
            mesh.visual = mesh.visual.to_color()
            kind = "vertex"
        except Exception:  # a texture trimesh cannot sample (missing image): colour it ourselves
            kind = None
    if kind in ("vertex", "face"):
        colors = np.asarray(mesh.visual.face_colors, dtype=np.uint8)
        if len(colors) == len(mesh.faces):
            mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colors)
            return
    rng = np.random.default_rng(zlib.crc32(model_id.encode()))
    rgb = rng.integers(50, 230, 3)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.tile(np.r_[rgb, 255], (len(mesh.faces), 1)))
