"""CAMERA25-style scenes: objects dropped onto a support surface and settled by physics.

A :class:`Scene` is everything a renderer needs: object instances with their world poses, the
support surface, lights and the background choice. :func:`sample_scene` draws one from a
:class:`SceneConfig`; :func:`sample_camera_poses` draws viewpoints for it.

Frames and units:

* world frame: z up, metres; the support surface's top face is the plane z = ``top_z_m`` (0);
* an object's ``pose_world`` maps its NOCS-frame mesh scaled by ``scale_m`` to the world:
  ``p_world = R @ (scale_m * c) + t`` for a NOCS coordinate c (NOCS y up; "upright" = NOCS y along
  world z);
* camera poses are OpenCV camera-to-world transforms (:mod:`simdata.camera`).

Physics (:class:`simdata.physics.PhysicsWorld`): pybullet in ``p.DIRECT`` mode, one private client
per call (disconnected at the end), so scenes can be sampled in parallel processes. Each object is one rigid body: a compound of the
shape's convex ``collision_parts`` (scaled by ``scale_m``) with mass = density x volume and the
inertia tensor of the convex pieces. Objects are dropped from a few centimetres, mostly upright with
a small tilt and sometimes in a random orientation, and settled; afterwards objects that left the
table, that do not touch the table (stacked ones, unless allowed), that still move, or that
interpenetrate another body by more than ``penetration_tol_m`` are removed and the rest re-settled.
Finally each body is moved vertically by the (<= 3 mm) gap between its render mesh's lowest point
and the table, which Bullet's collision margin (~1 mm) and the convex approximation leave.

Timing (2 shared CPU cores): settling 6 objects takes ~0.1 s wall (0.5-1.5 s simulated at 240 Hz);
generating an instance whose generator has no convex pieces of its own runs V-HACD (~1-2 s), which
``shape_cache`` amortises.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, MutableMapping

import numpy as np
from scipy.spatial.transform import Rotation

from simdata import categories
from simdata.utils.config import bounded, check_bounds, from_dict
from simdata.utils.checks import check_bool, check_integer
from simdata import shapes as shapes_mod
from simdata.camera import check_intrinsics
# The physics names are re-exported: scene.py held them before simdata.physics existed.
from simdata.physics import (DENSITY_KG_M3, MASS_RANGE_KG, MAX_COMPOUND_CHILDREN, PhysicsWorld,  # noqa: F401
                             convex_body_args, mass_properties, sample_hemisphere_pose, write_piece_files)
from simdata.shapes import SPLITS, ShapeInstance

#: Most instances a frame may hold (the NOCS loader reads fewer than 20 mask values per frame).
MAX_INSTANCES = 18
LIGHT_TYPES = ("directional", "point", "spot")
SUPPORT_TYPES = ("table", "floor")
TEXTURES = ("plain", "wood", "checker", "noise", "tiles", "stone", "cloth")
ROOM_WALL_TEXTURES = ("plain", "noise", "tiles", "stone")
ROOM_FLOOR_TEXTURES = ("wood", "tiles", "stone", "cloth", "checker")
BACKGROUND_MODES = ("procedural", "images")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

_Y_UP_TO_Z_UP = Rotation.from_euler("x", 90, degrees=True)  # NOCS y -> world z


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass
class SceneConfig:
    """Everything :func:`sample_scene` and :func:`sample_camera_poses` draw from.

    Ranges are (min, max) pairs, sampled uniformly. Angles in degrees, lengths in metres.

    Attributes:
        categories: category names objects are drawn from (``simdata.categories.NAMES``).
        num_objects: number of category objects per scene, within [1, 6].
        num_distractors: number of class-0 distractors; objects + distractors <= 18.
        instances_per_category: instances are drawn from seeds 0..N-1 of a category in the split
            (a finite model pool, as CAMERA25's; lets ``shape_cache`` reuse them).
        distractor_pool: the same for distractors.
        p_upright: probability that an object is dropped upright (NOCS y up) with a tilt of at
            most ``upright_tilt_deg``; otherwise its orientation is uniformly random.
        drop_height_m: gap between the object's lowest point and the table at release.
        placement_radius_m: objects are released within this distance of the table centre.
        allow_stacking: keep objects that rest on other objects instead of the table.
        timestep_s, settle_time_s, max_settle_time_s: physics step; objects are settled for at
            least ``settle_time_s`` and until at rest, at most ``max_settle_time_s``.
        penetration_tol_m: deepest interpenetration tolerated after settling.
        friction: lateral friction coefficient range of objects.
        camera_distance_m: camera distance from the look-at point.
        elevation_deg: camera elevation above the table plane.
        lookat_jitter_m: the look-at point is the objects' box centre plus a uniform offset in a
            ball of this radius.
        roll_deg: camera roll about its viewing axis, uniform in [-roll, roll].
        num_lights: number of lights; types drawn from ``light_types``.
        light_intensity_scale: multiplies each light's nominal intensity.
        ambient: ambient light level range (0..1, per channel grey).
        light_color_jitter: lights' colour deviates from its colour temperature's by up to this
            much per channel.
        light_temperature_k: colour temperature range of the lights (Kelvin: 2700 warm white
            bulbs to 7500 overcast daylight).
        shadows: render shadows of directional and spot lights. Off by default: the pose network
            reads depth only, and shadow maps triple the render time on a CPU (bench/generate.py).
        support_type: ``"table"`` (a finite board) or ``"floor"`` (a large plane).
        table_size_m: side length range of the table (x and y drawn independently).
        table_textures: textures the support surface is drawn with.
        background: ``"procedural"`` (gradient/noise backdrop) or ``"images"`` (a random image
            from ``background_dir`` composited behind the scene, as CAMERA25 composited onto
            real scenes).
        background_dir: folder of background images (needed for ``"images"``).
        room: put a room behind the table, so depth has values beyond it: floor, walls, ceiling,
            furniture-like boxes and the table's legs (``background: procedural``), or the
            background image on a plane facing the camera behind the scene (``background:
            images``). The room is background: mask 255, no NOCS. False leaves the depth beyond
            the table empty.
        image_width, image_height, intrinsics: the camera (fx, fy, cx, cy) in pixels.
        meshes: a folder of your own meshes (:mod:`simdata.meshes`: ``DIR/<category>/<name>.obj``,
            ``.ply``, ``.glb`` or ``.stl``, optional ``<name>.json`` sidecars); objects (and
            distractors, if it has a ``distractor`` folder) are drawn from it.
        mix: with ``meshes``: ``"procedural:P"`` draws each object procedurally with probability P
            (category from ``categories``), else a mesh of the folder (category from those of
            ``categories`` it has, uniformly, then a file uniformly); None means
            ``"procedural:0"``.
    """

    categories: tuple[str, ...] = categories.NAMES
    num_objects: tuple[int, int] = bounded((1, 6), lo=1, hi=6, integer=True, pair=True)
    num_distractors: tuple[int, int] = bounded((0, 2), lo=0, hi=MAX_INSTANCES, integer=True, pair=True)
    instances_per_category: int = bounded(1000, lo=1, integer=True)
    distractor_pool: int = bounded(500, lo=1, integer=True)
    p_upright: float = bounded(0.8, lo=0.0, hi=1.0)
    upright_tilt_deg: float = bounded(8.0, lo=0.0, hi=45.0)
    drop_height_m: tuple[float, float] = bounded((0.003, 0.04), lo=0.0, hi=0.5, pair=True)
    placement_radius_m: float = bounded(0.3, lo=0.0, hi=5.0, lo_open=True)
    allow_stacking: bool = False
    timestep_s: float = bounded(1.0 / 240.0, lo=0.0, hi=0.02, lo_open=True)
    settle_time_s: float = bounded(0.5, lo=0.0, hi=10.0, lo_open=True)
    max_settle_time_s: float = bounded(1.5, lo=0.0, hi=30.0, lo_open=True)
    penetration_tol_m: float = bounded(0.002, lo=0.0, hi=0.05)
    friction: tuple[float, float] = bounded((0.4, 0.8), lo=0.0, hi=2.0, pair=True)
    camera_distance_m: tuple[float, float] = bounded((0.4, 1.5), lo=0.1, hi=10.0, pair=True)
    elevation_deg: tuple[float, float] = bounded((15.0, 75.0), lo=1.0, hi=89.0, pair=True)
    lookat_jitter_m: float = bounded(0.05, lo=0.0, hi=1.0)
    roll_deg: float = bounded(10.0, lo=0.0, hi=180.0)
    num_lights: tuple[int, int] = bounded((1, 3), lo=1, hi=8, integer=True, pair=True)
    light_types: tuple[str, ...] = LIGHT_TYPES
    light_intensity_scale: tuple[float, float] = bounded((0.6, 1.5), lo=0.0, hi=100.0, pair=True)
    ambient: tuple[float, float] = bounded((0.1, 0.35), lo=0.0, hi=1.0, pair=True)
    light_color_jitter: float = bounded(0.05, lo=0.0, hi=1.0)
    light_temperature_k: tuple[float, float] = bounded((2700.0, 7500.0), lo=1000.0, hi=40000.0, pair=True)
    shadows: bool = False
    support_type: str = "table"
    table_size_m: tuple[float, float] = bounded((0.9, 1.6), lo=0.2, hi=10.0, pair=True)
    table_textures: tuple[str, ...] = TEXTURES
    background: str = "procedural"
    background_dir: str | None = None
    room: bool = True
    image_width: int = bounded(640, lo=8, hi=8192, integer=True)
    image_height: int = bounded(480, lo=8, hi=8192, integer=True)
    intrinsics: tuple[float, float, float, float] = (577.5, 577.5, 319.5, 239.5)
    meshes: str | None = None
    mix: str | None = None

    def __post_init__(self):
        cats = tuple(self.categories) if not isinstance(self.categories, str) else (self.categories,)
        if not cats:
            raise ValueError("categories must name at least one category")
        for name in cats:
            if name not in categories.NAMES:
                raise ValueError(f"categories: unknown category {name!r}; known: {list(categories.NAMES)}")
        self.categories = cats
        check_bounds(self)
        if self.num_objects[1] + self.num_distractors[1] > MAX_INSTANCES:
            raise ValueError(
                f"num_distractors: at most {MAX_INSTANCES} instances per scene, "
                f"got up to {self.num_objects[1]} objects + {self.num_distractors[1]} distractors"
            )
        self.allow_stacking = check_bool(self.allow_stacking, "allow_stacking")
        if self.max_settle_time_s < self.settle_time_s:
            raise ValueError(
                f"max_settle_time_s ({self.max_settle_time_s}) < settle_time_s ({self.settle_time_s})"
            )
        types = tuple(self.light_types) if not isinstance(self.light_types, str) else (self.light_types,)
        if not types or any(t not in LIGHT_TYPES for t in types):
            raise ValueError(f"light_types must be a non-empty subset of {LIGHT_TYPES}, got {types!r}")
        self.light_types = types
        self.shadows = check_bool(self.shadows, "shadows")
        self.room = check_bool(self.room, "room")
        if self.support_type not in SUPPORT_TYPES:
            raise ValueError(f"support_type must be one of {SUPPORT_TYPES}, got {self.support_type!r}")
        tex = self.table_textures
        tex = (tex,) if isinstance(tex, str) else tuple(tex)
        if not tex or any(t not in TEXTURES for t in tex):
            raise ValueError(f"table_textures must be a non-empty subset of {TEXTURES}, got {tex!r}")
        self.table_textures = tex
        if self.background not in BACKGROUND_MODES:
            raise ValueError(f"background must be one of {BACKGROUND_MODES}, got {self.background!r}")
        if self.background == "images":
            if self.background_dir is None:
                raise ValueError('background_dir must be given when background == "images"')
            self.background_dir = str(self.background_dir)
            if not background_images(self.background_dir):
                raise ValueError(
                    f"background_dir {self.background_dir!r} holds no images ({', '.join(IMAGE_SUFFIXES)})"
                )
        try:
            fx, fy, cx, cy = (float(v) for v in self.intrinsics)
        except (TypeError, ValueError):
            raise ValueError(f"intrinsics must be (fx, fy, cx, cy), got {self.intrinsics!r}") from None
        if not all(np.isfinite([fx, fy, cx, cy])) or not (
                fx > 0 and fy > 0 and 0 <= cx < self.image_width and 0 <= cy < self.image_height):
            raise ValueError(
                f"intrinsics {self.intrinsics!r} need finite fx, fy > 0 and the principal point inside the "
                f"{self.image_width}x{self.image_height} image"
            )
        self.intrinsics = (fx, fy, cx, cy)
        if self.meshes is not None:
            if not isinstance(self.meshes, (str, os.PathLike)) or not Path(self.meshes).is_dir():
                raise ValueError(f"meshes: {self.meshes!r} is not a folder")
            self.meshes = str(self.meshes)
        if self.mix is not None:
            if self.meshes is None:
                raise ValueError("mix needs meshes (a folder of your own meshes) to mix with")
            parse_mix(self.mix)

    @property
    def procedural_fraction(self) -> float:
        """Probability that an object is procedural (1 without ``meshes``)."""
        if self.meshes is None:
            return 1.0
        return 0.0 if self.mix is None else parse_mix(self.mix)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics matrix."""
        fx, fy, cx, cy = self.intrinsics
        return check_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples), e.g. to save beside generated data as YAML."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneConfig":
        """Build from a mapping (e.g. parsed YAML); unknown keys raise ``ValueError``."""
        return from_dict(cls, d, "scene config")

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "SceneConfig":
        import yaml

        with open(path) as f:
            data = yaml.safe_load(f) or {}
        try:
            return cls.from_dict(data)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


