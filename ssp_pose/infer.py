"""Inference API of SSP-Pose: RGB-D frame + instance masks -> 9-DoF pose and size per instance.

    predictor = Predictor.from_checkpoint("runs/D/final.pt")
    results = predictor.predict(rgb, depth_mm, masks, class_ids, K)
    arrays = predictions_to_nocs(results)      # pred_* arrays of the NOCS results interchange

What runs: for the rows of Table II with the pose regression head (``model.direct``: A1, A3, B2,
C, D) only the shared encoder on the observed points and the pose head
(:meth:`ssp_pose.model.SSPPose.forward_pose`) - the paper's "only the direct pose regression
branch is needed at inference". For the rows without it (A2, B1) the encoder runs on the points
and the category prior, the deformation and matching heads give NOCS coordinates, and the pose is
solved by Umeyama + RANSAC (:meth:`~ssp_pose.model.SSPPose.solve_pose_from_nocs`, SPD's
post-processing). All instances of a call go through one batched forward. With
``rotation_search`` (ours, not the paper's; on by default where the pose head answers) the unsure
estimates of the pose head are searched again over turned copies of their points (:mod:`ssp_pose.search`); with
``resamples=K`` (ours too, default 1) each instance's points are drawn K times and the K answers
averaged (:mod:`ssp_pose.ensemble`), every draw through the same batched forward. With
``refine="icp"`` (ours, the default) each pose is then refined on its mask's depth points
(:func:`refine_predictions`, :mod:`ssp_pose.refine`); ``refine="none"`` is the network alone.

Points are sampled from each mask as the training dataset does (:mod:`ssp_pose.data.dataset`): the
pixels of the mask with depth > 0, in row-major order, ``n_points`` of them drawn by
``rng.choice`` (with replacement only when there are fewer), back-projected with
``simdata.camera.backproject_pixels`` (depth mm / 1000). Each instance's generator is seeded from
the predictor's ``seed`` and its own mask (pixel count, first and last pixel), so a result does
not depend on the other instances in the call or their order, and the same call gives the same
result every time.

Instances whose mask has fewer than ``min_points`` pixels with depth (default 32, the threshold
of SPD's ``evaluate.py``) are *not* skipped: their result has ``valid`` False, ``score`` 0, the
identity rotation, the category's mean size and t at the mean of their few points (the camera
origin when they have none), so that a caller gets one result per mask and a NOCS-style result
file keeps one row per detection (SPD keeps such detections with an identity pose, too).

Frames and units: OpenCV camera frame (x right, y down, z forward), metres. ``R`` maps object to
camera (``p = R (size-scaled box point) + t``); ``size`` is the metric box extents (x, y, z) of
the object in its canonical NOCS frame (y up). Mugs follow SPD's convention (the one our labels
and training use, docs/CONVENTIONS.md): the network predicts the *body-centred* pose - ``t``
is the centre of the mug's body (the axis of the cylinder, not the centre of the box that
includes the handle) and ``size`` is the extents of the body-centred box, i.e. twice the largest
distance from the body centre per axis, which is larger than the tight box along x. This is the
frame of SPD-style ground truth (``_label.pkl`` ``poses`` / ``size``); NOCS's own box-centred mug
ground truth is not comparable with it.
"""
from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import torch

from simdata import categories
from simdata.camera import backproject_pixels, check_intrinsics, observed_pixels, sample_points
from simdata.utils.checks import check_integer
from simdata.utils.cli import first_line
from ssp_pose.checkpoint import weights_only_reason
from ssp_pose.config import Config
from ssp_pose.ensemble import average_draws
from ssp_pose.model import SSPPose
from ssp_pose.refine import DEFAULT_REFINE, REFINE_MODES, fit_table_plane, refine_pose
from ssp_pose.search import DEFAULT_ROTATION_SEARCH, search_uncertain

