"""Procedural, UV-mapped textures and per-part PBR materials of the generated instances.

Every part of an instance gets a style by category and part name: a printed ``label`` (colour
fields, stripes and text drawn with OpenCV) on cans and bottles, a ``glaze`` (with bands, dots or
speckles) on mugs and bowls, ``metal`` (brushed) and ``plastic`` on cameras and laptops, ``plain``
for glass and displays. A part's texture is drawn in the part's own colour (the mesh's face
colour), so the category's colour scheme is kept.

One texture image holds all parts of an instance: part ``k`` owns the rows
``[k * BAND, (k + 1) * BAND)`` (``BAND_MARGIN`` rows at each edge repeat the band's border, so
mipmaps do not bleed one part into the next). UVs are per face corner, OpenGL convention (v = 0
at the image's bottom row): revolved categories map a part cylindrically about the NOCS y axis
(u = angle, v = height; faces across the seam get u > 1, and the band repeats along u), the
others project each face along its dominant normal axis.

The texture is a function of the instance's (category, split, seed) through its own random
stream, so shapes and their physics do not change with it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WIDTH = 256
BAND = 64
BAND_MARGIN = 4
STYLES = ("label", "glaze", "metal", "plastic", "plain")
_CYLINDRICAL = ("can", "bottle", "mug", "bowl")
_PART_STYLES = {
    "can": {"body": "label"},
    "bottle": {"body": "label", "neck": "glaze", "cap": "plastic"},
    "mug": {"body": "glaze", "handle": "glaze"},
    "bowl": {"bowl": "glaze", "rim": "glaze"},
    "camera": {"body": ("plastic", "metal"), "grip": "plastic", "lens": "metal", "glass": "plain",
               "top": ("metal", "plastic"), "button": "plastic", "flash": "plain", "display": "plain"},
    "laptop": {"base": ("metal", "plastic"), "screen": ("metal", "plastic"), "display": "plain",
               "hinge": "plastic", "keyboard": "plastic", "keys": "plastic", "touchpad": "plastic"},
    "distractor": {"body": ("label", "glaze", "metal", "plastic")},
}
# (metallic, roughness) ranges per style
_PBR = {
    "label": ((0.0, 0.5), (0.25, 0.6)),
    "glaze": ((0.0, 0.05), (0.1, 0.45)),
    "metal": ((0.6, 1.0), (0.25, 0.55)),
    "plastic": ((0.0, 0.1), (0.35, 0.8)),
    "plain": ((0.0, 0.2), (0.1, 0.6)),
}
_FONTS = (0, 1, 2, 3, 4, 6, 7)  # cv2.FONT_HERSHEY_* (5, script complex, is unreadable small)
_LETTERS = "ABCDEFGHIJKLMNOPRSTUVWXYZ"


@dataclass(eq=False)
class Texture:
    """An instance's texture: ``image`` (H, W, 3) uint8 RGB, ``uv`` (F, 3, 2) float32 per face
    corner (OpenGL: v = 0 at the bottom row; u may exceed 1 where a band repeats), ``styles`` and
    ``materials`` ((metallic, roughness)) per part, in ``part_names`` order, and each face's
    part index ``face_parts`` (F,)."""

    image: np.ndarray
    uv: np.ndarray
    styles: tuple[str, ...]
    materials: tuple[tuple[float, float], ...]
    face_parts: np.ndarray


def make_texture(category: str, mesh, face_parts: np.ndarray, part_names, rng: np.random.Generator) -> Texture:
    """The texture of an instance of ``category`` (a category name or ``"distractor"``) with the
    NOCS-frame ``mesh`` (per-face colours give each part's base colour)."""
    face_parts = np.asarray(face_parts)
    n_parts = len(part_names)
    colors = np.asarray(mesh.visual.face_colors, dtype=np.float64)[:, :3] / 255.0 \
        if mesh.visual.kind == "face" else np.full((len(mesh.faces), 3), 0.7)
    styles, materials, bands = [], [], []
    table = _PART_STYLES.get(category, {})
    for k, name in enumerate(part_names):
        style = table.get(name, "plastic")
        if isinstance(style, tuple):
            style = str(rng.choice(style))
        sel = face_parts == k
        base = np.median(colors[sel], axis=0) if sel.any() else np.full(3, 0.7)
        bands.append(_band(style, base, rng))
        (m0, m1), (r0, r1) = _PBR[style]
        styles.append(style)
        materials.append((float(rng.uniform(m0, m1)), float(rng.uniform(r0, r1))))
    image = np.concatenate(bands) if bands else np.full((BAND, WIDTH, 3), 180, np.uint8)
    uv = _uv(category, mesh, face_parts, max(n_parts, 1))
    return Texture(image=image, uv=uv, styles=tuple(styles), materials=tuple(materials), face_parts=face_parts)


# ---------------------------------------------------------------------------------------- UVs


def _uv(category: str, mesh, face_parts: np.ndarray, n_parts: int) -> np.ndarray:
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # (F, 3, 3)
    local = np.zeros(tri.shape[:2] + (2,))
    for k in range(n_parts):
        sel = face_parts == k
        if not sel.any():
            continue
        t = tri[sel]
        if category in _CYLINDRICAL:
            local[sel] = _cylindrical(t)
        else:
            local[sel] = _box_projection(t, mesh.face_normals[sel])
    # band k: rows [k * BAND + margin, (k + 1) * BAND - margin] of the image, v up
    height = n_parts * BAND
    row = face_parts[:, None] * BAND + BAND_MARGIN + (1.0 - local[..., 1]) * (BAND - 2 * BAND_MARGIN)
    return np.stack([local[..., 0], 1.0 - row / height], axis=-1).astype(np.float32)


def _cylindrical(tri: np.ndarray) -> np.ndarray:
    """(F, 3, 2) (u, v) about the y axis: u = angle / 2 pi in [0, 1) (+1 across the seam),
    v = height within the part's y range."""
    u = (np.arctan2(tri[..., 0], tri[..., 2]) / (2 * np.pi)) % 1.0
    wraps = (u.max(axis=1) - u.min(axis=1)) > 0.5
    u = np.where(wraps[:, None] & (u < 0.5), u + 1.0, u)
    y = tri[..., 1]
    v = (y - y.min()) / max(np.ptp(y), 1e-9)
    return np.stack([u, v], axis=-1)


def _box_projection(tri: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(F, 3, 2) (u, v) in [0, 1]: each face projected along its dominant normal axis onto the
    other two (y as v where it is one of them)."""
    axis = np.abs(normals).argmax(axis=1)
    uv_axes = np.array([[2, 1], [0, 2], [0, 1]])[axis]
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    norm = (tri - lo) / span
    return np.take_along_axis(norm, np.repeat(uv_axes[:, None, :], 3, axis=1), axis=2)


# ------------------------------------------------------------------------------------ images


def _noise(rng: np.random.Generator, shape, cutoff_rows: float, cutoff_cols: float) -> np.ndarray:
    """Smooth noise in [0, 1], periodic in both directions (low-passed white noise via FFT);
    cutoffs in cycles per image."""
    white = rng.normal(size=shape)
    ky = np.fft.fftfreq(shape[0])[:, None] * shape[0] / cutoff_rows
    kx = np.fft.fftfreq(shape[1])[None, :] * shape[1] / cutoff_cols
    f = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-(ky**2 + kx**2))))
    f -= f.min()
    return f / max(f.max(), 1e-12)


def _hsv(rng: np.random.Generator, s=(0.3, 1.0), v=(0.3, 1.0)) -> np.ndarray:
    import colorsys

    return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*s), rng.uniform(*v)))


def _band(style: str, base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(BAND, WIDTH, 3) uint8 image of one part (row 0 at the part's top)."""
    h, w = BAND - 2 * BAND_MARGIN, WIDTH
    if style == "label":
        img = _label(base, rng, h, w)
    elif style == "glaze":
        img = _glaze(base, rng, h, w)
    elif style == "metal":
        tint = 0.55 + 0.45 * base if rng.uniform() < 0.5 else np.full(3, rng.uniform(0.5, 0.9))
        streaks = _noise(rng, (h, w), 40.0, 1.5) if rng.uniform() < 0.5 else _noise(rng, (h, w), 1.5, 60.0)
        img = tint * (0.82 + 0.18 * streaks[..., None])
    elif style == "plastic":
        img = base * (0.93 + 0.07 * _noise(rng, (h, w), 30.0, 60.0)[..., None])
    else:
        img = base * (0.97 + 0.03 * _noise(rng, (h, w), 8.0, 16.0)[..., None])
    img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return np.pad(img, ((BAND_MARGIN, BAND_MARGIN), (0, 0), (0, 0)), mode="edge")


def _label(base: np.ndarray, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A printed label between plain (metal or plastic) ends: colour fields, stripes, text."""
    import cv2

    end = 0.6 + 0.4 * base if rng.uniform() < 0.5 else np.full(3, rng.uniform(0.6, 0.85))
    img = np.ones((h, w, 3)) * end
    top, bottom = int(h * rng.uniform(0.08, 0.2)), int(h * rng.uniform(0.8, 0.92))
    paper = _hsv(rng)
    img[top:bottom] = paper
    x = 0
    while x < w:  # colour fields around the label
        width = int(rng.integers(w // 8, w // 2))
        if rng.uniform() < 0.5:
            y0 = int(rng.integers(top, bottom - 4))
            img[y0:bottom, x:x + width] = _hsv(rng)
        x += width
    for _ in range(int(rng.integers(0, 4))):  # stripes all around
        y0 = int(rng.integers(top, bottom - 2))
        img[y0:y0 + int(rng.integers(1, max(2, h // 12))), :] = _hsv(rng)
    canvas = np.ascontiguousarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
    for _ in range(int(rng.integers(1, 4))):  # brand names, kept off the seam
        text = "".join(rng.choice(list(_LETTERS), size=int(rng.integers(3, 9))))
        font = int(rng.choice(_FONTS))
        scale = rng.uniform(0.5, 1.4) * (bottom - top) / 60.0
        thick = int(rng.integers(1, 4))
        (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
        if tw >= w - 20 or th >= bottom - top - 4:
            continue
        org = (int(rng.integers(10, w - tw - 10)), int(rng.integers(top + th + 2, bottom - 2)))
        colour = tuple(int(c) for c in (_hsv(rng, v=(0.0, 1.0)) * 255))
        cv2.putText(canvas, text, org, font, scale, colour, thick, cv2.LINE_AA)
    return canvas.astype(np.float64) / 255.0


def _glaze(base: np.ndarray, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A glazed surface: the part's colour with a slow variation and a pattern (bands around it,
    dots, speckles, or none)."""
    import cv2

    img = base * (0.9 + 0.1 * _noise(rng, (h, w), 2.0, 4.0))[..., None]
    pattern = str(rng.choice(["none", "bands", "dots", "speckle"], p=[0.3, 0.3, 0.2, 0.2]))
    accent = _hsv(rng)
    if pattern == "bands":
        for _ in range(int(rng.integers(1, 4))):
            y0 = int(rng.integers(0, h - 2))
            img[y0:y0 + int(rng.integers(2, max(3, h // 6)))] = accent
    elif pattern == "dots":
        canvas = np.ascontiguousarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
        n = int(rng.choice([8, 16, 32]))  # divides the width: the pattern repeats around the seam
        step = w // n
        radius = int(rng.integers(2, max(3, step // 3)))
        colour = tuple(int(c) for c in accent * 255)
        for row, y in enumerate(range(step // 2, h, step)):
            for x in range(step // 2 + (step // 2) * (row % 2), w + step, step):
                cv2.circle(canvas, (x % w, y), radius, colour, -1, cv2.LINE_AA)
        img = canvas.astype(np.float64) / 255.0
    elif pattern == "speckle":
        spots = _noise(rng, (h, w), 40.0, 160.0) > 0.8
        img[spots] = img[spots] * 0.6
    return img
