"""Procedural shapes of the six NOCS categories.

Public API (used by tools outside the project exactly as written)::

    from simdata import shapes
    inst = shapes.generate("mug", seed=3, split="train")
    inst.mesh          # trimesh.Trimesh in the NOCS frame (bbox-centred, diagonal 1, y up)
    inst.scale_m       # metric bounding-box diagonal; metric mesh = mesh * scale_m
    inst.collision_parts  # convex pieces (NOCS frame) for physics
    inst.texture       # shapes.textures.Texture: atlas image, per-corner UVs, per-part PBR
    inst.textured_mesh()  # the mesh with its UVs and a PBR material (trimesh TextureVisuals)

Each category has its own module with a ``sample_params(rng)`` and a ``build(params)``; the
module's ``PARAM_RANGES`` lists every parameter with its valid interval, so overrides are checked.
``split`` selects disjoint random streams, so a test instance never appears in training.
"""
from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from simdata import categories
from simdata.shapes._geometry import to_nocs
from simdata.utils.checks import check_integer

SPLITS = ("train", "val", "test")
_SPLIT_INDEX = {name: i for i, name in enumerate(SPLITS)}


@dataclass(eq=False)
class ShapeInstance:
    """One generated object instance.

    Attributes:
        category: category name (``"bottle"`` ... ``"mug"``), or ``"distractor"`` (class 0).
        class_id: NOCS class id (0 for distractors).
        instance_id: unique, stable model id (no spaces), e.g. ``"mug-train-0000003"``.
        split: ``train`` / ``val`` / ``test``.
        seed: the seed it was generated from.
        mesh: NOCS-frame mesh (bbox-centred, diagonal 1) with per-face RGBA colours.
        scale_m: metric bounding-box diagonal (SPD's ``scales``, the paper's L).
        params: the sampled (or overridden) shape parameters, metres and radians.
        face_parts: (F,) index of each face into ``part_names`` (e.g. the mug's ``"handle"``).
        part_names: names of the parts.
        material: rendering material: ``metallic``, ``roughness`` (floats).
        body_shift: mugs only, SPD's mug_meta T0 (3,): NOCS shift that centres the body on its axis.
        body_scale: mugs only, SPD's mug_meta s0: rescale after the shift (docs/CONVENTIONS.md).
        textured: whether the instance has a procedural :attr:`texture` (the generators'
            instances do; a mesh of your own keeps its colours).
    """

    category: str
    class_id: int
    instance_id: str
    split: str
    seed: int
    mesh: trimesh.Trimesh
    scale_m: float
    params: dict[str, Any]
    face_parts: np.ndarray
    part_names: tuple[str, ...]
    material: dict[str, float] = field(default_factory=dict)
    body_shift: np.ndarray | None = None
    body_scale: float | None = None
    convex_pieces: list[trimesh.Trimesh] | None = None
    textured: bool = False

    @functools.cached_property
    def texture(self):
        """The :class:`simdata.shapes.textures.Texture` of a generated instance (None unless
        ``textured``), drawn from its own random stream of (category, split, seed)."""
        if not self.textured:
            return None
        from simdata.shapes.textures import make_texture

        rng = np.random.default_rng([self.class_id, _SPLIT_INDEX[self.split], self.seed, 0x7E47])
        return make_texture(self.category, self.mesh, self.face_parts, self.part_names, rng)

    def textured_mesh(self) -> trimesh.Trimesh:
        """The NOCS mesh with its texture: one vertex per distinct (vertex, UV) corner, a
        ``TextureVisuals`` with the UVs and a PBR material (the texture image as base colour,
        metallic / roughness of the largest part). Without a texture, a copy of ``mesh``."""
        tex = self.texture
        if tex is None:
            return self.mesh.copy()
        corners = np.concatenate([self.mesh.faces.reshape(-1, 1).astype(np.float64),
                                  tex.uv.reshape(-1, 2).astype(np.float64)], axis=1)
        unique, inverse = np.unique(corners, axis=0, return_inverse=True)
        from PIL import Image

        largest = int(np.bincount(self.face_parts, minlength=len(self.part_names)).argmax())
        metallic, roughness = tex.materials[largest]
        material = trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(tex.image), metallicFactor=metallic, roughnessFactor=roughness)
        return trimesh.Trimesh(
            self.mesh.vertices[unique[:, 0].astype(np.int64)], inverse.reshape(-1, 3), process=False,
            visual=trimesh.visual.TextureVisuals(uv=unique[:, 1:], material=material))

    @property
    def size_m(self) -> np.ndarray:
        """Metric box extents (s_x, s_y, s_z) = scale_m * NOCS extents."""
        return self.scale_m * self.mesh.extents

    @property
    def nocs_size(self) -> np.ndarray:
        """NOCS-unit size, SPD's ``size``: 2 * max |vertex| per axis (= extents, box-centred)."""
        return 2.0 * np.abs(self.mesh.vertices).max(axis=0)

    @functools.cached_property
    def collision_parts(self) -> list[trimesh.Trimesh]:
        """Convex pieces covering the mesh, NOCS frame (multiply by ``scale_m`` for metres).

        Generators whose parts are convex by construction give them directly; otherwise the mesh is
        decomposed with V-HACD (``vhacdx``, through trimesh), which is computed on first access.
        """
        if self.convex_pieces is not None:
            return self.convex_pieces
        return convex_decomposition(self.mesh)

    def part_mask(self, name: str) -> np.ndarray:
        """(F,) bool mask of the faces of part ``name`` (all False if the part does not exist)."""
        if name not in self.part_names:
            return np.zeros(len(self.mesh.faces), dtype=bool)
        return self.face_parts == self.part_names.index(name)

    def metric_mesh(self) -> trimesh.Trimesh:
        """The mesh in metres, centred on its box (a copy)."""
        out = self.mesh.copy()
        out.apply_scale(self.scale_m)
        return out


