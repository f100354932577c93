"""Torch dataset over NOCS-layout data: our generated scenes and the public CAMERA25 / REAL275.

One sample is one object instance of one frame (:class:`Sample`, the contract between this module,
the network and the losses): observed points back-projected from the (optionally perturbed)
instance mask, their NOCS targets in SPD's convention, inlier labels, the ground-truth pose and
size, the symmetry type, the category prior and the instance's model points. Frames and formats:
docs/CONVENTIONS.md.

Expected root layout (SPD's prepared data, which our generator writes too)::

    ROOT/{source}/{split}_list.txt             lines like train/00000/0000
    ROOT/{source}/{split}/{scene}/{frame}_{color,depth,mask,coord}.png, _meta.txt, _label.pkl
    ROOT/obj_models/{camera|real}_{split}.pkl  model id -> (1024, 3) points
    ROOT/obj_models/mug_meta.pkl               model id -> [T0, s0] (needed when mugs occur)
    ROOT/meta.json                             optional; "intrinsics" overrides the defaults

Differences from SPD's reader (data/pose_dataset.py), by design: every instance of a frame is a
sample (SPD draws one at random per frame); points come from the whole mask, not from a square
crop of it; symmetric categories keep their ground-truth rotation (SPD maps bottle, bowl and can
to a canonical rotation about y: losses here use ``sym_type`` instead); sampling with
replacement when too few points (SPD wrap-pads).
"""
from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from torch.utils.data import ConcatDataset, Dataset, Sampler, default_collate

from simdata import categories
from simdata import nocs_io
from simdata.camera import CAMERA25_K, REAL275_K, check_intrinsics, observed_pixels, sample_points
from simdata.utils.checks import check_number

SOURCES = ("CAMERA", "Real")
SPLITS = ("train", "val", "test")
#: Which depth image a sample reads (see :class:`PoseDataset`).
DEPTH_MODES = ("noisy", "clean", "mixed")
#: Pixels around an instance's box that the mask perturbation / morphology may reach.
_MIN_CROP_MARGIN_PX = 8


