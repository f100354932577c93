"""Episodes in and out of the NOCS file layout: any pose estimator, live or offline.

Live: :func:`load_estimator` imports ``MODULE:NAME``, a callable

    f(rgb, depth_m, K, mask, category) -> {"R": (3, 3), "t_m": (3,), "size_m": (3,)}

``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) float32 metres (0 = no depth), ``K`` (3, 3), ``mask``
(H, W) bool of the target, ``category`` one of ``simdata.categories.NAMES``; the answer in the
OpenCV camera frame (x right, y down, z forward), object -> camera: ``t_m`` the centre of the
object's box and ``size_m`` its extents along the object's NOCS axes (y up), mugs in SPD's
body-centred frame — what :meth:`ssp_pose.Predictor.predict` returns and ``scripts/predict.py``
writes into ``poses.json``.

Offline: :func:`export_episode` writes an episode's observation as one NOCS frame,
``DIR/<category>_<seed:06d>/0000_{color.png, depth.png, mask.png, meta.txt}`` (simdata.nocs_io's
formats: mask 255 = background, the others their instance ids) with ``intrinsics.json``
({"fx", "fy", "cx", "cy"}, what ``scripts/predict.py --intrinsics`` reads) and ``episode.json``
(category, seed, the target's instance id and class, the camera pose). :func:`read_episode_pose`
reads the target's pose back from ``POSES/<category>_<seed:06d>/``: ``poses.json`` as
``scripts/predict.py`` writes it (the instance whose ``instance_id`` is the target's), else a
NOCS / SPD results pickle (``poses.pkl`` or the folder's one ``*.pkl``; the detection of the
target's class whose box overlaps the target's mask most), read with the restricted unpickler.
"""
from __future__ import annotations

import importlib
import json
from pathlib import Path

import cv2
import numpy as np

from simdata import categories, nocs_io
from simdata.utils.atomic import atomic_write_bytes, atomic_write_json

#: The answer keys of an estimator.
ESTIMATE_KEYS = ("R", "t_m", "size_m")


def episode_name(category: str, seed: int) -> str:
    """The folder name of an episode in an export or a poses folder."""
    return f"{category}_{int(seed):06d}"


def load_estimator(spec: str):
    """The callable ``NAME`` of module ``MODULE`` from ``"MODULE:NAME"``; ValueError naming what is wrong."""
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ValueError(f"--estimator must be MODULE:NAME, got {spec!r}")
    module_name, name = spec.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"--estimator {spec}: cannot import {module_name} ({e})") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"--estimator {spec}: {module_name} has no callable {name!r}")
    return fn