#: SPD's evaluate.py gives detections with fewer foreground points than this an identity pose.
MIN_POINTS = 32
#: Background pixels (depth, outside every mask) sampled for the frame's table plane.
PLANE_SAMPLE = 4000
#: Fewer background pixels than this: no table plane (an object filling the view).
PLANE_MIN_PIXELS = 300
#: The checkpoint shipped with the package (model card beside it), trained on simdata scenes.
SHIPPED_CHECKPOINT = Path(__file__).parent / "checkpoints" / "ssp_pose_d_cpu.pt"


# --------------------------------------------------------------------------------------------
# Point sampling (the dataset's rule)
# --------------------------------------------------------------------------------------------

# ``observed_pixels`` and ``sample_points`` are simdata.camera's: the dataset's rule, one copy.


def mask_box(mask: np.ndarray) -> np.ndarray:
    """SPD's 2D box of a bool mask: int32 [y1, x1, y2, x2] (y2, x2 exclusive); [0, 0, 1, 1] for an
    empty mask (a box must be non-zero for the NOCS code's ``trim_zeros``)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return np.array([0, 0, 1, 1], dtype=np.int32)
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int32)


# --------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------

def _check_frame(rgb, depth_mm, masks, class_ids, K, scores):
    if not isinstance(depth_mm, np.ndarray) or depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise ValueError(f"depth_mm: expected an (H, W) uint16 array in millimetres, got "
                         f"{_describe(depth_mm)}")
    h, w = depth_mm.shape
    if not isinstance(rgb, np.ndarray) or rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected a ({h}, {w}, 3) uint8 array (the depth's size), got "
                         f"{_describe(rgb)}")
    if not isinstance(masks, np.ndarray) or masks.ndim != 3 or masks.shape[1:] != (h, w) \
            or masks.dtype != bool:
        raise ValueError(f"masks: expected a (K, {h}, {w}) bool array, got {_describe(masks)}")
    n = masks.shape[0]
    ids = np.asarray(class_ids)
    if ids.shape != (n,) or not (np.issubdtype(ids.dtype, np.integer) and ids.dtype != bool):
        raise ValueError(f"class_ids: expected ({n},) integers (one per mask), got {_describe(ids)}")
    bad = sorted(set(ids.tolist()) - set(categories.BY_ID))
    if bad:
        raise ValueError(f"class_ids: ids {bad} are not object classes; expected 1..{categories.NUM_CATEGORIES}")
    K = check_intrinsics(K, "K")
    if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
        raise ValueError(f"K: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the {w}x{h} image "
                         "(K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels of this image)")
    if scores is None:
        scores = np.ones(n)
    else:
        scores = np.asarray(scores, dtype=np.float64)
        if scores.shape != (n,) or not np.isfinite(scores).all():
            raise ValueError(f"scores: expected ({n},) finite detection scores, got {_describe(scores)}")
    return ids.astype(np.int64), K, scores


def _describe(x) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} array of shape {x.shape}"
    return type(x).__name__


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------

def _load_checkpoint(path: Path, trusted: bool) -> dict:
    if not path.is_file():
        raise ValueError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=not trusted)
    except pickle.UnpicklingError as e:
        if trusted:
            raise ValueError(f"{path}: corrupt checkpoint ({weights_only_reason(e)})") from None
        raise ValueError(f"{path}: cannot be read with torch.load(weights_only=True): it is corrupt, "
                         f"or holds objects other than tensors and plain containers ({weights_only_reason(e)}); "
                         "if it is a checkpoint you trust, load it with trusted=True "
                         "(scripts/eval.py --trusted-checkpoint)") from None
    except Exception as e:  # truncated zip, not a torch file at all, ...
        raise ValueError(f"{path}: cannot read checkpoint ({type(e).__name__}: {weights_only_reason(e)})") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt or "model" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: expected a dict with 'config' and 'model' (state dict), got {keys}")
    return ckpt


def _float32_state(state: dict, where: str) -> dict:
    """Floating tensors as float32 (a shipped checkpoint may hold fp16 weights to stay small);
    a DataParallel ``module.`` prefix is dropped."""
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{where}: 'model' must be a state dict of tensors")
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}


def load_model(path: str | os.PathLike, trusted: bool = False) -> tuple[dict, Config, SSPPose]:
    """The checkpoint dict, its :class:`Config` and an :class:`SSPPose` with its weights in
    float32 (CPU, train mode). Read with ``torch.load(weights_only=not trusted)``; a missing or
    corrupt file, a bad config or a state dict that does not fit the config raise ValueError
    naming the file."""
    path = Path(path)
    ckpt = _load_checkpoint(path, trusted)
    cfg = ckpt["config"]
    try:
        config = cfg if isinstance(cfg, Config) else Config.from_dict(cfg)
    except ValueError as e:
        raise ValueError(f"{path}: bad 'config': {e}") from None
    model = SSPPose(config)
    state = _float32_state(ckpt["model"], str(path))
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    wrong = [f"{k} {tuple(v.shape)} (config: {tuple(shapes[k])})" for k, v in state.items()
             if k in shapes and v.shape != shapes[k]]
    if wrong:
        raise ValueError(f"{path}: state dict does not fit config {config.name!r}: tensor shapes differ: "
                         f"{'; '.join(wrong[:3])}{' ...' if len(wrong) > 3 else ''}")
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(f"{path}: state dict does not fit config {config.name!r}: missing "
                         f"{result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]}"
                         f"{' ...' if len(result.missing_keys) > 5 or len(result.unexpected_keys) > 5 else ''}")
    return ckpt, config, model


def check_device(device) -> torch.device:
    """``device`` as a torch.device this machine can run on; ValueError otherwise (not a device
    name, or CUDA asked for without CUDA)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as e:
        raise ValueError(f"device: not a torch device: {device!r} ({first_line(e)})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: CUDA is not available on this machine (torch {torch.__version__})")
    return dev


