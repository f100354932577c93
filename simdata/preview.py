"""Contact sheet of a generated split: one row per frame (colour, depth, mask, NOCS map).

    from simdata.preview import write_preview
    write_preview(root, "val", 8)          # root/preview.png, the first 8 frames of the list

Depth is shown with the turbo colour map from near (blue) to far (red), missing depth black;
the mask gives each instance id a fixed colour, background black; the NOCS map is shown as
stored (the coordinate as colour).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from simdata import nocs_io
from simdata.utils.atomic import atomic_write_bytes

TILE_WIDTH = 320
PREVIEW_NAME = "preview.png"


def _palette(n: int = 256) -> np.ndarray:
    rng = np.random.default_rng(0)
    colours = rng.integers(60, 256, size=(n, 3)).astype(np.uint8)
    colours[nocs_io.BACKGROUND] = 0
    return colours


def _depth_image(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    if not valid.any():
        return np.zeros(depth_mm.shape + (3,), np.uint8)
    lo, hi = np.percentile(depth_mm[valid], [1, 99])
    scaled = np.clip((depth_mm.astype(np.float64) - lo) / max(hi - lo, 1.0), 0, 1)
    out = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~valid] = 0
    return out


def frame_tiles(prefix: str) -> list[np.ndarray]:
    """(colour, depth, mask, NOCS) BGR uint8 images of the frame files ``{prefix}_*.png``."""
    color = cv2.imread(f"{prefix}_color.png", cv2.IMREAD_COLOR)
    depth = cv2.imread(f"{prefix}_depth.png", cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(f"{prefix}_mask.png", cv2.IMREAD_UNCHANGED)
    coord = cv2.imread(f"{prefix}_coord.png", cv2.IMREAD_COLOR)
    if any(img is None for img in (color, depth, mask, coord)):
        raise ValueError(f"{prefix}: a frame image is missing or unreadable")
    if mask.ndim == 3:
        mask = mask[..., 0]
    return [color, _depth_image(depth), _palette()[mask], coord]


def contact_sheet(root: str | Path, split: str, n: int) -> np.ndarray:
    """BGR uint8 sheet of the first ``n`` frames of ``root/CAMERA/{split}_list.txt`` (all of
    them if it has fewer), each image scaled to ``TILE_WIDTH`` pixels wide."""
    root = Path(root)
    listing = root / "CAMERA" / f"{split}_list.txt"
    if not listing.is_file():
        raise ValueError(f"{listing}: no list file (the split is not complete)")
    entries = [e for e in listing.read_text().split() if e][:n]
    if not entries:
        raise ValueError(f"{listing}: lists no frames")
    rows = []
    for entry in entries:
        tiles = frame_tiles(str(root / "CAMERA" / entry))
        h, w = tiles[0].shape[:2]
        size = (TILE_WIDTH, max(1, round(h * TILE_WIDTH / w))) if w > TILE_WIDTH else (w, h)
        rows.append(np.concatenate([cv2.resize(t, size, interpolation=cv2.INTER_AREA if t is not tiles[2]
                                               else cv2.INTER_NEAREST) for t in tiles], axis=1))
    return np.concatenate(rows, axis=0)


def write_preview(root: str | Path, split: str, n: int) -> Path:
    """Write :func:`contact_sheet` as ``root/preview.png`` (atomic); returns its path."""
    sheet = contact_sheet(root, split, n)
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise ValueError(f"{root}: cannot encode the contact sheet")
    path = Path(root) / PREVIEW_NAME
    atomic_write_bytes(path, buf.tobytes())
    return path