def check_estimate(answer, where: str = "estimator") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R (3, 3), t_m (3,), size_m (3,)) float64 of an estimator's answer; ValueError if it is not a
    dict with those keys, shapes, finite values, a rotation (orthonormal, det +1 within 1e-3) and a
    positive size."""
    if not isinstance(answer, dict) or not all(k in answer for k in ESTIMATE_KEYS):
        got = sorted(answer) if isinstance(answer, dict) else type(answer).__name__
        raise ValueError(f"{where}: expected a dict with keys {list(ESTIMATE_KEYS)}, got {got}")
    out = []
    for key, shape in zip(ESTIMATE_KEYS, ((3, 3), (3,), (3,))):
        try:
            v = np.asarray(answer[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {key} is not numeric") from None
        if v.shape != shape:
            raise ValueError(f"{where}: {key} must have shape {shape}, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{where}: {key} is not finite")
        out.append(v)
    R, t, size = out
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: R is not a rotation (orthonormal, det +1)")
    if np.any(size <= 0):
        raise ValueError(f"{where}: size_m must be positive, got {size.tolist()}")
    return R, t, size


# ---- export -----------------------------------------------------------------------------------

def export_episode(folder, category: str, seed: int, obs: dict, info: dict) -> Path:
    """Write the observation of an episode's reset as one NOCS frame (module docstring); returns
    the episode's folder."""
    d = Path(folder) / episode_name(category, seed)
    d.mkdir(parents=True, exist_ok=True)
    instance = np.asarray(obs["mask"])
    mask = np.full(instance.shape, nocs_io.BACKGROUND, dtype=np.uint8)
    mask[instance > 0] = instance[instance > 0]
    meta = []
    for o in sorted(info["objects"], key=lambda o: o["instance_id"]):
        synset = categories.get(o["class_id"]).synset if o["class_id"] else "distractor"
        meta.append(nocs_io.MetaLine(int(o["instance_id"]), int(o["class_id"]), synset, f"inst{o['instance_id']}"))
    prefix = nocs_io.frame_prefix(d, 0)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(np.asarray(obs["rgb"])[:, :, ::-1]))
    if not ok:
        raise ValueError(f"{prefix}_color.png: could not encode")
    atomic_write_bytes(Path(f"{prefix}_color.png"), png.tobytes())
    nocs_io.write_depth(f"{prefix}_depth.png", np.asarray(obs["depth_mm"], dtype=np.uint16))
    nocs_io.write_mask(f"{prefix}_mask.png", mask)
    K = np.asarray(obs["K"], dtype=np.float64)
    atomic_write_json(d / "intrinsics.json", {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
    atomic_write_json(d / "episode.json", {
        "category": category, "seed": int(seed), "target_instance_id": int(obs["target_id"]),
        "target_class_id": int(obs["target_class_id"]), "frame": "0000",
        "camera_pose": np.asarray(obs["camera_pose"]).tolist()}, indent=1)
    nocs_io.write_meta(f"{prefix}_meta.txt", meta)  # last: a folder with its meta is complete
    return d


# ---- replay -----------------------------------------------------------------------------------

def _bbox_iou(a, b) -> float:
    """IoU of two [y1, x1, y2, x2] boxes (exclusive ends)."""
    y1, x1 = max(a[0], b[0]), max(a[1], b[1])
    y2, x2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0, y2 - y1) * max(0, x2 - x1)
    area = lambda r: max(0, r[2] - r[0]) * max(0, r[3] - r[1])  # noqa: E731
    union = area(a) + area(b) - inter
    return inter / union if union > 0 else 0.0


def _from_poses_json(path: Path, target_id: int) -> dict:
    try:
        doc = json.loads(path.read_text())
        instances = doc["instances"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a poses.json ({type(e).__name__}: {e})") from None
    for rec in instances:
        if int(rec.get("instance_id", -1)) == target_id:
            if not rec.get("valid", True) or rec.get("R") is None:
                raise ValueError(f"{path}: instance {target_id} has no valid pose")
            return {k: rec[k] for k in ESTIMATE_KEYS}
    raise ValueError(f"{path}: no instance {target_id} (the target)")


def _from_results_pickle(path: Path, class_id: int, target_mask: np.ndarray) -> dict:
    res = nocs_io.read_pickle(path)
    try:
        ids = np.asarray(res["pred_class_ids"]).reshape(-1)
        RTs = np.asarray(res["pred_RTs"], dtype=np.float64).reshape(-1, 4, 4)
        scales = np.asarray(res["pred_scales"], dtype=np.float64).reshape(-1, 3)
        boxes = np.asarray(res["pred_bboxes"]).reshape(-1, 4)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a NOCS / SPD results pickle ({type(e).__name__}: {e})") from None
    target_box = nocs_io.mask_bbox(target_mask.astype(np.uint8), 1)
    ious = [(_bbox_iou(boxes[i], target_box), i) for i in range(len(ids)) if int(ids[i]) == class_id]
    best = max(ious, default=(0.0, -1))
    if best[0] <= 0:
        raise ValueError(f"{path}: no detection of class {class_id} overlaps the target")
    i = best[1]
    # SPD's convention: pred_RTs = [[s R, t], [0, 1]], the metric box is pred_scales scaled by s
    s = float(np.cbrt(np.linalg.det(RTs[i, :3, :3])))
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"{path}: detection {i} has a degenerate pred_RTs")
    return {"R": RTs[i, :3, :3] / s, "t_m": RTs[i, :3, 3], "size_m": scales[i] * s}


def read_episode_pose(poses_dir, category: str, seed: int, target_id: int, class_id: int,
                      target_mask: np.ndarray) -> dict:
    """The target's estimate ``{"R", "t_m", "size_m"}`` (camera frame) for one episode from
    ``poses_dir`` (module docstring); ValueError naming the file when there is none."""
    d = Path(poses_dir) / episode_name(category, seed)
    if (d / "poses.json").is_file():
        return _from_poses_json(d / "poses.json", int(target_id))
    pickles = [d / "poses.pkl"] if (d / "poses.pkl").is_file() else sorted(d.glob("*.pkl"))
    if len(pickles) == 1:
        return _from_results_pickle(pickles[0], int(class_id), np.asarray(target_mask, dtype=bool))
    if len(pickles) > 1:
        raise ValueError(f"{d}: {len(pickles)} result pickles and no poses.pkl; expected one")
    raise ValueError(f"{d}: no poses.json or results pickle")