# --------------------------------------------------------------------------------------------
# The predictor
# --------------------------------------------------------------------------------------------

class Predictor:
    """SSP-Pose inference on RGB-D frames with instance masks (see the module docstring).

    Args:
        model: an :class:`~ssp_pose.model.SSPPose` (put in eval mode, moved to ``device``).
        config: its :class:`~ssp_pose.config.Config`; ``model.n_points`` points an instance.
        device: torch device for the network ("cpu", "cuda", ...).
        seed: base seed of the point sampling (and of RANSAC on the no-Direct path).
        min_points: masks with fewer pixels with depth give an invalid result (score 0).
        prior: (6, P, 3) category priors for the no-Direct path and the rotation search (default
            ``simdata.prior.load_prior()``; P must equal ``model.n_prior_points``).
        num_threads: if given, ``torch.set_num_threads(num_threads)`` - process-wide. On a
            shared CPU, one thread per free core is fastest; oversubscription costs a lot.
        n_points: override of the config's points per instance (fewer = faster, but the network
            was trained on ``model.n_points``; accuracy at other counts is not validated).
        rotation_search: on the pose-head path, search the rotation of the instances whose first
            estimate is unsure (:mod:`ssp_pose.search`; ours, not the paper's): two more pose-head
            forwards (24 turned copies of each such instance in one batch, then the refining turn)
            and, with the prior branch (``model.prior``), the matching branch once for the end.
            None (default): ``ssp_pose.search.DEFAULT_ROTATION_SEARCH`` (on) where the
            configuration has the pose head (``model.direct``), off on the NOCS path.
        resamples: point sets drawn per instance, their answers averaged (:mod:`ssp_pose.ensemble`;
            ours, not the paper's): K times the network's work; 1 (default) is the plain prediction.
        refine: ``"icp"`` refines each valid pose on its mask's depth points after the network
            (:func:`refine_predictions`, :mod:`ssp_pose.refine`; ours, not the paper's): the
            category prior fitted by a robust ICP bounded to 5 degrees and 2 cm, the table plane
            by RANSAC from the depth image, turned starts for y-symmetric classes accepted only on
            the view's evidence; each result gains a ``refine`` dict. ``"none"``: the network's
            pose. Default: ssp_pose.refine.DEFAULT_REFINE.
    """

    def __init__(self, model: SSPPose, config: Config, device="cpu", seed: int = 0,
                 min_points: int = MIN_POINTS, prior: np.ndarray | None = None,
                 num_threads: int | None = None, n_points: int | None = None,
                 rotation_search: bool | None = None, resamples: int = 1, refine: str = DEFAULT_REFINE):
        if not isinstance(model, SSPPose):
            raise ValueError(f"model: expected an SSPPose, got {type(model).__name__}")
        if not isinstance(config, Config):
            raise ValueError(f"config: expected a Config, got {type(config).__name__}")
        if rotation_search is None:  # the default: searched wherever the pose head answers
            rotation_search = DEFAULT_ROTATION_SEARCH and bool(config.model.direct)
        if not isinstance(rotation_search, bool):
            raise ValueError(f"rotation_search: expected True, False or None, got {rotation_search!r}")
        if rotation_search and not config.model.direct:
            raise ValueError("rotation_search: needs the pose head (model.direct: true); this "
                             "configuration solves poses from NOCS")
        check_integer(resamples, "resamples", lo=1)
        check_integer(min_points, "min_points", lo=1)
        if refine not in REFINE_MODES:
            raise ValueError(f"refine: expected one of {REFINE_MODES}, got {refine!r}")
        least = max(2 * config.model.pool_rate ** 2, config.model.neighbor_num + 1)
        if n_points is not None:  # two poolings by pool_rate, and a full neighbourhood
            check_integer(n_points, "n_points", lo=least)
        if num_threads is not None:
            torch.set_num_threads(check_integer(num_threads, "num_threads", lo=1))
        self.config = config
        self.device = check_device(device)
        self.model = model.to(self.device).eval()
        self.seed = int(seed)
        self.min_points = min_points
        self.n_points = int(n_points) if n_points is not None else config.model.n_points
        self.direct = config.model.direct
        self.rotation_search = rotation_search
        self.resamples = resamples
        self.refine = refine
        self._prior = None
        if prior is None and (not self.direct or (rotation_search and config.model.prior) or refine != "none"):
            from simdata.prior import load_prior
            prior = load_prior()
        # the refinement fits the full prior (shape detail), the network reads its own subsample
        self._refine_prior = np.asarray(prior, dtype=np.float64) if refine != "none" else None
        if not self.direct or (rotation_search and config.model.prior):
            from simdata.prior import subsample_prior

            m = config.model.n_prior_points
            prior = np.asarray(prior, dtype=np.float32)
            if prior.ndim == 3 and prior.shape[1] > m:  # as the trainer does for smaller priors
                prior = subsample_prior(prior, m)
            if prior.shape != (categories.NUM_CATEGORIES, m, 3):
                raise ValueError(f"prior: expected shape ({categories.NUM_CATEGORIES}, {m}, 3) "
                                 f"(model.n_prior_points), got {prior.shape}")
            self._prior = torch.as_tensor(prior, device=self.device)

    @property
    def prior(self) -> torch.Tensor | None:
        """The (6, P, 3) category priors the network reads, on the predictor's device; None on the
        direct path without the rotation search, which reads none."""
        return self._prior

    # ------------------------------------------------------------------------------ building
    @classmethod
    def from_model(cls, model: SSPPose, config: Config, device=None, **kwargs) -> "Predictor":
        """A predictor around an in-memory model (tests, notebooks); ``device`` defaults to the
        model's."""
        if device is None:
            p = next(model.parameters(), None)
            device = p.device if p is not None else "cpu"
        return cls(model, config, device=device, **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device="cpu", trusted: bool = False,
                        **kwargs) -> "Predictor":
        """Load ``{"config": dict, "model": state_dict, ...}`` (``RUN_DIR/final.pt`` / ``last.pt``).

        Weights are read on the CPU with ``torch.load(weights_only=True)`` (no code runs) and
        cast to float32 (half-precision checkpoints included); ``trusted=True`` allows full
        unpickling for checkpoints holding other objects. A missing or corrupt file, a bad
        config or a state dict that does not fit the config raise ValueError naming the file.
        """
        _, config, model = load_model(path, trusted)
        return cls(model, config, device=device, **kwargs)

    # ------------------------------------------------------------------------------ network
    def predict_points(self, points, class_ids, instance_seeds=None) -> dict[str, np.ndarray]:
        """The batched network call on already sampled points.

        Args:
            points: (B, N, 3) camera-frame points, metres (array or tensor).
            class_ids: (B,) int 1..6.
            instance_seeds: (B,) seeds of RANSAC per instance on the no-Direct path (default
                0..B-1); ignored with the pose head.
        Returns: numpy dict ``R`` (B, 3, 3), ``t`` (B, 3) m, ``size`` (B, 3) m; on the no-Direct
        path also ``scale`` (B,), ``nocs_size`` (B, 3) and ``success`` (B,) (RANSAC found a
        hypothesis).
        """
        pts = torch.as_tensor(np.asarray(points, dtype=np.float32) if not isinstance(points, torch.Tensor)
                              else points, dtype=torch.float32, device=self.device)
        ids = np.asarray(class_ids).reshape(-1)
        if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[0] != len(ids):
            raise ValueError(f"points: expected ({len(ids)}, N, 3), got {tuple(pts.shape)}")
        bad = sorted(set(ids.tolist()) - set(categories.BY_ID))
        if bad:
            raise ValueError(f"class_ids: ids {bad} are not object classes (1..{categories.NUM_CATEGORIES})")
        category = torch.as_tensor(ids.astype(np.int64) - 1, device=self.device)
        with torch.inference_mode():
            if self.direct:
                out = self.model.forward_pose(pts, category)
                if self.rotation_search:
                    out = search_uncertain(self.model, pts, category, out, self._prior)
                return {k: out[k].detach().cpu().double().numpy() for k in ("R", "t", "size")}
            return self._predict_nocs_path(pts, category, instance_seeds)

    def _predict_nocs_path(self, pts, category, instance_seeds):
        b = pts.shape[0]
        seeds = np.arange(b) if instance_seeds is None else np.asarray(instance_seeds).reshape(-1)
        batch = {"points": pts, "category": category, "prior": self._prior[category]}
        if self.config.model.sym_recon:  # only the reconstruction head reads it
            batch["sym_type"] = torch.as_tensor(
                [categories.SYMMETRY_TYPES.index(categories.symmetry_type(int(c) + 1, True))
                 for c in category.tolist()], device=self.device)
        out = self.model(batch)
        keys = ("R", "t", "size", "scale", "nocs_size", "success")
        res = {k: [] for k in keys}
        for i in range(b):
            # One RANSAC generator per instance: a result does not depend on its batch.
            rng = np.random.default_rng([self.config.model.ransac_seed, int(seeds[i])])
            pose = self.model.solve_pose_from_nocs(out["nocs"][i:i + 1], pts[i:i + 1],
                                                   out["deformed_prior"][i:i + 1], rng)
            for k in keys:
                res[k].append(pose[k][0].detach().cpu().numpy())
        return {k: np.stack(v).astype(bool if k == "success" else np.float64) for k, v in res.items()}

    # ------------------------------------------------------------------------------ frames
    def _instance_seed(self, pixels: np.ndarray) -> list[int]:
        return [self.seed, int(pixels.size), int(pixels[0]) if pixels.size else 0,
                int(pixels[-1]) if pixels.size else 0]

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray, masks: np.ndarray, class_ids,
                K: np.ndarray, scores=None) -> list[dict]:
        """Pose and size of every masked instance of one RGB-D frame, one batched forward.

        Args:
            rgb: (H, W, 3) uint8 colour image (checked; SSP-Pose itself uses depth only).
            depth_mm: (H, W) uint16 depth, millimetres, 0 = no measurement.
            masks: (K, H, W) bool instance masks (K may be 0).
            class_ids: (K,) int class ids 1..6 (:mod:`simdata.categories`).
            K: (3, 3) camera intrinsics.
            scores: (K,) detection scores passed through to valid results (default 1).
        Returns:
            one dict per mask, in mask order: ``R`` (3, 3) float64 rotation (det +1), ``t`` (3,)
            m, ``size`` (3,) m box extents (x, y, z), ``score`` (float; 0 when not valid),
            ``valid`` (bool: at least ``min_points`` mask pixels with depth), ``class_id``,
            ``n_pixels`` (mask pixels with depth), ``bbox`` int32 [y1, x1, y2, x2] of the mask;
            no-Direct configs add ``scale``, ``nocs_size`` and ``success`` (RANSAC found a
            hypothesis). Mugs: body-centred pose and size (module docstring).
        Raises ValueError for inputs of the wrong shape, dtype or class id.
        """
        ids, K, scores = _check_frame(rgb, depth_mm, masks, class_ids, K, scores)
        results, batch_pts, batch_idx, batch_seeds = [], [], [], []
        for k in range(len(ids)):
            pixels = observed_pixels(depth_mm, masks[k])
            seed = self._instance_seed(pixels)
            res = {"class_id": int(ids[k]), "n_pixels": int(pixels.size), "bbox": mask_box(masks[k]),
                   "valid": pixels.size >= self.min_points}
            if res["valid"]:
                for draw in range(self.resamples):  # the first draw is the plain prediction's
                    draw_seed = seed if draw == 0 else seed + [draw]
                    rng = np.random.default_rng(draw_seed)
                    batch_pts.append(sample_points(depth_mm, masks[k], K, self.n_points, rng, pixels))
                    batch_seeds.append(int(np.random.SeedSequence(draw_seed).generate_state(1)[0]))
                batch_idx.append(k)
                res["score"] = float(scores[k])
            else:
                rows, cols = np.unravel_index(pixels, masks[k].shape)
                pts = backproject_pixels(cols, rows, depth_mm[rows, cols] / 1000.0, K)
                res.update(R=np.eye(3), t=pts.mean(axis=0) if len(pts) else np.zeros(3),
                           size=categories.MEAN_SIZES_M[ids[k] - 1].copy(), score=0.0)
                if not self.direct:
                    res.update(scale=float(np.linalg.norm(res["size"])),
                               nocs_size=res["size"] / np.linalg.norm(res["size"]), success=False)
            results.append(res)
        if batch_pts:
            out = self.predict_points(np.stack(batch_pts), np.repeat(ids[batch_idx], self.resamples), batch_seeds)
            out = average_draws(out, ids[batch_idx], self.resamples)
            for j, k in enumerate(batch_idx):
                for key, value in out.items():
                    v = value[j]
                    results[k][key] = v.item() if np.ndim(v) == 0 else v
        if self.refine == "icp":
            refine_predictions(results, depth_mm, masks, K, self._refine_prior, self.seed)
        return results