@dataclass(frozen=True)
class AugmentConfig:
    """Geometric augmentation of one sample (GPV-Pose / RBP-Pose's ``data_augment``); each part
    can be switched off, and each is applied with probability ``prob`` (GPV/RBP: 0.3).

    box_cage: bowls and mugs only (``cage_categories``; GPV's ``defor_3D_bc``): x and z of the
        object frame scaled by a factor that runs linearly from ``cage_range``-drawn ``f_bottom``
        at the bottom of the model to ``f_top`` at its top, so the walls lean in or out.
    box_scaling: per-axis factors in ``scale_range`` in the object frame about t (GPV's
        ``defor_3D_bb``); x and z share one factor (their mean) when the sample is rotationally
        symmetric, so a can stays round and the candidate rotations of Eq. 8 stay valid.
    translation: a shift of up to ``translation_m`` per axis of the points and t.
    rotation: a random rotation of up to ``rotation_deg`` (random axis) about the *camera origin*
        (GPV's ``defor_3D_rt``): points, R and t all turn (R <- dR R, t <- dR t), so the side of
        the object the points show stays the side that faces the camera.
    jitter: Gaussian point noise (std ``jitter_std_m``, clipped at ``jitter_clip_m``).
    mask_morph: with probability ``mask_morph_prob`` erode or dilate the observed mask by
        1..``mask_morph_max_px`` pixels before sampling.

    After the box cage and box scaling, NOCS targets, model points, scale and size follow so that
    ``p = s R c + t`` still holds and the NOCS size keeps its norm (box diagonal 1; a mug's s0).
    """

    prob: float = 0.3
    box_cage: bool = True
    cage_range: tuple[float, float] = (0.8, 1.2)
    cage_categories: tuple[str, ...] = ("bowl", "mug")
    box_scaling: bool = True
    scale_range: tuple[float, float] = (0.8, 1.2)
    translation: bool = True
    translation_m: float = 0.02
    rotation: bool = True
    rotation_deg: float = 15.0
    jitter: bool = True
    jitter_std_m: float = 0.001
    jitter_clip_m: float = 0.005
    mask_morph: bool = True
    mask_morph_prob: float = 0.5
    mask_morph_max_px: int = 3

    def __post_init__(self):
        for name in ("scale_range", "cage_range"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise ValueError(f"AugmentConfig.{name} must satisfy 0 < lo <= hi, got {getattr(self, name)}")
        for name in ("rotation_deg", "translation_m", "jitter_std_m", "jitter_clip_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"AugmentConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("prob", "mask_morph_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.mask_morph_max_px < 1:
            raise ValueError("AugmentConfig.mask_morph_max_px must be >= 1")
        unknown = set(self.cage_categories) - set(categories.NAMES)
        if unknown:
            raise ValueError(f"AugmentConfig.cage_categories: unknown categories {sorted(unknown)}")


class Sample(TypedDict):
    """One training sample, as :meth:`PoseDataset.__getitem__` returns it (``collate`` stacks B of
    them: a leading batch axis on every array, ``frame`` a list). N = ``n_points``, M = prior
    points, P = model points (1024). Camera frame: OpenCV, metres. NOCS: the instance's box
    diagonal 1, centred on the box; mugs body-centred as SPD (``s0 (c + T0)``). Every inlier obeys
    ``points ~ scale * nocs @ R.T + t``.

    * ``points`` (N, 3) float32 m: observed points, camera frame.
    * ``nocs`` (N, 3) float32: NOCS target per point (0 where ``nocs_valid`` is False).
    * ``nocs_valid`` (N,) bool: the point lies on the instance and has a NOCS value.
    * ``inlier`` (N,) float32 {0, 1}: ``nocs_valid`` and within ``lambda_pt`` of s R c + t (Eq. 4).
    * ``R`` (3, 3) float32: rotation, object (NOCS) -> camera, det +1.
    * ``t`` (3,) float32 m: translation (box centre; mugs: body centre).
    * ``scale`` () float32 m: metric length of one NOCS unit (the box diagonal; mugs: SPD's).
    * ``size`` (3,) float32 m: metric box extents = ``scale * nocs_size``.
    * ``nocs_size`` (3,) float32: box extents in NOCS units (norm 1; mugs: s0).
    * ``class_id`` () int64 1..6; ``category`` () int64 0..5 (= class_id - 1).
    * ``sym_type`` () int64: index into ``categories.SYMMETRY_TYPES`` of this frame's symmetry
      (mugs: rotational when the handle is hidden).
    * ``handle_visible`` () bool: the mug's handle is visible (True for other classes).
    * ``prior`` (M, 3) float32: the category's shape prior (NOCS units).
    * ``model`` (P, 3) float32: the instance's model points (NOCS units, as ``nocs``).
    * ``mean_size`` (3,) float32 m: the category's mean size.
    * ``instance_id`` () int64: the instance's id in the frame's mask.
    * ``frame`` str: ``"{source}/{split}/{scene}/{frame}"``.
    """

    points: np.ndarray
    nocs: np.ndarray
    nocs_valid: np.ndarray
    inlier: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scale: np.ndarray
    size: np.ndarray
    nocs_size: np.ndarray
    class_id: np.ndarray
    category: np.ndarray
    sym_type: np.ndarray
    handle_visible: np.ndarray
    prior: np.ndarray
    model: np.ndarray
    mean_size: np.ndarray
    instance_id: np.ndarray
    frame: str


def load_intrinsics(root: Path, source: str, intrinsics) -> np.ndarray:
    """Explicit argument > ROOT/meta.json "intrinsics" (3x3 or {fx, fy, cx, cy}) > per-source default."""
    if intrinsics is not None:
        return check_intrinsics(intrinsics, "intrinsics")
    meta_path = root / "meta.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
        k = meta.get("intrinsics", meta.get("K")) if isinstance(meta, dict) else None
        if isinstance(k, dict):
            try:
                k = [[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]]
            except KeyError as e:
                raise ValueError(f"{meta_path}: intrinsics lack {e}") from None
        if k is not None:
            return check_intrinsics(k, f"{meta_path} intrinsics")
    return np.array(CAMERA25_K if source == "CAMERA" else REAL275_K)


def category_prior(prior: np.ndarray | None = None) -> np.ndarray:
    """``prior`` checked as (6, P, 3) float32; None = the shipped ``simdata.prior.load_prior()``."""
    if prior is None:
        from simdata.prior import load_prior
        prior = load_prior()
    prior = np.asarray(prior, dtype=np.float32)
    if prior.ndim != 3 or prior.shape[0] != categories.NUM_CATEGORIES or prior.shape[2] != 3:
        raise ValueError(f"prior must be (6, P, 3), got {prior.shape}")
    return prior


def _rotation_matrix(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(-max_deg, max_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


class PoseDataset(Dataset):
    """One object instance of one NOCS frame a sample.

    Args:
        root: dataset root (see the module docstring).
        source: ``"CAMERA"`` or ``"Real"``.
        split: ``"train"``, ``"val"`` or ``"test"`` (whichever list file exists).
        n_points: points a sample (drawn with replacement when the mask has fewer).
        lambda_pt: inlier threshold (m) on ||p - (s R c + t)||.
        min_points: instances with fewer GT-mask pixels with depth are skipped (counted in
            ``self.skipped``). Labels already guarantee SPD's 64, so only a larger value makes the
            index read every mask and depth image once.
        augment: an :class:`AugmentConfig`, or None for none.
        mask_mode: ``"gt"`` or ``"perturbed"`` (detector-like masks from ssp_pose.data.masks).
        mask_config: ``ssp_pose.data.masks.MaskPerturbConfig`` for ``"perturbed"`` (default config).
        intrinsics: (3, 3) K; default ROOT/meta.json, else CAMERA25 / REAL275 by source.
        prior: (6, 1024, 3) category priors; default ``simdata.prior.load_prior()``.
        seed: base seed; sample ``i`` of epoch ``e`` draws from ``default_rng([seed, e, i])``.
        depth: ``"noisy"`` (``_depth.png``, the sensor image; public data has only this),
            ``"clean"`` (``_depth_clean.png``, our generator's noise-free depth) or ``"mixed"``
            (each draw reads the clean image with probability ``clean_depth_prob``, the sensor
            image otherwise: an estimator that works on both; the choice has its own random
            stream, so the other draws of a sample are those of ``"noisy"``).
        clean_depth_prob: the clean share of ``"mixed"`` (ignored otherwise).

    Call :meth:`set_epoch` each epoch for new random draws (with DataLoader workers, use
    ``persistent_workers=False`` so the workers see it).
    """

    def __init__(self, root, source: str = "CAMERA", split: str = "train", n_points: int = 1024,
                 lambda_pt: float = 0.1, min_points: int = nocs_io.MIN_LABEL_PIXELS,
                 augment: AugmentConfig | None = None, mask_mode: str = "gt", mask_config=None,
                 intrinsics=None, prior: np.ndarray | None = None, seed: int = 0,
                 depth: str = "noisy", clean_depth_prob: float = 0.5):
        self.root = Path(root)
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if mask_mode not in ("gt", "perturbed"):
            raise ValueError(f"mask_mode must be 'gt' or 'perturbed', got {mask_mode!r}")
        if depth not in DEPTH_MODES:
            raise ValueError(f"depth must be one of {DEPTH_MODES}, got {depth!r}")
        clean_depth_prob = check_number(clean_depth_prob, "clean_depth_prob", 0.0, 1.0)
        if not n_points >= 1 or not lambda_pt > 0 or not min_points >= 1:
            raise ValueError(f"need n_points >= 1, lambda_pt > 0, min_points >= 1, got "
                             f"{n_points}, {lambda_pt}, {min_points}")
        if augment is not None and not isinstance(augment, AugmentConfig):
            raise ValueError(f"augment must be an AugmentConfig or None, got {type(augment).__name__}")
        self.source, self.split = source, split
        self.n_points, self.lambda_pt, self.min_points = int(n_points), float(lambda_pt), int(min_points)
        self.augment, self.mask_mode, self.seed, self.epoch = augment, mask_mode, int(seed), 0
        self.depth, self.clean_depth_prob = depth, float(clean_depth_prob)
        # The index counts pixels on the image every draw may read (the sensor's, for "mixed").
        self._depth_suffix = "_depth_clean.png" if depth == "clean" else "_depth.png"
        self.K = load_intrinsics(self.root, source, intrinsics)
        self._depth_encoded = not nocs_io.written_by_simdata(self.root)  # our roots: 16-bit depth only

        if mask_mode == "perturbed":
            from ssp_pose.data.masks import MaskPerturbConfig, perturb_mask
            self._perturb = perturb_mask
            self.mask_config = mask_config if mask_config is not None else MaskPerturbConfig()
            if not isinstance(self.mask_config, MaskPerturbConfig):
                raise ValueError(f"mask_config must be a MaskPerturbConfig, got "
                                 f"{type(self.mask_config).__name__}")
        else:
            self.mask_config = None
        self._margin = self._crop_margin()

        self.prior = category_prior(prior)

        list_path = self.root / source / f"{split}_list.txt"
        self.frames = [f"{source}/{entry}" for entry in nocs_io.read_list(list_path)]
        models_path = self.root / "obj_models" / f"{'camera' if source == 'CAMERA' else 'real'}_{split}.pkl"
        self.models = {k: np.asarray(v, dtype=np.float32)
                       for k, v in nocs_io.read_model_points(models_path).items()}
        mug_meta_path = self.root / "obj_models" / "mug_meta.pkl"
        self.mug_meta = nocs_io.read_mug_meta(mug_meta_path) if mug_meta_path.is_file() else {}
        # One row per sample, as flat arrays (not one dict per frame): a full CAMERA train index
        # is ~1.4 M instances, and DataLoader workers would otherwise copy millions of objects.
        self.model_ids = sorted(self.models)
        model_index = {m: i for i, m in enumerate(self.model_ids)}
        rows: dict[str, list] = {k: [] for k in ("frame", "instance_id", "class_id", "model", "bbox",
                                                  "R", "t", "scale", "nocs_size", "handle")}
        self.skipped = 0
        for f, rel in enumerate(self.frames):
            label_path = self.root / f"{rel}_label.pkl"
            label = nocs_io.read_label(label_path)
            counts = (self._valid_counts(f, label["instance_ids"])
                      if self.min_points > nocs_io.MIN_LABEL_PIXELS else None)
            for k, model_id in enumerate(label["model_list"]):
                if model_id not in self.models:
                    raise ValueError(f"{label_path}: model {model_id!r} is not in {models_path}")
                class_id = int(label["class_ids"][k])
                if class_id == nocs_io.MUG_CLASS_ID and model_id not in self.mug_meta:
                    raise ValueError(f"{label_path}: mug model {model_id!r} has no entry in "
                                     f"{mug_meta_path}")
                if counts is not None and counts[k] < self.min_points:
                    self.skipped += 1
                    continue
                rows["frame"].append(f)
                rows["instance_id"].append(int(label["instance_ids"][k]))
                rows["class_id"].append(class_id)
                rows["model"].append(model_index[model_id])
                rows["bbox"].append(np.asarray(label["bboxes"][k]).reshape(4))
                rows["R"].append(np.asarray(label["rotations"][k]).reshape(3, 3))
                rows["t"].append(np.asarray(label["translations"][k]).reshape(3))
                rows["scale"].append(float(np.asarray(label["scales"][k]).reshape(())))
                # Train labels of the public data have no size: taken from the model points then.
                rows["nocs_size"].append(np.asarray(label["size"][k]).reshape(3) if "size" in label
                                         else 2.0 * np.abs(self.models[model_id]).max(axis=0))
                # SPD's train labels have no handle_visibility; NOCS's evaluation defaults it to 1.
                rows["handle"].append(bool(label["handle_visibility"][k])
                                      if "handle_visibility" in label else True)
        dtypes = dict(frame=np.int64, instance_id=np.int64, class_id=np.int64, model=np.int64,
                      bbox=np.int64, R=np.float64, t=np.float64, scale=np.float64,
                      nocs_size=np.float64, handle=bool)
        shapes = dict(bbox=(4,), R=(3, 3), t=(3,), nocs_size=(3,))
        #: Per-sample ground truth, arrays of length len(self): frame (index into self.frames),
        #: instance_id, class_id, model (index into self.model_ids), bbox, R, t, scale,
        #: nocs_size, handle.
        self.instances = {k: np.array(v, dtype=dtypes[k]).reshape((len(v),) + shapes.get(k, ()))
                          for k, v in rows.items()}

    def _crop_margin(self) -> int:
        """Pixels around the box that mask perturbation and morphology can reach."""
        m = _MIN_CROP_MARGIN_PX
        if self.augment is not None and self.augment.mask_morph:
            m = max(m, 2 * self.augment.mask_morph_max_px)
        c = self.mask_config
        if c is not None:
            m += int(math.ceil(2 * max(c.dilate_radius_px) + c.max_shift_px)) + 2
        return m

    def _valid_counts(self, f: int, instance_ids) -> list[int]:
        prefix = self.root / self.frames[f]
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        depth = nocs_io.read_depth(f"{prefix}{self._depth_suffix}", self._depth_encoded)
        return [int(np.count_nonzero((mask == int(i)) & (depth > 0))) for i in instance_ids]

    def _sample_depth_suffix(self, index: int) -> str:
        if self.depth != "mixed":
            return self._depth_suffix
        clean = np.random.default_rng([self.seed, self.epoch, index, 1]).random() < self.clean_depth_prob
        return "_depth_clean.png" if clean else "_depth.png"

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.instances["frame"])

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        rng = np.random.default_rng([self.seed, self.epoch, index])
        gt = {k: v[index] for k, v in self.instances.items()}
        f = int(gt["frame"])
        prefix = self.root / self.frames[f]
        inst_id, class_id = int(gt["instance_id"]), int(gt["class_id"])
        model_id = self.model_ids[int(gt["model"])]

        depth_mm = nocs_io.read_depth(f"{prefix}{self._sample_depth_suffix(index)}", self._depth_encoded)
        mask_img = nocs_io.read_mask(f"{prefix}_mask.png")
        h, w = mask_img.shape
        if depth_mm.shape != (h, w):
            raise ValueError(f"{prefix}: depth shape {depth_mm.shape} != mask shape {(h, w)}")
        # Work in the instance's box plus the reach of the mask perturbation: same result, less work.
        y1, x1, y2, x2 = (int(v) for v in gt["bbox"])
        y0, x0 = max(y1 - self._margin, 0), max(x1 - self._margin, 0)
        y3, x3 = min(y2 + self._margin, h), min(x2 + self._margin, w)
        true_mask = mask_img[y0:y3, x0:x3] == inst_id
        depth = depth_mm[y0:y3, x0:x3]
        coord = nocs_io.read_coord(f"{prefix}_coord.png")[y0:y3, x0:x3]
        # Pixels stored as 0 (no NOCS) read back as (0, 0, 1).
        has_nocs = true_mask & ~np.all(coord == np.array([0.0, 0.0, 1.0], np.float32), axis=-1)

        obs_mask = true_mask
        if self.mask_mode == "perturbed":
            obs_mask = self._perturb(true_mask, rng, self.mask_config)
        aug = self.augment
        if aug is not None and aug.mask_morph and rng.random() < aug.mask_morph_prob:
            r = int(rng.integers(1, aug.mask_morph_max_px + 1))
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            op = cv2.dilate if rng.random() < 0.5 else cv2.erode
            morphed = op(obs_mask.astype(np.uint8), kernel).astype(bool)
            obs_mask = morphed if (morphed & (depth > 0)).any() else obs_mask
        cand = observed_pixels(depth, obs_mask)
        if cand.size == 0:  # the perturbation lost every pixel with depth: fall back to the GT mask
            cand = observed_pixels(depth, true_mask)
        if cand.size == 0:
            raise ValueError(f"{prefix}: instance {inst_id} has no mask pixel with depth")
        points, rows, cols = sample_points(depth, obs_mask, self.K, self.n_points, rng, pixels=cand,
                                           origin=(x0, y0), dtype=np.float64, return_pixels=True)

        nocs_valid = has_nocs[rows, cols]
        mug = None
        if class_id == nocs_io.MUG_CLASS_ID:
            mug = (self.mug_meta[model_id][0], self.mug_meta[model_id][1])
        return assemble_sample(
            rng, aug, points, coord[rows, cols], nocs_valid, self.models[model_id], mug, gt,
            self.prior, self.lambda_pt, self.frames[f],
            where=f"{prefix}: instance {inst_id} (model {model_id!r})")


def assemble_sample(rng: np.random.Generator, aug: AugmentConfig | None, points: np.ndarray,
                    coord: np.ndarray, nocs_valid: np.ndarray, model: np.ndarray, mug, gt: dict,
                    prior: np.ndarray, lambda_pt: float, frame: str, where: str = "") -> Sample:
    """A :class:`Sample` from an instance's drawn pixels: the one rule of :class:`PoseDataset`
    and :class:`ssp_pose.data.pack.PackDataset` once each has its points.

    ``points`` (N, 3) float64 camera-frame points of the drawn pixels; ``coord`` (N, 3) their
    values as :func:`simdata.nocs_io.read_coord` reads them (``c + 0.5``); ``nocs_valid`` (N,) which
    of them lie on the instance with a NOCS value; ``model`` the instance's model points; ``mug``
    ``(T0, s0)`` of a mug (SPD's body-centred frame), else None; ``gt`` the instance's row of
    ``instances`` (``instance_id``, ``class_id``, ``R``, ``t``, ``scale``, ``nocs_size``, ``handle``);
    ``prior`` (6, M, 3). Draws the augmentation from ``rng`` (after the points' own draws).
    """
    inst_id, class_id = int(gt["instance_id"]), int(gt["class_id"])
    nocs = np.where(nocs_valid[:, None], coord.astype(np.float64) - 0.5, 0.0)
    model = np.asarray(model, dtype=np.float64)
    if mug is not None:  # SPD's body-centred mug frame
        T0 = np.asarray(mug[0], dtype=np.float64)
        s0 = float(mug[1])
        nocs = np.where(nocs_valid[:, None], s0 * (nocs + T0), 0.0)
    R, t, scale, nocs_size = gt["R"], gt["t"], float(gt["scale"]), gt["nocs_size"]
    if not np.all(np.isfinite(nocs_size)) or not np.linalg.norm(nocs_size) > 0:
        raise ValueError(f"{where} has NOCS size {np.asarray(nocs_size).tolist()}: check its label "
                         f"'size' or model points")
    handle = bool(gt["handle"])

    cat = class_id - 1
    sym = categories.SYMMETRY_TYPES.index(categories.symmetry_type(class_id, handle))
    if aug is not None:
        points, nocs, model, R, t, scale, nocs_size = augment_geometry(
            rng, aug, points, nocs, model, R, t, scale, nocs_size,
            tie_xz=categories.SYMMETRY_TYPES[sym] == "rotational",
            cage=categories.NAMES[cat] in aug.cage_categories)

    residual = np.linalg.norm(points - (scale * nocs @ R.T + t), axis=1)
    inlier = nocs_valid & (residual <= lambda_pt)
    return Sample(**{
        "points": points.astype(np.float32),
        "nocs": nocs.astype(np.float32),
        "nocs_valid": nocs_valid,
        "inlier": inlier.astype(np.float32),
        "R": R.astype(np.float32),
        "t": t.astype(np.float32),
        "scale": np.asarray(scale, dtype=np.float32),
        "size": (scale * nocs_size).astype(np.float32),
        "nocs_size": nocs_size.astype(np.float32),
        "class_id": np.asarray(class_id, dtype=np.int64),
        "category": np.asarray(cat, dtype=np.int64),
        "sym_type": np.asarray(sym, dtype=np.int64),
        "handle_visible": np.asarray(handle),
        "prior": prior[cat],
        "model": model.astype(np.float32),
        "mean_size": categories.MEAN_SIZES_M[cat].astype(np.float32),
        "instance_id": np.asarray(inst_id, dtype=np.int64),
        "frame": frame,
    })

def augment_geometry(rng, aug: AugmentConfig, points, nocs, model, R, t, scale, nocs_size,
                     tie_xz: bool = False, cage: bool = False):
    """Box cage, box scaling, translation, rotation about the camera, jitter (each with
    probability ``aug.prob``); keeps p = s R c + t for inliers. ``tie_xz``: the sample is
    rotationally symmetric; ``cage``: its category takes the box-cage deformation."""
    # Fixed number of draws whatever is switched on, so ablations keep the other draws.
    apply = rng.random(5) < aug.prob
    f_cage = rng.uniform(*aug.cage_range, size=2)  # factor at the bottom, at the top
    k = rng.uniform(*aug.scale_range, size=3)
    dt = rng.uniform(-aug.translation_m, aug.translation_m, size=3)
    dR = _rotation_matrix(rng, aug.rotation_deg)
    noise = np.clip(rng.normal(0.0, aug.jitter_std_m, size=points.shape),
                    -aug.jitter_clip_m, aug.jitter_clip_m)
    if tie_xz:
        k[0] = k[2] = 0.5 * (k[0] + k[2])

    def deform(fn, points, nocs, model, scale, nocs_size):
        # fn maps object-frame NOCS coordinates (M, 3) to deformed ones; points follow through
        # their own object coordinates, then everything is renormalised to the NOCS size's norm.
        extent = np.ptp(model, axis=0)
        obj = ((points - t) @ R) / scale
        model_d = fn(model)
        new_size = nocs_size * np.ptp(model_d, axis=0) / np.where(extent > 0, extent, 1.0)
        d = np.linalg.norm(new_size) / np.linalg.norm(nocs_size)
        return (t + scale * fn(obj) @ R.T, fn(nocs) / d, model_d / d, scale * d, new_size / d)

    if aug.box_cage and cage and apply[0]:
        y_lo, y_hi = model[:, 1].min(), model[:, 1].max()

        def cage_fn(c):
            u = np.clip((c[:, 1] - y_lo) / max(y_hi - y_lo, 1e-9), 0.0, 1.0)
            f = f_cage[0] + u * (f_cage[1] - f_cage[0])
            return c * np.stack([f, np.ones_like(f), f], axis=1)

        points, nocs, model, scale, nocs_size = deform(cage_fn, points, nocs, model, scale, nocs_size)
    if aug.box_scaling and apply[1]:
        points, nocs, model, scale, nocs_size = deform(lambda c: c * k, points, nocs, model, scale,
                                                       nocs_size)
    if aug.translation and apply[2]:
        points = points + dt
        t = t + dt
    if aug.rotation and apply[3]:
        points = points @ dR.T
        R = dR @ R
        t = dR @ t
    if aug.jitter and apply[4]:
        points = points + noise
    return points, nocs, model, R, t, scale, nocs_size




class MixedSampler(Sampler[int]):
    """Draw from several concatenated datasets at a fixed ratio (e.g. 3 synthetic : 1 real).

    Every block of ``sum(ratio)`` consecutive indices holds exactly ``ratio[i]`` samples of
    dataset ``i`` (shuffled within the block); each dataset is walked in a fresh random order,
    reshuffled when used up. Indices are into ``ConcatDataset(datasets)``.

    Args:
        lengths: dataset lengths, in ConcatDataset order.
        ratio: positive integers, one per dataset.
        num_samples: indices per epoch (default: the sum of the lengths).
        seed: base seed; :meth:`set_epoch` gives each epoch its own order.
    """

    def __init__(self, lengths: Sequence[int], ratio: Sequence[int] = (3, 1),
                 num_samples: int | None = None, seed: int = 0):
        self.lengths = [int(n) for n in lengths]
        self.ratio = [int(r) for r in ratio]
        if len(self.lengths) != len(self.ratio) or not self.lengths:
            raise ValueError(f"need one ratio entry per dataset, got lengths {self.lengths} "
                             f"and ratio {self.ratio}")
        if any(n < 1 for n in self.lengths) or any(r < 1 for r in self.ratio):
            raise ValueError(f"lengths and ratio must be positive, got {self.lengths}, {self.ratio}")
        self.num_samples = int(num_samples) if num_samples is not None else sum(self.lengths)
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        self.seed, self.epoch = int(seed), 0
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        block = np.repeat(np.arange(len(self.ratio)), self.ratio)
        n_blocks = -(-self.num_samples // len(block))
        sources = np.concatenate([rng.permutation(block) for _ in range(n_blocks)])[:self.num_samples]
        out = np.empty(self.num_samples, dtype=np.int64)
        for i, n in enumerate(self.lengths):
            where = np.flatnonzero(sources == i)
            n_perms = -(-where.size // n)
            order = np.concatenate([rng.permutation(n) for _ in range(n_perms)]) if n_perms else []
            out[where] = self.offsets[i] + np.asarray(order[:where.size], dtype=np.int64)
        return iter(out.tolist())


def mixed_dataset(datasets: Sequence[Dataset], ratio: Sequence[int] = (3, 1),
                  num_samples: int | None = None, seed: int = 0) -> tuple[ConcatDataset, MixedSampler]:
    """``ConcatDataset(datasets)`` and a :class:`MixedSampler` drawing from them at ``ratio``.

    Pass both to a DataLoader: ``DataLoader(ds, sampler=sampler, batch_size=..., collate_fn=collate)``.
    """
    concat = ConcatDataset(list(datasets))
    return concat, MixedSampler([len(d) for d in datasets], ratio, num_samples, seed)


def collate(batch: list[dict]) -> dict:
    """Stack sample dicts into a batch of tensors (every field is fixed-size; ``frame`` -> list)."""
    return default_collate(batch)

