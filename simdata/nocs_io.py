"""Read and write the public NOCS file layout (CAMERA25 / REAL275) with SPD's label files.

One frame is ``{scene_dir}/{frame:04d}_*`` (docs/FORMATS.md, "The files of one frame"):

* ``_color.png``  8-bit RGB, stored BGR as OpenCV writes it;
* ``_depth.png``  uint16 millimetres, 0 = no measurement (our noisy sensor depth);
  ``_depth_clean.png`` the same without sensor noise (ours only, public data has none);
* ``_mask.png``   8-bit instance ids, 255 = background, read as channel 2 of OpenCV's BGR image;
* ``_coord.png``  8-bit NOCS map: OpenCV BGR -> RGB, / 255, z -> 1 - z gives c + 0.5;
* ``_meta.txt``   ``instance_id class_id synset model_id`` (CAMERA) or ``instance_id class_id model``
  (REAL), sorted by instance id 1..K, single spaces, every line newline-terminated;
* ``_label.pkl``  SPD's ground truth (``preprocess/pose_data.py``), mugs re-labelled to SPD's
  body-centred frame.

Dataset-level files: ``obj_models/{subset}/{synset}/{model_id}/{model.obj,bbox.txt}``,
``obj_models/{camera,real}_{split}.pkl`` (model id -> (1024, 3) points, NOCS scale),
``obj_models/mug_meta.pkl`` (model id -> [T0 (3,), s0]) and ``{source}/{split}_list.txt``.

Facts taken from the public readers, where they decide details the contract leaves open:

* NOCS ``dataset.py`` indexes meta lines by ``instance_id - 1`` and parses them with
  ``line[:-1].split(' ')``: ids must be exactly 1..K in order, separated by single spaces, and the
  last line needs its newline. It asserts 255 occurs in the mask and fewer than 20 distinct mask
  values (so at most 18 instances), and visits ``{scene:05d}/{frame:04d}`` for frame < 10 only,
  scene folders numbered 0..N-1 without gaps (SPD's list builder does the same).
* The CAMERA 3-channel depth is ``img[:, :, 1] * 256 + img[:, :, 2]`` of the OpenCV (BGR) array,
  i.e. green * 256 + *red*; the public description's "G·256 + B" names OpenCV's array index 2,
  which holds the red channel. SPD's ``load_depth`` maps 32001 to 0 for that encoding only; NOCS's does not.
* SPD's ``process_data`` leaves out of the label any instance with fewer than 64 mask pixels with
  depth > 0, and the whole frame if an instance's box is wider than 600 or taller than 440 px.
* ``bbox.txt`` is read as ``bbox[0] - bbox[1]`` = the extents: line 1 the max corner, line 2 the
  min corner.
* Pickles are written with protocol 3 (what SPD's Python 3 ``cPickle.dump`` wrote) and with NumPy
  globals under their NumPy 1.x names (``numpy.core.multiarray``): a pickle naming
  ``numpy._core`` cannot be loaded by NumPy 1.x (numpy/numpy#28340), which SPD-era code runs on.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import pickletools
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from simdata import categories
# atomic_write_bytes is simdata.utils.atomic's, re-exported here for compatibility.
from simdata.utils.atomic import TMP_SUFFIX, atomic_write_bytes, write_temp  # noqa: F401
from simdata.utils import pickles
from simdata.utils.checks import check_integer

PathLike = str | os.PathLike

#: Mask value of pixels that belong to no instance.
BACKGROUND = 255
#: The NOCS loader asserts fewer than 20 distinct mask values (background included).
MAX_INSTANCES = 18
#: The NOCS loader and SPD's list builder visit frames 0..9 of each scene folder.
FRAMES_PER_SCENE = 10
#: SPD's ``load_depth``: this value of the CAMERA 3-channel encoding means "no depth".
DEPTH_ENCODED_INVALID = 32001
#: SPD's ``process_data`` drops instances with fewer mask pixels with depth > 0.
MIN_LABEL_PIXELS = 64
#: SPD's ``process_data`` drops frames with an instance box wider / taller than this (px).
MAX_BOX_WIDTH, MAX_BOX_HEIGHT = 600, 440
MUG_CLASS_ID = categories.get("mug").class_id
#: Pickle protocol of SPD's label files (Python 3 ``cPickle.dump`` default before 3.8).
PICKLE_PROTOCOL = 3

#: Files of one of our frames; meta is renamed last, so its presence marks a complete frame.
FRAME_SUFFIXES = (
    "color.png", "depth.png", "depth_clean.png", "mask.png", "coord.png", "label.pkl", "meta.txt",
)
LABEL_KEYS = ("class_ids", "bboxes", "scales", "rotations", "translations", "instance_ids",
              "model_list")
_FRAME_FILE = re.compile(r"^(\d{4})_(.+)$")
#: simdata.utils.atomic's temporary files of a frame (``.0003_color.png.abc123.tmp``).
_FRAME_TMP = re.compile(r"^\.(\d{4})_.+" + re.escape(TMP_SUFFIX) + "$")


def _encode_png(img: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {img.dtype} image of shape {img.shape}")
    return buf.tobytes()


def _imread(path: PathLike, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValueError(f"{path}: not a readable image (corrupt or not a PNG)")
    return img


# ----------------------------------------------------------------------------- pickles

def _numpy1_global_names(data: bytes) -> bytes:
    """Rename NumPy 2's ``numpy._core`` globals to NumPy 1's ``numpy.core`` in a protocol-3 pickle.

    Protocol 3 writes globals as text (GLOBAL opcode, ``c module\\nname\\n``), so the rename is an
    opcode-exact rewrite. NumPy 2 still resolves ``numpy.core.multiarray`` (and without warning
    for the names pickles use); NumPy 1.x knows only those names.
    """
    out, last = io.BytesIO(), 0
    for op, arg, pos in pickletools.genops(data):
        if op.name == "GLOBAL" and arg.startswith("numpy._core"):
            module, name = arg.split(" ", 1)
            out.write(data[last:pos])
            out.write(b"c" + module.replace("numpy._core", "numpy.core", 1).encode() + b"\n"
                      + name.encode() + b"\n")
            last = pos + 1 + len(module) + 1 + len(name) + 1
    out.write(data[last:])
    return out.getvalue()


def dumps_pickle(obj: Any) -> bytes:
    """Pickle ``obj`` as SPD's files are: protocol 3, loadable by NumPy 1.x and 2.x."""
    return _numpy1_global_names(pickle.dumps(obj, protocol=PICKLE_PROTOCOL))