def refine_predictions(results: list[dict], depth_mm: np.ndarray, masks: np.ndarray, K: np.ndarray,
                       prior: np.ndarray, seed: int = 0) -> list[dict]:
    """The ``icp`` stage of the Predictor, in place: each valid result of :meth:`Predictor.predict`
    refined on its mask's depth points (:func:`ssp_pose.refine.refine_pose`), the frame's table
    plane fitted once by RANSAC on its background (pixels with depth outside every mask).

    Args:
        results: the frame's results (mask order); ``R``, ``t``, ``size`` are replaced and a
            JSON-ready ``refine`` dict added: ``plane`` (the support term was used: a plane under
            the instance), ``accepted``, ``hypothesis``, ``num_points``, the robust costs, the
            evidence shares (``explained``, ``free_space``; ``*_initial`` for the estimate) and
            ``initial`` (the network's ``R``, ``t``, ``size``).
        depth_mm: (H, W) uint16 depth; masks: (K, H, W) bool; K: (3, 3) intrinsics.
        prior: (6, P, 3) category priors (``simdata.prior.load_prior``).
        seed: the plane's RANSAC seed (the points' subsets are seeded per instance).
    """
    if not any(r.get("valid", True) for r in results):
        return results
    depth_m = depth_mm.astype(np.float64) / 1000.0
    rows, cols = np.nonzero((depth_mm > 0) & ~np.any(masks, axis=0))
    plane = None
    if len(rows) >= PLANE_MIN_PIXELS:
        pick = np.random.default_rng(seed).choice(len(rows), min(PLANE_SAMPLE, len(rows)), replace=False)
        r, c = rows[pick], cols[pick]
        try:
            plane = fit_table_plane(backproject_pixels(c, r, depth_m[r, c], K), iterations=100, seed=seed)
        except ValueError:  # a collinear background: no plane
            plane = None
    for k, res in enumerate(results):
        if not res.get("valid", True):
            continue
        pixels = observed_pixels(depth_mm, masks[k])
        r, c = np.unravel_index(pixels, masks[k].shape)
        fit = refine_pose(res["class_id"], res["R"], res["t"], res["size"],
                          backproject_pixels(c, r, depth_m[r, c], K), prior[res["class_id"] - 1],
                          plane=plane, depth_m=depth_m, K=K, seed=int(pixels.size))
        summary = fit.summary()
        summary["initial"] = {key: np.asarray(res[key], dtype=np.float64).tolist() for key in ("R", "t", "size")}
        res.update(R=fit.R, t=fit.t, size=fit.size, refine=summary)
    return results