def parse_mix(text: str) -> float:
    """The procedural fraction P of a ``"procedural:P"`` mix (P within [0, 1])."""
    kind, _, value = str(text).partition(":")
    try:
        fraction = float(value)
    except ValueError:
        fraction = float("nan")
    if kind != "procedural" or not 0.0 <= fraction <= 1.0:
        raise ValueError(f"mix must be 'procedural:P' with P within [0, 1], got {text!r}")
    return fraction


def mesh_pool(config: SceneConfig, split: str) -> dict[str, list[ShapeInstance]] | None:
    """The shapes of ``config.meshes`` (:func:`simdata.meshes.load_mesh_folder`, cached per
    process), None without meshes. ``ValueError`` if objects could never be drawn from it."""
    if config.meshes is None:
        return None
    from simdata.meshes import load_mesh_folder

    pool = load_mesh_folder(config.meshes, split)
    if config.procedural_fraction == 0.0 and not any(pool.get(c) for c in config.categories):
        raise ValueError(f"meshes folder {config.meshes}: no meshes of the categories {list(config.categories)} "
                         f"(it has {sorted(pool)}); add some, or mix in procedural shapes (mix procedural:P)")
    return pool


def background_images(folder: str | os.PathLike) -> list[str]:
    """Sorted image file paths directly inside ``folder`` (empty if it is not a folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(str(p) for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class SceneObject:
    """One object instance of a scene.

    Attributes:
        shape: the instance (NOCS-frame mesh, ``scale_m``, parts, material).
        instance_id: 1..K, the frame's mask value and meta line (distractors included).
        pose_world: (4, 4) rigid transform of the NOCS mesh scaled by ``shape.scale_m`` to the
            world: ``p_world = R @ (scale_m * c) + t``.
    """

    shape: ShapeInstance
    instance_id: int
    pose_world: np.ndarray

    @property
    def class_id(self) -> int:
        return int(self.shape.class_id)

    def world_vertices(self) -> np.ndarray:
        """(V, 3) metric mesh vertices in the world frame."""
        v = self.shape.mesh.vertices * self.shape.scale_m
        return v @ self.pose_world[:3, :3].T + self.pose_world[:3, 3]


@dataclass
class SupportSurface:
    """The board the objects rest on: a box whose top face is z = ``top_z_m``.

    ``size_m`` is its (x, y) extent, ``texture`` one of ``TEXTURES`` drawn from ``texture_seed``
    with period ``tile_m``, tinted by ``color`` (RGB in [0, 1]).
    """

    kind: str
    size_m: tuple[float, float]
    thickness_m: float
    color: tuple[float, float, float]
    texture: str
    texture_seed: int
    tile_m: float
    friction: float = 0.6
    top_z_m: float = 0.0


@dataclass
class RoomBox:
    """A box of the room behind the table (world frame, metres): ``centre``, ``size`` (x, y, z),
    textured like the support (``texture`` of ``TEXTURES`` from ``texture_seed``, period
    ``tile_m``, tinted by ``color``)."""

    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    color: tuple[float, float, float]
    texture: str
    texture_seed: int
    tile_m: float


@dataclass
class Room:
    """What stands behind the table: ``boxes`` (floor, walls, ceiling, furniture, table legs) and,
    for a background image, ``backdrop_m``: the image hangs on a plane facing the camera this far
    behind the look-at point (0: no backdrop plane)."""

    boxes: list[RoomBox] = field(default_factory=list)
    backdrop_m: float = 0.0


@dataclass
class Light:
    """A light in the world frame (pyrender's units: lux for directional, candela otherwise).

    ``direction`` is the (unit) direction the light travels (directional and spot), ``position``
    the light's location (point and spot), ``color`` RGB in [0, 1].
    """

    kind: str
    color: tuple[float, float, float]
    intensity: float
    direction: tuple[float, float, float]
    position: tuple[float, float, float]
    inner_cone_rad: float = 0.0
    outer_cone_rad: float = np.pi / 4


@dataclass
class Background:
    """``kind`` "procedural" (drawn from ``seed``) or "image" (the file ``path``)."""

    kind: str
    seed: int
    path: str | None = None


@dataclass(eq=False)
class Scene:
    """One scene: objects in meta order (instance ids 1..K), support, lights, background."""

    objects: list[SceneObject]
    support: SupportSurface
    lights: list[Light]
    ambient: tuple[float, float, float]
    background: Background
    split: str = "train"
    shadows: bool = True
    stats: dict[str, float] = field(default_factory=dict)
    room: Room | None = None

    def __post_init__(self):
        if len(self.objects) > MAX_INSTANCES:
            raise ValueError(f"objects: at most {MAX_INSTANCES} instances, got {len(self.objects)}")
        ids = [o.instance_id for o in self.objects]
        if ids != list(range(1, len(ids) + 1)):
            raise ValueError(f"objects: instance ids must be 1..K in order, got {ids}")
        for o in self.objects:
            T = np.asarray(o.pose_world, dtype=np.float64)
            if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
                    or np.linalg.det(T[:3, :3]) < 0 or not np.allclose(T[3], (0, 0, 0, 1)):
                raise ValueError(f"objects: pose_world of instance {o.instance_id} is not a rigid transform")
            o.pose_world = T

    def objects_bounds(self) -> np.ndarray:
        """(2, 3) world axis-aligned box of all objects' metric meshes."""
        if not self.objects:
            top = self.support.top_z_m
            return np.array([[-0.05, -0.05, top], [0.05, 0.05, top + 0.1]])
        v = np.concatenate([o.world_vertices() for o in self.objects])
        return np.stack([v.min(axis=0), v.max(axis=0)])


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def get_shape(
    category: str, seed: int, split: str, shape_cache: MutableMapping | None = None
) -> ShapeInstance:
    """``shapes.generate`` (or ``generate_distractor`` for ``"distractor"``), through a cache.

    The cache maps ``(category, split, seed)`` to the instance; its convex decomposition is
    computed before it is stored, so later scenes reuse it.
    """
    key = (category, split, int(seed))
    if shape_cache is not None and key in shape_cache:
        return shape_cache[key]
    if category == "distractor":
        inst = shapes_mod.generate_distractor(int(seed), split)
    else:
        inst = shapes_mod.generate(category, int(seed), split)
    inst.collision_parts  # noqa: B018  (compute the decomposition once, cached on the instance)
    if shape_cache is not None:
        shape_cache[key] = inst
    return inst


def _sample_lights(rng: np.random.Generator, config: SceneConfig, centre: np.ndarray) -> list[Light]:
    n = int(rng.integers(config.num_lights[0], config.num_lights[1] + 1))
    lights = []
    for _ in range(n):
        kind = str(rng.choice(config.light_types))
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = np.deg2rad(rng.uniform(25, 85))
        to_light = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        distance = rng.uniform(0.6, 2.0)
        position = centre + distance * to_light
        scale = rng.uniform(*config.light_intensity_scale)
        # Nominal intensities expose a mid-grey table well for a light alone; pyrender's point
        # and spot lights fall off with the squared distance, so their intensity grows with it.
        if kind == "directional":
            intensity = 3.0 * scale
        else:
            intensity = 3.0 * scale * distance**2 * (1.5 if kind == "spot" else 1.0)
        tint = kelvin_rgb(rng.uniform(*config.light_temperature_k))
        tint = tint * (1.0 + rng.uniform(-config.light_color_jitter, config.light_color_jitter, 3))
        color = np.clip(tint / tint.max(), 0.0, 1.0)
        outer = rng.uniform(np.deg2rad(25), np.deg2rad(50))
        lights.append(
            Light(
                kind=kind,
                color=tuple(float(c) for c in color),
                intensity=float(intensity / max(n, 1) ** 0.5),
                direction=tuple(float(d) for d in -to_light),
                position=tuple(float(p) for p in position),
                inner_cone_rad=float(outer * rng.uniform(0.3, 0.8)),
                outer_cone_rad=float(outer),
            )
        )
    return lights


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """(3,) RGB in [0, 1] of a black body at ``kelvin`` (Tanner Helland's fit of the CIE 1964
    10-degree colour-matching data, 1000-40000 K), brightest channel 1."""
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    return rgb / rgb.max()


def _room_box(rng, centre, size, textures, value=(0.45, 0.95), saturation=(0.0, 0.35)) -> RoomBox:
    import colorsys

    color = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*saturation), rng.uniform(*value))
    return RoomBox(tuple(float(c) for c in centre), tuple(float(s) for s in size),
                   tuple(float(c) for c in color), str(rng.choice(textures)),
                   int(rng.integers(0, 2**31 - 1)), float(rng.uniform(0.3, 1.2)))


