"""Headless rendering of a :class:`simdata.scene.Scene`: colour, metric depth, instance mask and a
pixel-exact NOCS map, with per-instance poses (pyrender on OSMesa).

How exactness is obtained (docs/CONVENTIONS.md, "Pitfalls": MSAA blends colours at edges):

* the labels come from one segmentation pass (``RenderFlags.SEG``: flat colours, pyrender turns
  ``GL_MULTISAMPLE`` off, so every sample of a pixel holds the same fragment). Each object part is
  its own node with the colour (instance id, part index + 1, 1); the support is (0, 0, 2). Every
  decoded pixel is checked against the table of colours drawn: a blended value raises
  ``RuntimeError`` instead of yielding a wrong mask;
* depth comes from the same pass, so it belongs to the same fragment as the label;
* NOCS is not rendered at all: each instance pixel is back-projected from its depth and mapped
  into the object frame, ``c = R^T (p - t) / s``, so it is a surface point of that instance by
  construction (to the depth buffer's precision, ~1e-6 m at 1 m);
* pixel centres: pyrender samples window pixel i at i + 0.5 while the NOCS intrinsics put pixel
  centres at integers (cx = 319.5 is the centre of a 640-wide image), so the principal point handed
  to pyrender is (cx + 0.5, cy + 0.5).

Generated instances are drawn with their UV-mapped texture and per-part metallic / roughness
(:mod:`simdata.shapes.textures`), other meshes with their face colours. A scene's room
(:class:`simdata.scene.Room`: floor, walls, ceiling, furniture and table legs, or the background
image on a plane facing the camera) is drawn in both passes with the label code (0, 0, 3): it has
depth but stays background (instance 0, no NOCS). The colour pass (lit, shadows) is composited
over the scene's background (a procedural backdrop or a user image) where the label pass drew
nothing (nowhere, inside a room). Anti-aliasing (``Renderer(antialias=...)``):

* ``"edge"`` (default): the colour pass is single-sampled like the label pass, then every pixel on
  a label edge (a pixel whose instance, part or support/background code differs from a
  4-neighbour's) is replaced by the mean of itself and the 3 x 3 Gaussian average
  ([1, 2, 1]^2 / 16) around it: silhouettes and part borders lose their stair steps, everything
  else is untouched. The render call is about 1.3x faster than with MSAA on this machine (OSMesa
  resolves multisampled buffers in software);
* ``"msaa"``: 4x MSAA colour into pyrender's multisampled framebuffer (the colour at silhouettes
  blends samples as real anti-aliasing does);
* ``"none"``: hard single-sampled silhouettes.

Bit-stable colour: pyrender keeps scene nodes in Python sets and binds the lights in the order it
iterates them. With the default ``id()`` hash that order follows memory addresses, which differ
between processes; two lights of one type summed in the other order change a few colour values by
one grey level. Every node here has a hash fixed by its role (:class:`_Node`), so the order, and
the colour, is a function of the scene alone.

Set ``PYOPENGL_PLATFORM`` before anything imports OpenGL; this module defaults it to ``osmesa``.

Speed (OSMesa llvmpipe, 640 x 480, 6 objects, 2 lights, 2 CPU cores shared with other jobs):
each shadow-casting light adds a 2048^2 shadow-map pass per frame (``SceneConfig.shadows`` turns
them off, the default); 4x MSAA costs about 1.3x the render time of ``"edge"``; the label pass is
the cheaper of the two passes (flat shading). ``bench/generate.py`` measures the whole pipeline.
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import dataclasses  # noqa: E402
import weakref  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402
import pyrender  # noqa: E402
import trimesh  # noqa: E402

from simdata.camera import (  # noqa: E402
    CAMERA25_K,
    backproject_pixels,
    check_intrinsics,
    invert_rigid,
    opencv_to_opengl,
)
from simdata.scene import Background, Light, Room, Scene, SupportSurface  # noqa: E402
from simdata.shapes import ShapeInstance  # noqa: E402
from simdata.utils.checks import check_integer

#: Handle visibility threshold: a mug's handle counts as visible when at least
#: ``HANDLE_MIN_PIXELS`` (at 640 x 480, scaled with the image area) handle pixels are visible and
#: they are at least ``HANDLE_MIN_FRACTION`` of the mug's visible pixels. A handle seen side-on
#: covers roughly 8-20 % of a mug's pixels; a sliver peeking past the body does not fix the
#: rotation about the axis.
HANDLE_MIN_PIXELS = 40
HANDLE_MIN_FRACTION = 0.03
_SUPPORT_CODE = (0, 0, 2)
_ROOM_CODE = (0, 0, 3)
_SMOOTH_COS = np.cos(np.deg2rad(35.0))  # corners sharper than this keep the face normal
ANTIALIAS_MODES = ("edge", "msaa", "none")
# _Node hash keys: camera, support, backdrop, lights (+ index), room meshes (+ index), object parts
# (+ 256 * instance id + part)
_KEY_CAMERA, _KEY_SUPPORT, _KEY_BACKDROP, _KEY_LIGHT, _KEY_ROOM, _KEY_PART = 1, 2, 3, 16, 64, 4096


class _Node(pyrender.Node):
    """A pyrender node whose hash is a fixed key instead of its memory address (see the module
    docstring: pyrender iterates node sets to bind lights and to order draws). Equality stays
    identity."""

    def __init__(self, key: int, **kwargs):
        super().__init__(**kwargs)
        self._key = int(key)

    def __hash__(self) -> int:
        return self._key

    def __eq__(self, other) -> bool:
        return self is other


@dataclass
class InstanceInfo:
    """Ground truth of one instance in one frame (camera frame: p_cam = scale * R @ c + t).

    ``bbox`` is ``(y1, x1, y2, x2)`` with y2/x2 exclusive (SPD's label convention), None if the
    instance has no visible pixel. ``handle_visible`` is True for instances without a handle part
    (NOCS labels non-mugs with handle_visibility 1).
    """

    instance_id: int
    class_id: int
    category: str
    model_id: str
    R: np.ndarray
    t: np.ndarray
    scale: float
    pixel_count: int
    handle_pixels: int
    handle_visible: bool
    bbox: tuple[int, int, int, int] | None


@dataclass
class RenderedFrame:
    """One rendered frame.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 z-depth in metres (objects, support and room; 0 = nothing drawn).
        instance: (H, W) int32 instance id, 0 = support or background.
        nocs: (H, W, 3) float32 box-centred NOCS coordinate in [-0.5, 0.5] of the visible
            instance, 0 elsewhere.
        part: (H, W) int16 index into the visible instance's ``shape.part_names``, -1 elsewhere.
        instances: one :class:`InstanceInfo` per scene object, in instance-id order (also the
            invisible ones, with ``pixel_count`` 0).
        cam_to_world: (4, 4) OpenCV camera-to-world pose; K: (3, 3) intrinsics.
        support_mask: (H, W) bool, pixels showing the support surface (not the room).
    """

    color: np.ndarray
    depth_m: np.ndarray
    instance: np.ndarray
    nocs: np.ndarray
    part: np.ndarray
    instances: list[InstanceInfo]
    cam_to_world: np.ndarray
    K: np.ndarray
    support_mask: np.ndarray = field(repr=False, default=None)

    def info(self, instance_id: int) -> InstanceInfo:
        return self.instances[instance_id - 1]


# --------------------------------------------------------------------------------------------
# Procedural images
# --------------------------------------------------------------------------------------------


def _periodic_noise(
    rng: np.random.Generator, n: int, cutoff: float, cutoff_x: float | None = None
) -> np.ndarray:
    """(n, n) smooth noise in [0, 1] that tiles seamlessly (low-passed white noise via FFT).

    ``cutoff`` (and ``cutoff_x`` along columns, for streaks) is the spatial frequency in cycles
    per tile where the spectrum has fallen to 1/e.
    """
    white = rng.normal(size=(n, n))
    k = np.fft.fftfreq(n) * n
    cx = cutoff if cutoff_x is None else cutoff_x
    kk = (k[:, None] / cutoff) ** 2 + (k[None, :] / cx) ** 2
    field_ = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-kk)))
    field_ -= field_.min()
    return field_ / max(field_.max(), 1e-12)


def support_texture(support: SupportSurface, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 seamlessly tiling texture of the support surface."""
    return surface_texture(support.texture, support.color, support.texture_seed, size)


def surface_texture(kind: str, color, seed: int, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 seamlessly tiling texture ``kind`` (``simdata.scene.TEXTURES``)
    tinted by ``color`` (RGB in [0, 1]), drawn from ``seed``: wood grain, stone (veined), cloth
    (a weave), tiles, a checker board, noise or plain."""
    rng = np.random.default_rng(seed)
    color = np.asarray(color, dtype=np.float64)
    y, x = np.mgrid[0:size, 0:size] / size
    fine = _periodic_noise(rng, size, 40.0)
    coarse = _periodic_noise(rng, size, 4.0)
    if kind == "plain":
        shade = 0.92 + 0.08 * fine
    elif kind == "wood":
        # growth rings across rows, warped slowly along the board; fine streaks along it
        rings = int(rng.integers(6, 16))
        warp = _periodic_noise(rng, size, 3.0, 1.0)
        streaks = _periodic_noise(rng, size, 60.0, 2.0)
        grain = np.sin(2 * np.pi * (rings * y + 2.0 * warp)) * 0.5 + 0.5
        shade = 0.6 + 0.22 * grain**2 + 0.18 * streaks
    elif kind == "checker":
        cells = int(rng.choice([2, 4]))
        check = ((np.floor(x * cells) + np.floor(y * cells)) % 2).astype(np.float64)
        shade = 0.55 + 0.4 * check + 0.05 * fine
    elif kind == "noise":
        shade = 0.5 + 0.35 * coarse + 0.15 * fine
    elif kind == "tiles":
        cells = int(rng.choice([2, 4]))
        gx, gy = (x * cells) % 1.0, (y * cells) % 1.0
        grout = (np.minimum(gx, 1 - gx) < 0.03) | (np.minimum(gy, 1 - gy) < 0.03)
        shade = np.where(grout, 0.45, 0.85 + 0.1 * fine)
    elif kind == "stone":
        # marble-like: a warped sine turned into thin dark veins over mottled grey-tinted stone
        warp = _periodic_noise(rng, size, 3.0)
        veins = np.abs(np.sin(2 * np.pi * (int(rng.integers(1, 4)) * (x + y) + 3.0 * warp)))
        shade = 0.7 + 0.2 * coarse + 0.1 * fine - 0.35 * (1.0 - veins) ** 12
    elif kind == "cloth":
        # a plain weave: alternating warp and weft threads, with slub noise along the threads
        threads = int(rng.choice([32, 48, 64]))
        wx, wy = np.sin(np.pi * threads * x) ** 2, np.sin(np.pi * threads * y) ** 2
        over = ((np.floor(threads * x) + np.floor(threads * y)) % 2).astype(np.float64)
        weave = over * wx + (1 - over) * wy
        shade = 0.65 + 0.2 * weave + 0.1 * _periodic_noise(rng, size, 20.0, 80.0) + 0.05 * coarse
    else:
        raise ValueError(f"unknown support texture {kind!r}")
    img = np.clip(shade[..., None] * color[None, None, :], 0.0, 1.0)
    return (img * 255 + 0.5).astype(np.uint8)


def procedural_background(seed: int, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 backdrop: a tilted two-colour gradient, soft blobs and noise."""
    import cv2

    rng = np.random.default_rng(seed)
    c0, c1 = rng.uniform(0.05, 0.95, 3), rng.uniform(0.05, 0.95, 3)
    angle = rng.uniform(0, 2 * np.pi)
    y, x = np.mgrid[0:height, 0:width]
    ramp = (np.cos(angle) * x / width + np.sin(angle) * y / height)
    ramp = (ramp - ramp.min()) / max(np.ptp(ramp), 1e-12)
    img = c0 * (1 - ramp[..., None]) + c1 * ramp[..., None]
    for _ in range(int(rng.integers(3, 9))):  # out-of-focus "room" shapes
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        rx, ry = rng.uniform(0.05, 0.4) * width, rng.uniform(0.05, 0.4) * height
        blob = np.exp(-(((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2) ** rng.uniform(1, 4))
        img = img * (1 - 0.7 * blob[..., None]) + 0.7 * blob[..., None] * rng.uniform(0, 1, 3)
    lo = rng.normal(size=(max(2, height // 32), max(2, width // 32)))
    noise = cv2.resize(lo, (width, height), interpolation=cv2.INTER_CUBIC)
    img = img * (1 + 0.08 * noise[..., None]) + rng.normal(0, 0.01, img.shape)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def load_background(background: Background, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB backdrop of a scene: procedural, or the image scaled to cover the
    frame and cropped at a position drawn from ``background.seed``."""
    if background.kind == "procedural":
        return procedural_background(background.seed, height, width)
    if background.kind != "image":
        raise ValueError(f"unknown background kind {background.kind!r}")
    import cv2

    img = cv2.imread(str(background.path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"background image {background.path!r} cannot be read")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    scale = max(height / img.shape[0], width / img.shape[1])
    new = (max(width, int(np.ceil(img.shape[1] * scale))), max(height, int(np.ceil(img.shape[0] * scale))))
    img = cv2.resize(img, new, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    rng = np.random.default_rng(background.seed)
    y0 = int(rng.integers(0, img.shape[0] - height + 1))
    x0 = int(rng.integers(0, img.shape[1] - width + 1))
    return np.ascontiguousarray(img[y0:y0 + height, x0:x0 + width])


# --------------------------------------------------------------------------------------------
# Scene graph
# --------------------------------------------------------------------------------------------


def _corner_normals(mesh: trimesh.Trimesh, faces: np.ndarray) -> np.ndarray:
    """(len(faces) * 3, 3) shading normals: smooth across gentle edges, flat across sharp ones."""
    fn = mesh.face_normals[faces]
    vn = mesh.vertex_normals[mesh.faces[faces]]  # (F, 3, 3)
    keep = np.einsum("fkc,fc->fk", vn, fn) > _SMOOTH_COS
    out = np.where(keep[..., None], vn, fn[:, None, :])
    return out.reshape(-1, 3)


def _part_meshes(shape: ShapeInstance) -> list[tuple[int, pyrender.Mesh]]:
    """One pyrender mesh per part of ``shape`` (NOCS units): with the instance's texture and
    per-part PBR material (:mod:`simdata.shapes.textures`) where it has one, else its per-face
    colours and its ``material``.

    pyrender culls back faces in its segmentation pass whatever the material says, so a mesh that
    is not a closed, consistently wound solid (a single-surface bowl, a quad) gets every triangle
    a second time with reversed winding and negated normals: with culling on in both passes, the
    copy facing the camera is drawn, lit from its own side, in the colour and the label pass alike.
    """
    mesh = shape.mesh
    tex = shape.texture
    colors = np.asarray(mesh.visual.face_colors, dtype=np.uint8) if mesh.visual.kind else None
    if colors is None or len(colors) != len(mesh.faces):
        colors = np.full((len(mesh.faces), 4), 180, dtype=np.uint8)
    image = None
    if tex is not None:
        # one texture for all parts (uploaded once); u repeats, v stays inside each part's band
        image = pyrender.Texture(source=tex.image, source_channels="RGB", sampler=pyrender.Sampler())
    closed = bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)
    face_parts = np.asarray(shape.face_parts)
    if len(face_parts) != len(mesh.faces):
        face_parts = np.zeros(len(mesh.faces), dtype=np.int32)
    out = []
    for part in np.unique(face_parts):
        faces = np.nonzero(face_parts == part)[0]
        positions = mesh.vertices[mesh.faces[faces]].astype(np.float32)  # (F, 3, 3)
        normals = _corner_normals(mesh, faces).astype(np.float32).reshape(-1, 3, 3)
        if image is not None:
            metallic, roughness = tex.materials[int(part)]
            material = pyrender.MetallicRoughnessMaterial(
                baseColorTexture=image, metallicFactor=metallic, roughnessFactor=roughness, doubleSided=False)
            attrs = {"texcoord_0": tex.uv[faces]}
        else:
            material = pyrender.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0],
                metallicFactor=float(shape.material.get("metallic", 0.1)),
                roughnessFactor=float(shape.material.get("roughness", 0.6)),
                doubleSided=False,
            )
            attrs = {"color_0": np.repeat(colors[faces][:, None, :], 3, axis=1)}
        if not closed:
            positions = np.concatenate([positions, positions[:, ::-1]])
            normals = np.concatenate([normals, -normals[:, ::-1]])
            attrs = {k: np.concatenate([v, v[:, ::-1]]) for k, v in attrs.items()}
        prim = pyrender.Primitive(
            positions=positions.reshape(-1, 3),
            normals=normals.reshape(-1, 3),
            material=material,
            **{k: v.reshape(-1, v.shape[-1]) for k, v in attrs.items()},
        )
        out.append((int(part), pyrender.Mesh([prim])))
    return out


def _support_mesh(support: SupportSurface) -> pyrender.Mesh:
    """The support box, textured on every face with planar UVs (period ``tile_m``)."""
    centre = (0.0, 0.0, support.top_z_m - support.thickness_m / 2)
    size = (support.size_m[0], support.size_m[1], support.thickness_m)
    return _box_mesh([(centre, size)], support_texture(support), support.tile_m, roughness=0.8)


def _box_mesh(boxes, image: np.ndarray, tile_m: float, roughness: float = 0.8) -> pyrender.Mesh:
    """One mesh of the boxes ``[(centre, size)]``, every face textured with ``image`` by planar
    UVs along its normal axis (period ``tile_m``)."""
    tris, normals, uvs = [], [], []
    for centre, size in boxes:
        box = trimesh.creation.box(size)
        box.apply_translation(centre)
        tri = box.vertices[box.faces]  # (F, 3, 3)
        axis = np.abs(box.face_normals).argmax(axis=1)
        uv_axes = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # project along the dominant normal axis
        tris.append(tri)
        normals.append(np.repeat(box.face_normals, 3, axis=0))
        uvs.append(np.take_along_axis(tri, np.repeat(uv_axes[:, None, :], 3, axis=1), axis=2) / tile_m)
    texture = pyrender.Texture(source=image, source_channels="RGB", sampler=pyrender.Sampler())
    material = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=roughness
    )
    prim = pyrender.Primitive(
        positions=np.concatenate(tris).reshape(-1, 3).astype(np.float32),
        normals=np.concatenate(normals).astype(np.float32),
        texcoord_0=np.concatenate(uvs).reshape(-1, 2).astype(np.float32),
        material=material,
    )
    return pyrender.Mesh([prim])


def _room_meshes(room: Room) -> list[pyrender.Mesh]:
    """The room's boxes, one mesh per texture (boxes of one paint share theirs)."""
    groups: dict[tuple, list] = {}
    for box in room.boxes:
        groups.setdefault((box.texture, box.color, box.tile_m), []).append(box)
    meshes = []
    for (kind, color, tile), boxes in groups.items():
        image = surface_texture(kind, color, boxes[0].texture_seed, 128)
        meshes.append(_box_mesh([(b.centre, b.size) for b in boxes], image, tile, roughness=0.9))
    return meshes


def _backdrop_mesh(image: np.ndarray) -> pyrender.Mesh:
    """A unit quad in the camera's (OpenGL) x-y plane facing +z, showing ``image`` unlit (as its
    emission): scaled and placed per frame to fill the view behind the scene."""
    positions = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0],
                          [-0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], dtype=np.float32)
    uv = positions[:, :2] + 0.5
    uv[:, 1] = 1.0 - uv[:, 1]  # image row 0 at the top of the view
    texture = pyrender.Texture(source=image, source_channels="RGB", sampler=pyrender.Sampler())
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[0.0, 0.0, 0.0, 1.0], metallicFactor=0.0, roughnessFactor=1.0,
        emissiveTexture=texture, emissiveFactor=[1.0, 1.0, 1.0])
    prim = pyrender.Primitive(positions=positions, normals=np.tile([0.0, 0.0, 1.0], (6, 1)).astype(np.float32),
                              texcoord_0=uv, material=material)
    return pyrender.Mesh([prim])


def _light_node(light: Light, index: int = 0) -> pyrender.Node:
    color = np.asarray(light.color, dtype=np.float64)
    if light.kind == "directional":
        pl = pyrender.DirectionalLight(color=color, intensity=light.intensity)
    elif light.kind == "point":
        pl = pyrender.PointLight(color=color, intensity=light.intensity)
    elif light.kind == "spot":
        pl = pyrender.SpotLight(color=color, intensity=light.intensity,
                                innerConeAngle=light.inner_cone_rad, outerConeAngle=light.outer_cone_rad)
    else:
        raise ValueError(f"unknown light kind {light.kind!r}")
    # pyrender lights shine along their node's -z axis.
    d = np.asarray(light.direction, dtype=np.float64)
    d = d / max(np.linalg.norm(d), 1e-12)
    z = -d
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, np.cross(z, x), z
    pose[:3, 3] = light.position
    return _Node(_KEY_LIGHT + index, light=pl, matrix=pose)


class Renderer:
    """Renders scenes with one OSMesa context (create once, render many frames).

    The scene graph of the last scene is kept: rendering further frames of the same
    :class:`Scene` only moves the camera (and swaps lights if other lights are given); object
    meshes are cached per ShapeInstance, so scenes sharing instances reuse them.

    Args:
        width, height: image size in pixels.
        K: (3, 3) intrinsics (pixel centres at integer coordinates).
        znear, zfar: clipping range in metres (depth precision ~ z^2 / znear * 2^-24).
        handle_min_pixels, handle_min_fraction: handle visibility threshold (module constants).
        antialias: ``"edge"`` (single-sampled colour, label edges smoothed), ``"msaa"`` (4x
            MSAA colour) or ``"none"`` (see the module docstring); True means ``"msaa"``, False
            ``"none"``. The label pass never blends, whatever the mode.
    """

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        K: np.ndarray = CAMERA25_K,
        znear: float = 0.05,
        zfar: float = 20.0,
        handle_min_pixels: int = HANDLE_MIN_PIXELS,
        handle_min_fraction: float = HANDLE_MIN_FRACTION,
        antialias: str | bool = "edge",
    ):
        for name, v in (("width", width), ("height", height)):
            check_integer(v, name, 8, 8192)
        if not 0 < znear < zfar:
            raise ValueError(f"need 0 < znear < zfar, got znear={znear!r}, zfar={zfar!r}")
        self.width, self.height = int(width), int(height)
        self.K = check_intrinsics(K)
        self.znear, self.zfar = float(znear), float(zfar)
        area = self.width * self.height / (640 * 480)
        self.handle_min_pixels = max(1, int(round(handle_min_pixels * area)))
        self.handle_min_fraction = float(handle_min_fraction)
        if isinstance(antialias, bool):
            antialias = "msaa" if antialias else "none"
        if antialias not in ANTIALIAS_MODES:
            raise ValueError(f"antialias must be one of {ANTIALIAS_MODES} (or a bool), got {antialias!r}")
        self.antialias = antialias
        try:
            self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as e:  # most often: OpenGL was imported before PYOPENGL_PLATFORM was set
            raise RuntimeError(
                "cannot create an offscreen OpenGL context (PYOPENGL_PLATFORM="
                f"{os.environ.get('PYOPENGL_PLATFORM')!r}); set PYOPENGL_PLATFORM=osmesa before "
                f"anything imports OpenGL or pyrender, and install libosmesa6: {e}"
            ) from e
        self._camera = pyrender.IntrinsicsCamera(
            fx=self.K[0, 0], fy=self.K[1, 1], cx=self.K[0, 2] + 0.5, cy=self.K[1, 2] + 0.5,
            znear=self.znear, zfar=self.zfar,
        )
        self._mesh_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._scene: Scene | None = None
        self._key = None
        self._background_image, self._background_of = None, None

    @classmethod
    def from_config(cls, config) -> "Renderer":
        """A renderer with a :class:`simdata.scene.SceneConfig`'s image size and intrinsics."""
        return cls(config.image_width, config.image_height, config.K)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL context may already be gone
            pass

    # ---- scene graph ---------------------------------------------------------------------

    def _meshes_of(self, shape: ShapeInstance):
        meshes = self._mesh_cache.get(shape)
        if meshes is None:
            meshes = _part_meshes(shape)
            self._mesh_cache[shape] = meshes
        return meshes

    def _build(self, scene: Scene) -> None:
        g = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=np.asarray(scene.ambient))
        seg = {}
        codes = {0: (0, -1)}  # packed RGB -> (instance id, part index); 0 = nothing drawn
        support = _Node(_KEY_SUPPORT, mesh=_support_mesh(scene.support))
        g.add_node(support)
        seg[support] = _SUPPORT_CODE
        codes[_pack(_SUPPORT_CODE)] = (0, -1)
        for obj in scene.objects:
            s = obj.shape.scale_m
            pose = obj.pose_world @ np.diag([s, s, s, 1.0])
            for part, mesh in self._meshes_of(obj.shape):
                node = _Node(_KEY_PART + 256 * obj.instance_id + part, mesh=mesh, matrix=pose)
                g.add_node(node)
                code = (obj.instance_id, part + 1, 1)
                seg[node] = code
                codes[_pack(code)] = (obj.instance_id, part)
        self._backdrop = None
        room = scene.room
        if room is not None:
            codes[_pack(_ROOM_CODE)] = (0, -1)
            for k, mesh in enumerate(_room_meshes(room)):
                node = _Node(_KEY_ROOM + k, mesh=mesh)
                g.add_node(node)
                seg[node] = _ROOM_CODE
            if room.backdrop_m > 0:
                image = load_background(scene.background, self.height, self.width)
                self._backdrop = _Node(_KEY_BACKDROP, mesh=_backdrop_mesh(image), matrix=np.eye(4))
                g.add_node(self._backdrop)
                seg[self._backdrop] = _ROOM_CODE
        self._cam_node = _Node(_KEY_CAMERA, camera=self._camera, matrix=np.eye(4))
        g.add_node(self._cam_node)
        self._graph, self._seg = g, seg
        self._code_keys = np.array(sorted(codes), dtype=np.int64)
        self._code_values = np.array([codes[k] for k in self._code_keys], dtype=np.int64)
        self._light_nodes = []
        self._lights = None
        self._set_lights(scene.lights)
        # made on first use (a room leaves no pixel to it), and kept while only the objects move
        if scene.background != self._background_of:
            self._background_image, self._background_of = None, dataclasses.replace(scene.background)

    def _set_lights(self, lights: list[Light]) -> None:
        if lights == self._lights:
            return
        for node in self._light_nodes:
            self._graph.remove_node(node)
        self._light_nodes = [_light_node(light, k) for k, light in enumerate(lights)]
        for node in self._light_nodes:
            self._graph.add_node(node)
        self._lights = list(lights)

    def _scene_key(self, scene: Scene):
        # By value where cheap, so a scene edited in place (a pose, the table) is rebuilt; the
        # renderer keeps the last scene alive, so its id cannot be reused by a new one.
        return (
            id(scene),
            tuple((id(o.shape), o.instance_id, o.pose_world.tobytes()) for o in scene.objects),
            dataclasses.astuple(scene.support), tuple(scene.ambient),
            dataclasses.astuple(scene.background),
            None if scene.room is None else dataclasses.astuple(scene.room),
        )

    # ---- rendering -----------------------------------------------------------------------

    def render(
        self, scene: Scene, cam_to_world: np.ndarray, lights: list[Light] | None = None
    ) -> RenderedFrame:
        """Render one frame of ``scene`` from the OpenCV camera-to-world pose ``cam_to_world``.

        ``lights`` overrides the scene's lights for this frame (None: the scene's).
        """
        if self._renderer is None:
            raise RuntimeError("Renderer is closed")
        T = np.asarray(cam_to_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValueError("cam_to_world must be a (4, 4) rigid transform")
        key = self._scene_key(scene)
        if key != self._key:
            self._build(scene)
            self._scene, self._key = scene, key
        self._set_lights(scene.lights if lights is None else lights)
        self._graph.set_pose(self._cam_node, opencv_to_opengl(T))
        if self._backdrop is not None:
            self._graph.set_pose(self._backdrop, self._backdrop_pose(scene, T))

        (instance, part), depth, codes = self._render_labels()
        color = self._render_color(scene, depth, codes)

        nocs = np.zeros((self.height, self.width, 3), dtype=np.float32)
        world_to_cam = invert_rigid(T)
        infos = []
        # the pixels of every instance in one pass, grouped by id, row-major within a group
        flat = instance.ravel()
        drawn = np.flatnonzero(flat)
        grouped = drawn[np.argsort(flat[drawn], kind="stable")]
        ends = np.cumsum(np.bincount(flat[drawn], minlength=len(scene.objects) + 1))
        for obj in scene.objects:
            T_co = world_to_cam @ obj.pose_world
            R, t, s = T_co[:3, :3], T_co[:3, 3], float(obj.shape.scale_m)
            vs, us = np.divmod(grouped[ends[obj.instance_id - 1]:ends[obj.instance_id]], self.width)
            if len(vs):
                p = backproject_pixels(us, vs, depth[vs, us], self.K)
                c = (p - t) @ R / s  # row-vector form of R^T (p - t) / s
                nocs[vs, us] = np.clip(c, -0.5, 0.5)
                bbox = (int(vs.min()), int(us.min()), int(vs.max()) + 1, int(us.max()) + 1)
            else:
                bbox = None
            handle_px = 0
            handle_visible = True
            if "handle" in obj.shape.part_names:
                handle_idx = obj.shape.part_names.index("handle")
                handle_px = int(np.count_nonzero(part[vs, us] == handle_idx)) if len(vs) else 0
                handle_visible = bool(
                    handle_px >= self.handle_min_pixels
                    and handle_px >= self.handle_min_fraction * max(len(vs), 1)
                )
            infos.append(InstanceInfo(
                instance_id=obj.instance_id, class_id=obj.class_id, category=obj.shape.category,
                model_id=obj.shape.instance_id, R=R.copy(), t=t.copy(), scale=s,
                pixel_count=int(len(vs)), handle_pixels=handle_px, handle_visible=handle_visible,
                bbox=bbox,
            ))
        return RenderedFrame(
            color=color, depth_m=depth, instance=instance, nocs=nocs, part=part,
            instances=infos, cam_to_world=T.copy(), K=self.K.copy(),
            support_mask=codes == _pack(_SUPPORT_CODE),
        )

    def _backdrop_pose(self, scene: Scene, T: np.ndarray) -> np.ndarray:
        """The backdrop quad's pose for camera ``T``: facing the camera ``room.backdrop_m``
        beyond the objects' centre along the optical axis, scaled to overfill the view."""
        lo, hi = scene.objects_bounds()
        depth = float((invert_rigid(T) @ np.append((lo + hi) / 2, 1.0))[2]) + scene.room.backdrop_m
        depth = min(max(depth, 2 * self.znear), 0.9 * self.zfar)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        # centred on the image centre, one pixel wider than the image on every side
        w, h = depth * (self.width + 2) / fx, depth * (self.height + 2) / fy
        x0 = ((self.width - 1) / 2 - cx) / fx * depth
        y0 = ((self.height - 1) / 2 - cy) / fy * depth
        local = np.diag([w, h, 1.0, 1.0])
        local[:3, 3] = [x0, -y0, -depth]  # OpenGL camera frame: y up, looking down -z
        return opencv_to_opengl(T) @ local

    def _background(self, scene: Scene) -> np.ndarray:
        """The scene's (H, W, 3) backdrop image, made once per scene when first needed."""
        if self._background_image is None:
            self._background_image = load_background(scene.background, self.height, self.width)
        return self._background_image

    def _render_color(self, scene: Scene, depth: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 lit colour over the background, anti-aliased by ``self.antialias``."""
        flags = pyrender.RenderFlags.RGBA
        if scene.shadows:
            flags |= pyrender.RenderFlags.SHADOWS_DIRECTIONAL | pyrender.RenderFlags.SHADOWS_SPOT
        if self.antialias == "msaa":
            rgba, _ = self._draw(flags, multisample=True)
            rgba = rgba.astype(np.float32) / 255.0
            # MSAA output is premultiplied over the transparent black clear colour.
            color = rgba[..., :3] + (1.0 - rgba[..., 3:]) * (self._background(scene).astype(np.float32) / 255.0)
            return (np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8)
        # The default framebuffer is single-sampled and has no alpha: the label pass says which
        # pixels were drawn, exactly.
        rgb, _ = self._draw(flags)
        drawn = depth > 0
        color = rgb[..., :3] if drawn.all() else np.where(drawn[..., None], rgb[..., :3], self._background(scene))
        if self.antialias == "edge":
            color = edge_antialias(color, codes)
        return color

    def _draw(self, flags, seg_node_map=None, multisample=False):
        """One pyrender pass. ``multisample`` renders into pyrender's 4x multisampled framebuffer
        objects (OSMesa's context supports them, but pyrender's OSMesa platform only offers its
        single-sampled default buffer, which also has no alpha)."""
        osr = self._renderer
        if not multisample:
            return osr.render(self._graph, flags=flags, seg_node_map=seg_node_map)
        osr._platform.make_current()
        try:
            inner = osr._renderer
            inner.viewport_width, inner.viewport_height = self.width, self.height
            return inner.render(self._graph, flags | pyrender.RenderFlags.OFFSCREEN, seg_node_map)
        finally:
            osr._platform.make_uncurrent()

    def _render_labels(self):
        """Segmentation + depth pass: ((instance, part), depth_m) with every pixel verified."""
        # The default framebuffer is single-sampled: one fragment per pixel, at its centre.
        seg_rgb, depth = self._draw(pyrender.RenderFlags.SEG, self._seg)
        packed = _pack_image(seg_rgb)
        pos = np.minimum(np.searchsorted(self._code_keys, packed), len(self._code_keys) - 1)
        ok = self._code_keys[pos] == packed
        if not ok.all():
            bad = np.unique(packed[~ok])[:5]
            raise RuntimeError(
                f"segmentation pass returned {np.count_nonzero(~ok)} pixels with colours that no "
                f"node was drawn with (e.g. packed {bad.tolist()}): the context blends samples "
                "(MSAA/filtering), so masks would be wrong"
            )
        instance = self._code_values[pos, 0].astype(np.int32)
        part = self._code_values[pos, 1].astype(np.int16)
        depth = np.asarray(depth, dtype=np.float32).copy()
        drawn = packed != 0
        if np.any(drawn != (depth > 0)):
            raise RuntimeError("segmentation and depth disagree on which pixels were drawn")
        return (instance, part), depth, packed


def label_edges(codes: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose label code differs from one of their 4-neighbours' (both sides
    of every border are marked)."""
    edge = np.zeros(codes.shape, dtype=bool)
    dx = codes[:, 1:] != codes[:, :-1]
    dy = codes[1:, :] != codes[:-1, :]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return edge


def edge_antialias(color: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Anti-alias a single-sampled (H, W, 3) uint8 image at the borders of the (H, W) label
    ``codes``: each edge pixel (:func:`label_edges`) becomes the mean of itself and the 3 x 3
    Gaussian average ([1, 2, 1]^2 / 16, borders reflected) around it; other pixels are unchanged."""
    import cv2

    edge = label_edges(codes)
    blurred = cv2.filter2D(color, -1, _AA_KERNEL, borderType=cv2.BORDER_REFLECT_101)
    out = color.copy()
    out[edge] = blurred[edge]
    return out


# half the pixel itself, half the 3 x 3 Gaussian [1, 2, 1]^2 / 16 around it
_AA_KERNEL = (np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]) / 32.0).astype(np.float32)
_AA_KERNEL[1, 1] += 0.5


def _pack(code) -> int:
    r, g, b = (int(v) for v in code)
    return (r << 16) | (g << 8) | b


def _pack_image(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