# --------------------------------------------------------------------------------------------
# NOCS results interchange
# --------------------------------------------------------------------------------------------

def predictions_to_nocs(predictions: list[dict]) -> dict[str, np.ndarray]:
    """The ``pred_*`` arrays of a NOCS / SPD result file from :meth:`Predictor.predict` output.

    SPD's conventions (docs/FORMATS.md, "Results interchange"): ``pred_RTs`` (P, 4, 4) with the
    scale folded in, ``[[s R, t], [0, 1]]`` with s = ||size|| (the box diagonal, SPD's scale);
    ``pred_scales`` (P, 3) = size / s, NOCS units (unit diagonal), so the metric box is
    ``pred_scales`` transformed by ``pred_RTs``; ``pred_bboxes`` (P, 4) int32 [y1, x1, y2, x2]
    from the masks (never all zero); ``pred_class_ids`` (P,) int32; ``pred_scores`` (P,) float32.
    Invalid results (too few points) are kept with their score 0, as SPD keeps such detections.
    """
    if isinstance(predictions, dict):
        raise ValueError("predictions: expected a list of per-instance dicts, got one dict")
    n = len(predictions)
    RTs = np.tile(np.eye(4), (n, 1, 1))
    scales = np.zeros((n, 3))
    for i, p in enumerate(predictions):
        size = np.asarray(p["size"], dtype=np.float64).reshape(3)
        R = np.asarray(p["R"], dtype=np.float64).reshape(3, 3)
        s = float(np.linalg.norm(size))
        if not (np.isfinite(s) and s > 0 and np.all(size > 0)):
            warnings.warn(f"predictions[{i}]: non-positive size {size.tolist()}; using the "
                          "category mean size", stacklevel=2)
            size = categories.MEAN_SIZES_M[int(p["class_id"]) - 1].copy()
            s = float(np.linalg.norm(size))
        RTs[i, :3, :3] = s * R
        RTs[i, :3, 3] = np.asarray(p["t"], dtype=np.float64).reshape(3)
        scales[i] = size / s
    return {
        "pred_class_ids": np.array([int(p["class_id"]) for p in predictions], dtype=np.int32),
        "pred_bboxes": np.array([np.asarray(p["bbox"]).reshape(4) for p in predictions],
                                dtype=np.int32).reshape(n, 4),
        "pred_RTs": RTs,
        "pred_scales": scales,
        "pred_scores": np.array([float(p["score"]) for p in predictions], dtype=np.float32),
    }