def _sample_room(rng: np.random.Generator, config: SceneConfig, support: SupportSurface) -> Room:
    """A room around the support: with a background image, only the backdrop plane's distance;
    else a floor (the table's legs down to it), four walls, a ceiling and 2-5 furniture boxes
    along the walls."""
    if config.background == "images":
        return Room([], float(rng.uniform(0.8, 2.5)))
    table = config.support_type == "table"
    bottom = support.top_z_m - support.thickness_m
    floor_z = bottom - float(rng.uniform(0.6, 0.8)) if table else bottom
    half = np.maximum(rng.uniform(1.6, 3.0, 2), np.array(support.size_m) / 2 + 0.3)
    shift = rng.uniform(-1.0, 1.0, 2) * (half - np.array(support.size_m) / 2 - 0.3)
    cx, cy = shift
    height = float(rng.uniform(2.6, 3.2))
    t = 0.1
    boxes = [_room_box(rng, (cx, cy, floor_z - t / 2), (2 * half[0] + 2 * t, 2 * half[1] + 2 * t, t),
                       ROOM_FLOOR_TEXTURES, value=(0.3, 0.85), saturation=(0.1, 0.6)),
             _room_box(rng, (cx, cy, floor_z + height + t / 2), (2 * half[0] + 2 * t, 2 * half[1] + 2 * t, t),
                       ("plain",), value=(0.8, 1.0), saturation=(0.0, 0.1))]
    wall_rng_box = _room_box(rng, (0, 0, 0), (1, 1, 1), ROOM_WALL_TEXTURES)  # one paint for the walls
    z = floor_z + height / 2
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            centre = [cx, cy, z]
            centre[axis] += sign * (half[axis] + t / 2)
            size = [2 * half[0] + 2 * t, 2 * half[1] + 2 * t, height]
            size[axis] = t
            boxes.append(RoomBox(tuple(float(c) for c in centre), tuple(float(v) for v in size),
                                 wall_rng_box.color, wall_rng_box.texture,
                                 int(rng.integers(0, 2**31 - 1)), wall_rng_box.tile_m))
    for _ in range(int(rng.integers(2, 6))):  # cupboards, shelves, sofas against the walls
        axis, sign = int(rng.integers(2)), float(rng.choice([-1.0, 1.0]))
        size = np.array([rng.uniform(0.4, 1.4), rng.uniform(0.4, 1.4), rng.uniform(0.4, 2.0)])
        gap = half[axis] + sign * (cx, cy)[axis] - support.size_m[axis] / 2  # wall to table edge
        size[axis] = min(rng.uniform(0.3, 0.7), gap - 0.1)
        if size[axis] < 0.15:
            continue
        centre = np.array([cx, cy, floor_z + size[2] / 2])
        centre[axis] += sign * (half[axis] - size[axis] / 2)
        other = 1 - axis
        centre[other] += rng.uniform(-1, 1) * max(half[other] - size[other] / 2, 0.0)
        boxes.append(_room_box(rng, centre, size, ("wood", "plain", "cloth", "noise"),
                               value=(0.2, 0.9), saturation=(0.0, 0.7)))
    if table:
        leg = float(rng.uniform(0.04, 0.08))
        length = bottom - floor_z
        leg_box = _room_box(rng, (0, 0, 0), (1, 1, 1), ("wood", "plain"), value=(0.2, 0.8))
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                centre = (sx * (support.size_m[0] / 2 - leg), sy * (support.size_m[1] / 2 - leg), floor_z + length / 2)
                boxes.append(dataclasses.replace(leg_box, centre=centre, size=(leg, leg, length)))
    return Room(boxes, 0.0)