def convex_decomposition(mesh: trimesh.Trimesh, max_hulls: int = 12) -> list[trimesh.Trimesh]:
    """Convex pieces of ``mesh`` from V-HACD (vhacdx); the hull itself if decomposition fails."""
    try:
        pieces = trimesh.decomposition.convex_decomposition(
            mesh, maxConvexHulls=max_hulls, resolution=40000, maxNumVerticesPerCH=48
        )
    except Exception:  # vhacd fails on some inputs; the convex hull keeps physics usable
        pieces = []
    if isinstance(pieces, dict):
        pieces = [pieces]
    hulls = []
    for piece in pieces:
        if isinstance(piece, dict):
            piece = trimesh.Trimesh(**piece)
        if len(piece.faces) >= 4:
            hulls.append(piece.convex_hull)
    return hulls or [mesh.convex_hull]


def _generator(name: str):
    import importlib

    return importlib.import_module(f"simdata.shapes.{name}")


def _rng(class_id: int, split: str, seed: int) -> np.random.Generator:
    # One independent stream per (category, split, seed): splits never share an instance.
    return np.random.default_rng([class_id, _SPLIT_INDEX[split], seed, 0x5EED])


def check_params(params: dict[str, Any], ranges: dict[str, tuple[float, float]], category: str):
    """Raise ``ValueError`` for an unknown parameter or a value outside its range."""
    for key, value in params.items():
        if key not in ranges:
            raise ValueError(f"{category}: unknown parameter {key!r}; known: {sorted(ranges)}")
        lo, hi = ranges[key]
        if isinstance(value, str):
            continue
        if not np.isfinite(value) or not (lo <= value <= hi):
            raise ValueError(f"{category}: parameter {key}={value!r} outside [{lo}, {hi}]")


def _validate(category: str, seed: int, split: str) -> None:
    if split not in _SPLIT_INDEX:
        raise ValueError(f"unknown split {split!r}: expected one of {list(SPLITS)}")
    check_integer(seed, "seed", lo=0)


def generate(
    category: str, seed: int, split: str = "train", params: dict[str, Any] | None = None
) -> ShapeInstance:
    """Generate one instance of ``category``.

    Args:
        category: one of ``simdata.categories.NAMES``.
        seed: non-negative integer; the same (category, seed, split) gives an identical mesh.
        split: ``train``, ``val`` or ``test``; the splits are disjoint instance sets.
        params: optional overrides of sampled shape parameters (checked against the module's
            ``PARAM_RANGES``).

    Raises:
        ValueError: unknown category or split, bad seed, unknown or out-of-range parameter.
    """
    cat = categories.get(category) if isinstance(category, str) else None
    if cat is None:
        raise ValueError(f"category must be a name, one of {list(categories.NAMES)}; got {category!r}")
    _validate(category, seed, split)
    module = _generator(cat.name)
    rng = _rng(cat.class_id, split, int(seed))
    sampled = module.sample_params(rng)
    if params:
        check_params(params, module.PARAM_RANGES, cat.name)
        sampled.update(params)
    check_params(sampled, module.PARAM_RANGES, cat.name)
    built = module.build(sampled, rng)
    return _finish(built, cat.name, cat.class_id, split, int(seed), sampled, "", textured=True)