def read_pickle(path: PathLike) -> Any:
    """Load a pickle of the formats above (NumPy arrays, scalars and dtypes in builtin containers)
    with :func:`simdata.utils.pickles.load`: a pickle naming any other global (one that could run
    code) is refused. ``ValueError`` naming the file if it is missing, corrupt or refused."""
    return pickles.load(path)


def write_pickle(path: PathLike, obj: Any) -> None:
    """Atomically write ``obj`` with :func:`dumps_pickle`."""
    atomic_write_bytes(path, dumps_pickle(obj))


# ----------------------------------------------------------------------------- depth

#: ``meta.json`` "format" of a root this project's generator wrote (its depth: 16-bit single-channel).
SIMDATA_FORMAT = "NOCS CAMERA25 layout with SPD labels (simdata)"


def written_by_simdata(root: PathLike) -> bool:
    """Whether ``root/meta.json`` says this project's generator wrote the root."""
    try:
        meta = json.loads((Path(root) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == SIMDATA_FORMAT


def read_depth(path: PathLike, encoded: bool = True) -> np.ndarray:
    """Read a depth PNG as (H, W) uint16 millimetres (0 = no measurement).

    Accepts uint16 single-channel PNGs and, with ``encoded``, CAMERA's 3-channel 8-bit encoding
    (``img[:, :, 1] * 256 + img[:, :, 2]`` of the OpenCV array, 32001 -> 0, as SPD's load_depth).
    ``encoded=False`` (a root :func:`written_by_simdata`, which never writes that encoding) refuses a
    3-channel image: a colour PNG in a depth file's place would decode to nonsense distances.
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3 and not encoded:
        raise ValueError(f"{path}: a {img.shape[2]}-channel {img.dtype} image (a colour picture?) where this "
                         "dataset holds 16-bit single-channel depth (its meta.json names this generator)")
    if img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] >= 3:
        depth = img[:, :, 1].astype(np.uint16) * np.uint16(256) + img[:, :, 2].astype(np.uint16)
        depth[depth == DEPTH_ENCODED_INVALID] = 0
        return depth
    if img.ndim == 2 and img.dtype == np.uint16:
        return img
    raise ValueError(f"{path}: unsupported depth image ({img.dtype}, shape {img.shape}); expected "
                     "uint16 (H, W) or the 3-channel 8-bit CAMERA encoding")


def write_depth(path: PathLike, depth_mm: np.ndarray) -> None:
    """Write (H, W) uint16 millimetres as a 16-bit single-channel PNG (atomic)."""
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise ValueError(f"depth_mm for {path} must be (H, W) uint16 millimetres, "
                         f"got {depth_mm.dtype} shape {depth_mm.shape}")
    atomic_write_bytes(path, _encode_png(depth_mm, Path(path)))


# ----------------------------------------------------------------------------- mask

def read_mask(path: PathLike) -> np.ndarray:
    """Read an instance mask as (H, W) uint8 (255 = background).

    Read exactly as the NOCS and SPD loaders do: ``cv2.imread(path)[:, :, 2]``.
    """
    return np.ascontiguousarray(_imread(path, cv2.IMREAD_COLOR)[:, :, 2])


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write an (H, W) uint8 instance mask (255 = background) as a grayscale PNG (atomic)."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise ValueError(f"mask for {path} must be (H, W) uint8, got {mask.dtype} shape {mask.shape}")
    atomic_write_bytes(path, _encode_png(mask, Path(path)))


# ----------------------------------------------------------------------------- coord (NOCS map)

def read_coord(path: PathLike) -> np.ndarray:
    """Read a NOCS map as (H, W, 3) float32 c + 0.5 in [0, 1] (BGR -> RGB, / 255, z = 1 - z).

    Background pixels (stored 0) read as (0, 0, 1), as in the public loaders: mask them.
    """
    img = _imread(path, cv2.IMREAD_COLOR)[:, :, :3]
    coord = img[:, :, ::-1].astype(np.float32) / 255.0
    coord[:, :, 2] = 1.0 - coord[:, :, 2]
    return coord


def encode_coord(nocs: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The (H, W, 3) uint8 BGR image of a NOCS map, as written to ``_coord.png``.

    Each channel is q = round((c + 0.5) * 255); z is stored as 255 - q so that the reader's
    ``1 - z`` returns q / 255 exactly (error <= 1 / 510 NOCS units). Invalid pixels are 0.
    """
    nocs = np.asarray(nocs, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if nocs.ndim != 3 or nocs.shape[2] != 3 or valid.shape != nocs.shape[:2]:
        raise ValueError(f"nocs must be (H, W, 3) and valid (H, W), got {nocs.shape} and {valid.shape}")
    vals = nocs[valid]
    if not np.all(np.isfinite(vals)) or np.any(np.abs(vals) > 0.5 + 1e-6):
        raise ValueError("nocs values where valid must be finite and within [-0.5, 0.5], got range "
                         f"[{vals.min() if vals.size else 0:.6f}, {vals.max() if vals.size else 0:.6f}]")
    q = np.clip(np.rint((vals + 0.5) * 255.0), 0, 255).astype(np.uint8)  # only where valid: faster
    q[:, 2] = 255 - q[:, 2]
    out = np.zeros(nocs.shape, dtype=np.uint8)
    out[valid] = q[:, ::-1]
    return out


def write_coord(path: PathLike, nocs: np.ndarray, valid: np.ndarray) -> None:
    """Write a (H, W, 3) NOCS map c in [-0.5, 0.5] (0 where not ``valid``) as ``_coord.png``."""
    atomic_write_bytes(path, _encode_png(encode_coord(nocs, valid), Path(path)))


# ----------------------------------------------------------------------------- meta

@dataclass(frozen=True)
class MetaLine:
    """One ``_meta.txt`` line. ``synset`` is None for REAL's 3-token lines."""

    instance_id: int
    class_id: int
    synset: str | None
    model_id: str

    def to_line(self) -> str:
        tokens = [str(self.instance_id), str(self.class_id)]
        tokens += [self.model_id] if self.synset is None else [self.synset, self.model_id]
        return " ".join(tokens) + "\n"


def read_meta(path: PathLike) -> list[MetaLine]:
    """Parse ``_meta.txt`` (CAMERA 4-token or REAL 3-token lines)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    lines = []
    for n, raw in enumerate(path.read_text().splitlines(), start=1):
        if raw.strip() == "":
            continue
        tokens = raw.strip().split(" ")
        if len(tokens) not in (3, 4):
            raise ValueError(f"{path}:{n}: expected 3 or 4 space-separated tokens, got {raw!r}")
        try:
            inst, cls = int(tokens[0]), int(tokens[1])
        except ValueError:
            raise ValueError(f"{path}:{n}: instance and class ids must be integers, got {raw!r}") from None
        synset = tokens[2] if len(tokens) == 4 else None
        lines.append(MetaLine(inst, cls, synset, tokens[-1]))
    return lines


def _check_meta(lines: Sequence[MetaLine], where: str) -> list[MetaLine]:
    lines = sorted(lines, key=lambda m: m.instance_id)
    ids = [m.instance_id for m in lines]
    if ids != list(range(1, len(ids) + 1)):
        raise ValueError(f"{where}: instance ids must be 1..K without gaps or repeats (the NOCS "
                         f"loader indexes meta lines by id - 1), got {ids}")
    if len(lines) > MAX_INSTANCES:
        raise ValueError(f"{where}: {len(lines)} instances, at most {MAX_INSTANCES} allowed")
    for m in lines:
        if not 0 <= m.class_id <= categories.NUM_CATEGORIES:
            raise ValueError(f"{where}: instance {m.instance_id} has class id {m.class_id}, "
                             f"expected 0..{categories.NUM_CATEGORIES}")
        for tok in (m.model_id,) + (() if m.synset is None else (m.synset,)):
            if not tok or re.search(r"\s", tok):
                raise ValueError(f"{where}: instance {m.instance_id}: token {tok!r} is empty or "
                                 "contains whitespace")
    return lines


def write_meta(path: PathLike, lines: Iterable[MetaLine]) -> None:
    """Write ``_meta.txt``: sorted by instance id (1..K), single spaces, newline after every line."""
    lines = _check_meta(list(lines), str(path))
    atomic_write_bytes(path, "".join(m.to_line() for m in lines).encode())


# ----------------------------------------------------------------------------- label

def read_label(path: PathLike) -> dict:
    """Load an SPD ``_label.pkl``; ``ValueError`` naming the file if missing, corrupt or incomplete."""
    label = read_pickle(path)
    if not isinstance(label, dict):
        raise ValueError(f"{path}: expected a dict, got {type(label).__name__}")
    missing = [k for k in LABEL_KEYS if k not in label]
    if missing:
        raise ValueError(f"{path}: label lacks keys {missing}")
    n = len(label["instance_ids"])
    for k in LABEL_KEYS + ("size", "poses", "handle_visibility"):
        if k in label and len(label[k]) != n:
            raise ValueError(f"{path}: label[{k!r}] has {len(label[k])} entries, "
                             f"instance_ids has {n}")
    return label


def write_label(path: PathLike, label: Mapping) -> None:
    """Write an SPD ``_label.pkl`` (atomic, protocol 3, NumPy-1.x-loadable)."""
    missing = [k for k in LABEL_KEYS if k not in label]
    if missing:
        raise ValueError(f"label for {path} lacks keys {missing}")
    write_pickle(path, dict(label))


def build_label(instances: Iterable[Mapping], split_is_test: bool,
                mug_meta: Mapping[str, Sequence] | None) -> dict:
    """SPD ``_label.pkl`` contents from ground truth.

    Args:
        instances: per instance a mapping with ``instance_id``, ``class_id`` (0 = distractor, left
            out as SPD does), ``model_id``, ``R`` (3, 3), ``t`` (3,) m, ``scale`` (s, m; the
            bbox-centred NOCS pose p = s R c + t), ``nocs_size`` (3,) NOCS extents,
            ``handle_visible`` (bool), ``bbox`` [y1, x1, y2, x2] (y2, x2 exclusive).
        split_is_test: SPD's test labels (CAMERA val, REAL test) hold ``class_ids`` as an array,
            its train labels as a list; all other fields are the same here.
        mug_meta: model id -> [T0 (3,), s0] for every mug (``obj_models/mug_meta.pkl``).

    Returns:
        dict with SPD's keys and dtypes: ``class_ids`` (list[int] or int64 array), ``bboxes``
        (K, 4) int32, ``scales`` (K,) float32, ``rotations`` (K, 3, 3) float32, ``translations``
        (K, 3) float32, ``instance_ids`` list[int], ``model_list`` list[str], and in every split
        ``size`` (K, 3) float64 NOCS units (2 max|model| per axis), ``poses`` (K, 4, 4) float32 sRT
        and ``handle_visibility`` (K,) int64. Mugs are re-labelled as SPD: t <- t - s R T0,
        s <- s / s0, size of the body-centred model s0 (c + T0): s0 (nocs_size + 2 |T0|).
    """
    rows = sorted((i for i in instances if int(i["class_id"]) != categories.BACKGROUND_ID),
                  key=lambda i: int(i["instance_id"]))
    class_ids, inst_ids, models, bboxes = [], [], [], []
    scales, rots, trans, sizes, poses, handles = [], [], [], [], [], []
    for inst in rows:
        inst_id, cls, model = int(inst["instance_id"]), int(inst["class_id"]), str(inst["model_id"])
        categories.get(cls)
        R = np.asarray(inst["R"], dtype=np.float64)
        t = np.asarray(inst["t"], dtype=np.float64).reshape(3)
        s = float(inst["scale"])
        size = np.asarray(inst["nocs_size"], dtype=np.float64).reshape(3)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ValueError(f"instance {inst_id}: R must be a (3, 3) rotation matrix")
        if not s > 0:
            raise ValueError(f"instance {inst_id}: scale must be positive, got {s}")
        bbox = np.asarray(inst["bbox"], dtype=np.int64).reshape(4)
        if not (bbox[2] > bbox[0] and bbox[3] > bbox[1]):
            raise ValueError(f"instance {inst_id}: bbox {bbox.tolist()} is not [y1, x1, y2, x2] "
                             "with y2 > y1, x2 > x1")
        if cls == MUG_CLASS_ID:
            if mug_meta is None or model not in mug_meta:
                raise ValueError(f"instance {inst_id}: mug model {model!r} has no mug_meta entry")
            T0 = np.asarray(mug_meta[model][0], dtype=np.float64).reshape(3)
            s0 = float(mug_meta[model][1])
            t = t - s * R @ T0
            s = s / s0
            size = s0 * (size + 2.0 * np.abs(T0))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = s * R, t
        class_ids.append(cls)
        inst_ids.append(inst_id)
        models.append(model)
        bboxes.append(bbox)
        scales.append(s)
        rots.append(R)
        trans.append(t)
        sizes.append(size)
        poses.append(pose)
        handles.append(1 if inst["handle_visible"] else 0)
    k = len(rows)
    return {
        "class_ids": np.array(class_ids, dtype=np.int64) if split_is_test else class_ids,
        "bboxes": np.array(bboxes, dtype=np.int32).reshape(k, 4),
        "scales": np.array(scales, dtype=np.float32).reshape(k),
        "rotations": np.array(rots, dtype=np.float32).reshape(k, 3, 3),
        "translations": np.array(trans, dtype=np.float32).reshape(k, 3),
        "instance_ids": inst_ids,
        "model_list": models,
        "size": np.array(sizes, dtype=np.float64).reshape(k, 3),
        "poses": np.array(poses, dtype=np.float32).reshape(k, 4, 4),
        "handle_visibility": np.array(handles, dtype=np.int64),
    }


def mask_bbox(mask: np.ndarray, instance_id: int) -> np.ndarray:
    """SPD's 2D box of ``mask == instance_id``: int32 [y1, x1, y2, x2], y2 and x2 exclusive."""
    inst = np.asarray(mask) == instance_id
    cols = np.nonzero(inst.any(axis=0))[0]
    rows = np.nonzero(inst.any(axis=1))[0]
    if cols.size == 0:
        raise ValueError(f"instance {instance_id} has no pixel in the mask")
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int32)


def visible_instances(mask: np.ndarray, depth_mm: np.ndarray, min_pixels: int = MIN_LABEL_PIXELS):
    """Instance ids with at least ``min_pixels`` mask pixels with depth > 0 (SPD's label rule)."""
    mask = np.asarray(mask)
    ids, counts = np.unique(mask[(mask != BACKGROUND) & (np.asarray(depth_mm) > 0)],
                            return_counts=True)
    return [int(i) for i, c in zip(ids, counts) if c >= min_pixels]


# ----------------------------------------------------------------------------- one frame

@dataclass
class FrameRecord:
    """Everything written for one frame.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth_mm: (H, W) uint16 sensor (noisy) depth, mm; 0 = no measurement.
        depth_clean_mm: (H, W) uint16 noise-free depth, mm.
        mask: (H, W) uint8 instance ids, 255 background.
        nocs: (H, W, 3) float bbox-centred NOCS c in [-0.5, 0.5]; ``nocs_valid`` (H, W) bool where
            defined (inside an instance's mask).
        meta: one MetaLine per instance, distractors included, ids 1..K.
        label: SPD label dict (:func:`build_label`).
    """

    color: np.ndarray
    depth_mm: np.ndarray
    depth_clean_mm: np.ndarray
    mask: np.ndarray
    nocs: np.ndarray
    nocs_valid: np.ndarray
    meta: list[MetaLine]
    label: dict


def frame_prefix(scene_dir: PathLike, frame_index: int) -> Path:
    """``{scene_dir}/{frame:04d}``: the path every file of the frame starts with."""
    return Path(scene_dir) / f"{int(frame_index):04d}"


def _check_frame_index(frame_index: int) -> int:
    # the NOCS loader reads FRAMES_PER_SCENE frames a scene
    return check_integer(frame_index, "frame_index", 0, FRAMES_PER_SCENE - 1)


def _check_record(rec: FrameRecord, where: str) -> list[MetaLine]:
    """Validate a frame against the loaders' assumptions; return the sorted meta lines."""
    mask = np.asarray(rec.mask)
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise ValueError(f"{where}: mask must be (H, W) uint8, got {mask.dtype} {mask.shape}")
    hw = mask.shape
    color = np.asarray(rec.color)
    if color.shape != hw + (3,) or color.dtype != np.uint8:
        raise ValueError(f"{where}: color must be {hw + (3,)} uint8, got {color.dtype} {color.shape}")
    for name in ("depth_mm", "depth_clean_mm"):
        d = np.asarray(getattr(rec, name))
        if d.shape != hw or d.dtype != np.uint16:
            raise ValueError(f"{where}: {name} must be {hw} uint16, got {d.dtype} {d.shape}")
    if np.asarray(rec.nocs).shape != hw + (3,) or np.asarray(rec.nocs_valid).shape != hw:
        raise ValueError(f"{where}: nocs must be {hw + (3,)} and nocs_valid {hw}")
    meta = _check_meta(list(rec.meta), where)
    ids = set(int(v) for v in np.unique(mask)) - {BACKGROUND}
    if BACKGROUND not in mask:
        raise ValueError(f"{where}: mask has no background (255) pixel; the NOCS loader asserts one")
    if len(ids) > MAX_INSTANCES:
        raise ValueError(f"{where}: mask has {len(ids)} instance ids, at most {MAX_INSTANCES}")
    unknown = sorted(ids - {m.instance_id for m in meta})
    if unknown:
        raise ValueError(f"{where}: mask ids {unknown} have no meta line")
    if np.any(np.asarray(rec.nocs_valid, dtype=bool) & (mask == BACKGROUND)):
        raise ValueError(f"{where}: nocs_valid is set on background pixels")
    label = rec.label
    by_id = {m.instance_id: m for m in meta}
    depth = np.asarray(rec.depth_mm)
    for k, inst_id in enumerate(label["instance_ids"]):
        m = by_id.get(int(inst_id))
        if m is None or m.class_id != int(label["class_ids"][k]) or m.model_id != label["model_list"][k]:
            raise ValueError(f"{where}: label instance {inst_id} does not match its meta line {m}")
        if m.class_id == categories.BACKGROUND_ID:
            raise ValueError(f"{where}: label holds distractor instance {inst_id} (SPD leaves them out)")
        box = mask_bbox(mask, int(inst_id))
        if not np.array_equal(box, np.asarray(label["bboxes"][k])):
            raise ValueError(f"{where}: label bbox of instance {inst_id} is "
                             f"{np.asarray(label['bboxes'][k]).tolist()}, its mask gives {box.tolist()}")
        n_valid = int(np.count_nonzero((mask == int(inst_id)) & (depth > 0)))
        if n_valid < MIN_LABEL_PIXELS:
            raise ValueError(f"{where}: label instance {inst_id} has {n_valid} mask pixels with "
                             f"depth, SPD labels need >= {MIN_LABEL_PIXELS} (see visible_instances)")
    return meta


def write_frame(scene_dir: PathLike, frame_index: int, record: FrameRecord) -> None:
    """Write all files of one frame so that the frame is complete or absent.

    Every file is first written under a hidden temporary name, then renamed into place with the
    meta file last; an existing meta file is removed first, so an interrupted overwrite reads as
    incomplete too. :func:`frame_complete` tests for the whole frame, :func:`remove_partial_frames`
    cleans up after a kill. ``ValueError`` if the frame breaks a loader limit (frame index >= 10,
    more than 18 instances, no background pixel, meta ids not 1..K, label / mask mismatch).
    """
    frame_index = _check_frame_index(frame_index)
    prefix = frame_prefix(scene_dir, frame_index)
    meta = _check_record(record, str(prefix))
    payload = {
        "color.png": _encode_png(np.ascontiguousarray(np.asarray(record.color)[:, :, ::-1]), prefix),
        "depth.png": _encode_png(np.asarray(record.depth_mm), prefix),
        "depth_clean.png": _encode_png(np.asarray(record.depth_clean_mm), prefix),
        "mask.png": _encode_png(np.asarray(record.mask), prefix),
        "coord.png": _encode_png(encode_coord(record.nocs, record.nocs_valid), prefix),
        "label.pkl": dumps_pickle(dict(record.label)),
        "meta.txt": "".join(m.to_line() for m in meta).encode(),
    }
    temps: dict[str, Path] = {}
    try:
        for suffix in FRAME_SUFFIXES:
            temps[suffix] = write_temp(Path(f"{prefix}_{suffix}"), lambda f, b=payload[suffix]: f.write(b))
        Path(f"{prefix}_meta.txt").unlink(missing_ok=True)
        for suffix in FRAME_SUFFIXES:
            os.replace(temps.pop(suffix), f"{prefix}_{suffix}")
    finally:
        for tmp in temps.values():
            tmp.unlink(missing_ok=True)


def _complete(prefix: Path) -> bool:
    return all(Path(f"{prefix}_{s}").is_file() for s in FRAME_SUFFIXES)


def frame_complete(scene_dir: PathLike, frame_index: int) -> bool:
    """Whether every file of :data:`FRAME_SUFFIXES` of the frame exists."""
    return _complete(frame_prefix(scene_dir, _check_frame_index(frame_index)))


def remove_partial_frames(scene_dir: PathLike) -> list[int]:
    """Delete the files of incomplete frames and stray temporary files in ``scene_dir``.

    Returns:
        sorted frame indices whose (partial) files were removed.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        return []
    files: dict[int, list[Path]] = {}
    removed = set()
    for p in scene_dir.iterdir():
        if m := _FRAME_TMP.match(p.name):
            p.unlink(missing_ok=True)
            removed.add(int(m.group(1)))
        elif (m := _FRAME_FILE.match(p.name)) and m.group(2) in FRAME_SUFFIXES:
            files.setdefault(int(m.group(1)), []).append(p)
    for idx, paths in files.items():
        if not _complete(frame_prefix(scene_dir, idx)):
            for p in paths:
                p.unlink(missing_ok=True)
            removed.add(idx)
        else:
            removed.discard(idx)
    return sorted(removed)


# ----------------------------------------------------------------------------- dataset level

def write_model(root: PathLike, subset: str, synset: str, model_id: str, mesh_nocs, texture=None) -> Path:
    """Write ``obj_models/{subset}/{synset}/{model_id}/model.obj`` and ``bbox.txt``, and with a
    ``texture`` also ``model.mtl`` and ``texture.png``, as CAMERA's textured models are.

    Args:
        root: dataset root (the folder holding ``obj_models``).
        mesh_nocs: NOCS-frame mesh (``.vertices`` (V, 3), ``.faces`` (F, 3)), bbox-centred,
            box diagonal 1.
        texture: None, or a :class:`simdata.shapes.textures.Texture` of the mesh (``image``, per
            corner ``uv`` (F, 3, 2), ``materials`` per part, ``face_parts`` (F,)).

    The OBJ is stored z-flipped, as CAMERA's synthetic models are (SPD multiplies them by
    [1, 1, -1] on loading), with the winding reversed so the normals still point outwards.
    A textured OBJ names ``model.mtl`` (``mtllib``), has one ``vt`` per distinct corner UV and
    faces ``f v/vt``, and switches material per part (``usemtl part{k}``: ``map_Kd texture.png``
    with the part's metallic ``Pm`` and roughness ``Pr``). ``bbox.txt`` holds the max corner then
    the min corner of the stored vertices (the NOCS loader takes ``bbox[0] - bbox[1]`` as the
    extents). Returns the model folder.
    """
    for name, tok in (("subset", subset), ("synset", synset), ("model_id", model_id)):
        if not tok or re.search(r"[\s/\\]", tok):
            raise ValueError(f"{name} {tok!r} must be a non-empty name without whitespace or slashes")
    v = np.asarray(mesh_nocs.vertices, dtype=np.float64)
    f = np.asarray(mesh_nocs.faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"model {model_id}: mesh must have (V, 3) vertices and (F, 3) faces")
    lo, hi = v.min(axis=0), v.max(axis=0)
    if not np.all(np.isfinite(v)) or np.abs(hi + lo).max() > 1e-4 \
            or abs(np.linalg.norm(hi - lo) - 1.0) > 1e-4:
        raise ValueError(f"model {model_id}: mesh must be bbox-centred with box diagonal 1 (NOCS), "
                         f"got box [{lo.tolist()}, {hi.tolist()}]")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"model {model_id}: face indices out of range")
    if texture is not None and np.shape(texture.uv) != (len(f), 3, 2):
        raise ValueError(f"model {model_id}: texture UVs must be (F, 3, 2) for {len(f)} faces, "
                         f"got {np.shape(texture.uv)}")
    stored = v * np.array([1.0, 1.0, -1.0])
    folder = Path(root) / "obj_models" / subset / synset / model_id
    obj = io.StringIO()
    obj.write(f"# {model_id}: NOCS frame with z flipped (CAMERA obj_models convention)\n")
    if texture is not None:
        obj.write("mtllib model.mtl\n")
    # SPD's load_obj splits 'v ' lines on single spaces and treats every line starting 'f' as a face.
    obj.write(("v %.6f %.6f %.6f\n" * len(stored)) % tuple(stored.ravel()))
    if texture is None:
        obj.write(("f %d %d %d\n" * len(f)) % tuple((f[:, ::-1] + 1).ravel().tolist()))
    else:
        uv = np.asarray(texture.uv, dtype=np.float64)[:, ::-1].reshape(-1, 2)  # reversed winding
        uv_unique, uv_index = np.unique(np.round(uv, 6), axis=0, return_inverse=True)
        uv_index = uv_index.reshape(-1, 3) + 1
        obj.write(("vt %.6f %.6f\n" * len(uv_unique)) % tuple(uv_unique.ravel()))
        parts = np.asarray(texture.face_parts, dtype=np.int64)
        corners = np.stack([f[:, ::-1] + 1, uv_index], axis=-1).reshape(len(f), 6)
        starts = np.flatnonzero(np.diff(parts, prepend=-1))  # a usemtl where the part changes
        for a, b in zip(starts, list(starts[1:]) + [len(f)]):
            obj.write(f"usemtl part{parts[a]}\n")
            obj.write(("f %d/%d %d/%d %d/%d\n" * (b - a)) % tuple(corners[a:b].ravel().tolist()))
        mtl = io.StringIO()
        for k in sorted(set(parts.tolist())):
            metallic, roughness = texture.materials[k] if k < len(texture.materials) else (0.0, 0.5)
            mtl.write(f"newmtl part{k}\nKa 1.000000 1.000000 1.000000\nKd 1.000000 1.000000 1.000000\n"
                      f"Ks 0.500000 0.500000 0.500000\nNs {max(1.0, 1000.0 * (1 - roughness) ** 2):.6f}\n"
                      f"Pm {metallic:.6f}\nPr {roughness:.6f}\nd 1.000000\nillum 2\nmap_Kd texture.png\n\n")
        atomic_write_bytes(folder / "texture.png", _encode_png(
            np.ascontiguousarray(np.asarray(texture.image)[:, :, ::-1]), folder / "texture"))
        atomic_write_bytes(folder / "model.mtl", mtl.getvalue().encode())
    atomic_write_bytes(folder / "model.obj", obj.getvalue().encode())
    box = np.stack([stored.max(axis=0), stored.min(axis=0)])
    atomic_write_bytes(folder / "bbox.txt",
                       "".join(" ".join(f"{x:.6f}" for x in row) + "\n" for row in box).encode())
    return folder


def model_written(root: PathLike, subset: str, synset: str, model_id: str) -> bool:
    """Whether :func:`write_model` completed this model (it writes ``bbox.txt`` last)."""
    return (Path(root) / "obj_models" / subset / synset / model_id / "bbox.txt").is_file()


def write_model_points(path: PathLike, models: Mapping[str, np.ndarray]) -> None:
    """Write an SPD model-points pickle (``obj_models/camera_train.pkl`` style).

    ``models``: model id -> (N, 3) points in NOCS scale (SPD: 1024 points; mugs body-centred,
    s0 (c + T0)). Stored as float64, as SPD's sampler produces them.
    """
    out = {}
    for key, pts in models.items():
        pts = np.asarray(pts, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"{path}: points of model {key!r} must be finite (N, 3), got {pts.shape}")
        out[str(key)] = pts
    write_pickle(path, out)


def read_model_points(path: PathLike) -> dict[str, np.ndarray]:
    """Read an SPD model-points pickle: model id -> (N, 3) array."""
    models = read_pickle(path)
    if not isinstance(models, dict):
        raise ValueError(f"{path}: expected a dict of model id -> (N, 3) points, "
                         f"got {type(models).__name__}")
    for key, pts in models.items():
        try:
            arr = np.asarray(pts)
        except (TypeError, ValueError):  # ragged lists
            arr = None
        if arr is None or arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != 3 \
                or not np.isfinite(arr).all():
            got = f"{arr.dtype} array of shape {arr.shape}" if arr is not None else type(pts).__name__
            raise ValueError(f"{path}: points of model {key!r} must be finite (N, 3) numbers, got {got}")
    return models


def read_mug_meta(path: PathLike) -> dict[str, list]:
    """Read ``mug_meta.pkl``: model id -> [T0 (3,), s0]."""
    meta = read_pickle(path)
    if not isinstance(meta, dict) or any(len(v) != 2 for v in meta.values()):
        raise ValueError(f"{path}: expected a dict of model id -> [T0 (3,), s0]")
    return meta


def write_mug_meta(path: PathLike, mug_meta: Mapping[str, Sequence]) -> None:
    """Merge model id -> [T0 (3,), s0] into ``mug_meta.pkl`` (created if absent).

    Entries are stored as SPD's: [float64 (3,) array, float64]. Not safe against two processes
    merging at once: call it from one process.
    """
    path = Path(path)
    merged = read_mug_meta(path) if path.exists() else {}
    for key, value in mug_meta.items():
        T0 = np.asarray(value[0], dtype=np.float64).reshape(3)
        s0 = np.float64(value[1])
        if not (np.all(np.isfinite(T0)) and s0 > 0):
            raise ValueError(f"{path}: mug {key!r} needs a finite T0 (3,) and s0 > 0, got {value!r}")
        merged[str(key)] = [T0, s0]
    write_pickle(path, merged)


def frame_entry(split: str, scene: int, frame_index: int) -> str:
    """A list-file entry, e.g. ``train/00000/0000``."""
    return f"{split}/{int(scene):05d}/{_check_frame_index(frame_index):04d}"


def write_list(path: PathLike, entries: Iterable[str]) -> None:
    """Write a list file (``CAMERA/train_list.txt``): one frame path a line, newline-terminated."""
    entries = list(entries)
    for e in entries:
        if not e or re.search(r"\s", e):
            raise ValueError(f"{path}: list entry {e!r} is empty or contains whitespace")
    atomic_write_bytes(path, "".join(f"{e}\n" for e in entries).encode())


def read_list(path: PathLike) -> list[str]:
    """Read a list file: the non-empty lines, stripped. An entry names a frame below the list's
    folder (``train/00000/0000``): an absolute one or one with a ``..`` part, which would lead a
    reader out of the dataset root, is refused with a ValueError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: list file not found")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: unreadable list file ({e})") from None
    entries = []
    for number, line in enumerate(lines, 1):
        entry = line.strip()
        if not entry:
            continue
        if entry.startswith(("/", "\\")) or ".." in entry.replace("\\", "/").split("/") or "\x00" in entry:
            raise ValueError(f"{path}: line {number}: entry {entry!r} leads out of the dataset root "
                             "(an absolute path or a '..' part)")
        entries.append(entry)
    return entries