def _sample_support(rng: np.random.Generator, config: SceneConfig) -> SupportSurface:
    if config.support_type == "table":
        size = tuple(float(v) for v in rng.uniform(*config.table_size_m, size=2))
        thickness = float(rng.uniform(0.025, 0.05))
    else:
        size, thickness = (6.0, 6.0), 0.05
    texture = str(rng.choice(config.table_textures))
    hsv_v = rng.uniform(0.35, 0.95)
    base = rng.uniform(0.2, 1.0, 3)
    color = base / base.max() * hsv_v
    return SupportSurface(
        kind=config.support_type,
        size_m=size,
        thickness_m=thickness,
        color=tuple(float(c) for c in color),
        texture=texture,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
        tile_m=float(rng.uniform(0.1, 0.5)),
        friction=float(rng.uniform(0.5, 0.8)),
    )


def _sample_background(rng: np.random.Generator, config: SceneConfig) -> Background:
    seed = int(rng.integers(0, 2**31 - 1))
    if config.background == "images":
        files = background_images(config.background_dir)
        return Background("image", seed, files[int(rng.integers(len(files)))])
    return Background("procedural", seed)


def sample_scene(
    rng: np.random.Generator,
    split: str = "train",
    config: SceneConfig | None = None,
    shape_cache: MutableMapping | None = None,
) -> Scene:
    """Sample one settled scene.

    Args:
        rng: the random stream; the same stream state gives an identical scene.
        split: instance split (``train``/``val``/``test``); every object comes from it.
        config: scene configuration (defaults if None).
        shape_cache: optional dict-like reused across calls, ``(category, split, seed)`` ->
            ShapeInstance (generation and convex decomposition are not free).

    Returns:
        A :class:`Scene` with 1..6 category objects (fewer only if physics removed some and
        re-sampling failed: never zero) plus distractors, instance ids 1..K.
        ``scene.stats`` holds ``settle_sim_s`` (simulated seconds), ``settle_wall_s`` (physics
        wall time), ``shapes_wall_s`` (shape generation / cache look-ups), ``removed`` (objects
        dropped by the checks) and ``attempts``.

    Raises:
        ValueError: unknown split or bad config.
        RuntimeError: no category object came to rest in 5 attempts (e.g. the table is too
            small for the objects).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    config = SceneConfig() if config is None else config
    pool = mesh_pool(config, split)
    support = _sample_support(rng, config)
    removed_total = 0
    sim_total = wall = shapes_wall = 0.0
    placed: list[tuple[ShapeInstance, np.ndarray]] = []
    for attempt in range(1, 6):
        n_obj = int(rng.integers(config.num_objects[0], config.num_objects[1] + 1))
        n_dis = int(rng.integers(config.num_distractors[0], config.num_distractors[1] + 1))
        t0 = time.perf_counter()
        wanted = [_draw_shape(rng, config, split, shape_cache, pool, False) for _ in range(n_obj)]
        wanted += [_draw_shape(rng, config, split, shape_cache, pool, True) for _ in range(n_dis)]
        t1 = time.perf_counter()
        placed, sim_s, removed = _drop_and_settle(rng, wanted, support, config)
        shapes_wall += t1 - t0
        wall += time.perf_counter() - t1
        sim_total += sim_s
        removed_total += removed
        if any(shape.class_id != 0 for shape, _ in placed):
            break
    else:
        raise RuntimeError("sample_scene: no object came to rest on the table in 5 attempts")
    objects = [SceneObject(shape, i + 1, pose) for i, (shape, pose) in enumerate(placed)]
    centre = np.array([0.0, 0.0, support.top_z_m])
    if objects:
        lo, hi = np.min([o.world_vertices().min(0) for o in objects], 0), np.max(
            [o.world_vertices().max(0) for o in objects], 0
        )
        centre = (lo + hi) / 2
    lights = _sample_lights(rng, config, centre)
    ambient = float(rng.uniform(*config.ambient))
    return Scene(
        objects=objects,
        support=support,
        lights=lights,
        ambient=(ambient, ambient, ambient),
        background=_sample_background(rng, config),
        split=split,
        shadows=config.shadows,
        room=_sample_room(rng, config, support) if config.room else None,
        stats={"settle_sim_s": sim_total, "settle_wall_s": wall, "shapes_wall_s": shapes_wall,
               "removed": removed_total, "attempts": attempt},
    )


def _draw_shape(rng, config: SceneConfig, split: str, shape_cache, pool, distractor: bool) -> ShapeInstance:
    """One object (or distractor): a mesh of the pool with probability 1 - procedural_fraction
    (when the pool has one of the wanted categories), else a procedural instance."""
    wanted = ("distractor",) if distractor else config.categories
    mesh_cats = [c for c in wanted if pool and pool.get(c)]
    if mesh_cats and rng.uniform() >= config.procedural_fraction:
        items = pool[str(rng.choice(mesh_cats))]
        return items[int(rng.integers(len(items)))]
    if distractor:
        return get_shape("distractor", int(rng.integers(config.distractor_pool)), split, shape_cache)
    cat = str(rng.choice(config.categories))
    return get_shape(cat, int(rng.integers(config.instances_per_category)), split, shape_cache)


def _initial_rotation(rng: np.random.Generator, config: SceneConfig) -> Rotation:
    yaw = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi))
    if rng.uniform() < config.p_upright:
        axis = rng.normal(size=2)
        axis = np.array([axis[0], axis[1], 0.0]) / max(np.linalg.norm(axis), 1e-12)
        tilt = Rotation.from_rotvec(axis * np.deg2rad(rng.uniform(0, config.upright_tilt_deg)))
        return tilt * yaw * _Y_UP_TO_Z_UP
    return Rotation.from_quat(rng.normal(size=4))  # uniform on SO(3)


def _footprint_radius(shape: ShapeInstance, rot: Rotation) -> float:
    """Radius of the object's horizontal extent about its box centre (metres)."""
    v = rot.apply(shape.mesh.vertices * shape.scale_m)
    return float(np.linalg.norm(v[:, :2], axis=1).max())