def generate_distractor(seed: int, split: str = "train") -> ShapeInstance:
    """A class-0 distractor (a random non-NOCS object: box, torus, cone, blob ...)."""
    _validate("distractor", seed, split)
    from simdata.shapes import distractor

    rng = _rng(0, split, int(seed))
    sampled = distractor.sample_params(rng)
    built = distractor.build(sampled, rng)
    return _finish(built, "distractor", 0, split, int(seed), sampled, "", textured=True)


@dataclass
class Built:
    """What a category module's ``build`` returns: a metric mesh with its parts."""

    mesh: trimesh.Trimesh  # metres, any placement; y up, canonical orientation
    face_parts: np.ndarray
    part_names: tuple[str, ...]
    material: dict[str, float] = field(default_factory=dict)
    body_axis_x: float | None = None  # mugs: x of the body's axis, metric frame of ``mesh``
    body_axis_z: float | None = None
    convex_pieces: list[trimesh.Trimesh] | None = None  # metric frame of ``mesh``


def _finish(built: Built, name: str, class_id: int, split: str, seed: int, params, instance_id: str = "",
            textured: bool = False) -> ShapeInstance:
    nocs, diag, centre = to_nocs(built.mesh)
    pieces = None
    if built.convex_pieces is not None:
        pieces = []
        for piece in built.convex_pieces:
            piece = piece.copy()
            piece.apply_translation(-centre)
            piece.apply_scale(1.0 / diag)
            pieces.append(piece)
    body_shift = body_scale = None
    if built.body_axis_x is not None:
        # SPD's mug_meta: shift the NOCS model so the body axis passes through the origin, then
        # rescale so the shifted model's 2*max|p| box has diagonal 1.
        axis = np.array([built.body_axis_x, centre[1], centre[2] if built.body_axis_z is None else built.body_axis_z])
        body_shift = -(axis - centre) / diag
        body_shift[1] = 0.0
        shifted = nocs.vertices + body_shift
        body_scale = float(1.0 / np.linalg.norm(2.0 * np.abs(shifted).max(axis=0)))
    if not instance_id:
        digest = hashlib.sha1(f"{name}/{split}/{seed}".encode()).hexdigest()[:8]
        instance_id = f"{name}-{split}-{seed:07d}-{digest}"
    return ShapeInstance(
        category=name,
        class_id=class_id,
        instance_id=instance_id,
        split=split,
        seed=seed,
        mesh=nocs,
        scale_m=diag,
        params=dict(params),
        face_parts=np.asarray(built.face_parts, dtype=np.int32),
        part_names=tuple(built.part_names),
        material=dict(built.material),
        body_shift=body_shift,
        body_scale=body_scale,
        convex_pieces=pieces,
        textured=textured,
    )


def from_built(built: Built, category: str, split: str, seed: int, params: dict[str, Any],
               instance_id: str) -> ShapeInstance:
    """A :class:`ShapeInstance` from a metric mesh in the canonical orientation (a :class:`Built`:
    y up, the category's front toward +x), normalised to the NOCS frame (box-centred, diagonal 1)
    exactly as the generators' instances are, a mug's ``body_shift`` / ``body_scale`` included.
    ``instance_id`` is the model id (no spaces); ``category`` a category name or "distractor"."""
    class_id = 0 if category == "distractor" else categories.get(category).class_id
    return _finish(built, category, class_id, split, int(seed), params, instance_id)


def parse_instance_id(instance_id: str) -> tuple[str, str, int]:
    """(category, split, seed) of an ``instance_id`` made by :func:`generate` / :func:`generate_distractor`."""
    parts = str(instance_id).split("-")
    if len(parts) != 4 or parts[1] not in _SPLIT_INDEX or not parts[2].isdigit():
        raise ValueError(f"{instance_id!r} is not an instance id of simdata.shapes")
    name, split, seed = parts[0], parts[1], int(parts[2])
    if name != "distractor":
        categories.get(name)
    if hashlib.sha1(f"{name}/{split}/{seed}".encode()).hexdigest()[:8] != parts[3]:
        raise ValueError(f"{instance_id!r}: checksum does not match")
    return name, split, seed


def from_instance_id(instance_id: str) -> ShapeInstance:
    """Regenerate the instance named ``instance_id`` (generation is deterministic)."""
    name, split, seed = parse_instance_id(instance_id)
    if name == "distractor":
        return generate_distractor(seed, split)
    return generate(name, seed, split)