def _place(rng, shapes: list[ShapeInstance], support: SupportSurface, config: SceneConfig):
    """Non-overlapping release poses: list of (shape, rotation, position) of those that fit."""
    out = []
    half = np.array(support.size_m) / 2
    for shape in shapes:
        rot = _initial_rotation(rng, config)
        r = _footprint_radius(shape, rot)
        table_limit = half - r - 0.01
        if np.any(table_limit <= 0):
            continue
        for attempt in range(120):
            # first within the placement disc; if crowded, anywhere on the table
            radius = config.placement_radius_m if attempt < 60 else np.inf
            limit = np.minimum(table_limit, radius)
            xy = rng.uniform(-limit, limit)
            if np.linalg.norm(xy) > radius:
                continue
            if all(np.linalg.norm(xy - q[:2]) > r + rq + 0.01 for _, _, q, rq in out):
                lowest = rot.apply(shape.mesh.vertices * shape.scale_m)[:, 2].min()
                z = support.top_z_m - lowest + rng.uniform(*config.drop_height_m)
                out.append((shape, rot, np.array([xy[0], xy[1], z]), r))
                break
    return [(s, rot, pos) for s, rot, pos, _ in out]


def _violations(world: PhysicsWorld, table: int, support: SupportSurface, config: SceneConfig,
                check_motion: bool = True) -> list[int]:
    """Bodies that break the scene's rules, the later of an interpenetrating pair."""
    bad = []
    half = np.array(support.size_m) / 2
    bodies = list(world.shapes)
    for b in bodies:
        v = world.world_vertices(b)
        centre = v.mean(axis=0)
        if np.any(np.abs(centre[:2]) > half) or v[:, 2].min() < support.top_z_m - 0.02:
            bad.append(b)  # fell off the table
        elif check_motion and not world.at_rest(b):
            bad.append(b)
        elif world.min_distance(b, table, 0.0) < -config.penetration_tol_m:
            bad.append(b)
        elif not config.allow_stacking and world.min_distance(b, table, 0.004) >= 0.004:
            bad.append(b)  # rests on something other than the table
    for i, a in enumerate(bodies):
        for b in bodies[i + 1:]:
            if a in bad or b in bad:
                continue
            if world.min_distance(a, b, 0.0) < -config.penetration_tol_m:
                bad.append(b)
    return bad


def _snap_to_support(world: PhysicsWorld, table: int, support: SupportSurface, config: SceneConfig,
                     max_gap_m: float = 0.003) -> None:
    """Move each body resting on the support vertically so its mesh's lowest point lies on it.

    Bullet keeps convex shapes about a collision margin (~1 mm) apart, and the convex pieces
    only approximate the render mesh; this removes the visible gap. Undone if it would make
    any body break the rules (e.g. sink into a neighbour).
    """
    before = {}
    for b in world.shapes:
        gap = world.world_vertices(b)[:, 2].min() - support.top_z_m
        if abs(gap) <= max_gap_m:
            before[b] = world.base_state(b)
            world.translate(b, (0.0, 0.0, -gap))
    if _violations(world, table, support, config, check_motion=False):
        for b, state in before.items():
            world.restore_base_state(b, state)


def _drop_and_settle(rng, wanted: list[ShapeInstance], support: SupportSurface, config: SceneConfig):
    """Drop ``wanted`` and settle; returns ([(shape, pose_world)], simulated s, number removed)."""
    releases = _place(rng, wanted, support, config)
    removed = len(wanted) - len(releases)
    with PhysicsWorld(time_step=config.timestep_s, solver_iterations=50) as world:
        table = world.add_table(support.size_m, support.thickness_m, support.top_z_m,
                                friction=support.friction, restitution=0.1)
        for shape, rot, pos in releases:
            world.add_shape(shape, rot, pos, friction=float(rng.uniform(*config.friction)))
        sim_s = world.settle(config.settle_time_s, config.max_settle_time_s)
        for _ in range(4):
            bad = _violations(world, table, support, config)
            if not bad:
                break
            for b in bad:
                world.remove(b)
            removed += len(bad)
            # what rested on or leaned against a removed object has to settle again
            sim_s += world.settle(0.1, config.max_settle_time_s)
        else:
            if _violations(world, table, support, config):  # never return a scene that breaks the rules
                return [], sim_s, removed + len(world.shapes)
        _snap_to_support(world, table, support, config)
        placed = [(shape, world.object_pose(b)) for b, shape in world.shapes.items()]
    return placed, sim_s, removed


def sample_camera_poses(
    rng: np.random.Generator, scene: Scene, n: int, config: SceneConfig | None = None
) -> list[np.ndarray]:
    """``n`` OpenCV camera-to-world poses on a hemisphere around the scene's objects.

    The look-at point is the centre of the objects' world box plus a uniform offset in a ball of
    radius ``lookat_jitter_m``; azimuth is uniform, elevation within ``elevation_deg`` above the
    table plane, distance within ``camera_distance_m``, roll within +-``roll_deg``.
    """
    check_integer(n, "n", lo=1)
    config = SceneConfig() if config is None else config
    lo, hi = scene.objects_bounds()
    centre = (lo + hi) / 2
    poses = []
    for _ in range(int(n)):
        poses.append(sample_hemisphere_pose(
            rng, centre, config.camera_distance_m, config.elevation_deg,
            lookat_jitter_m=config.lookat_jitter_m, roll_deg=config.roll_deg,
            min_target_z_m=scene.support.top_z_m,
        ))
    return poses
