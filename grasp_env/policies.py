"""Grasp policies for ``CategoryGraspEnv`` (grasp control mode).

Each policy maps (observation, info) to ``(action, meta)``: the grasp action and a dict saying how
it was chosen (the pose used, the planner's verdict). Policies that use a pose hand it to
:class:`grasp_env.planner.GraspPlanner`:

* :class:`GroundTruthPolicy` — the simulator's pose and size (the ceiling of the benchmark);
* :class:`NoisyPolicy` — ground truth with controlled errors (rotation about a random axis by a
  fixed angle, translation by a fixed distance in a random direction, size scaled by 1 +- f);
* :class:`SSPPosePolicy` — SSP-Pose estimates on the rendered frame, with the environment's
  instance mask (``masks="gt"``), a mask found in the depth image alone (``masks="segment"``,
  :mod:`ssp_pose.detect`, the target named by ``obs["target_pixel"]``), or the detector's
  (``masks="detect"``: the task names only the category, ``obs["target_class_id"]``; the policy
  takes that category's highest-scoring detection);
* :class:`HeuristicPolicy` — no pose: a top-down grasp at the observed point cloud's centroid.

When the planner finds no feasible grasp a policy still acts: it sends the best-scoring candidate
(the environment then reports the physical failure) and says so in ``meta["planner"]``.
Other objects are obstacles: their ground-truth boxes for the privileged policies, the boxes of
their observed points for the others.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from grasp_env.env import WORKSPACE_HIGH, WORKSPACE_LOW
from grasp_env.planner import GraspPlanner, PlanResult, mug_body_to_box
from grasp_env.robot import MAX_OPENING_M, matrix_to_quat
from simdata import categories
from simdata.camera import backproject
from simdata.prior import load_prior
from ssp_pose.refine import REFINE_MODES


#: Where the vision policies take the target's mask from: the simulator's instance mask,
#: :func:`ssp_pose.detect.segment_tabletop` on the depth image and the observation's ``target_pixel``,
#: or :class:`ssp_pose.detect.Detector` on colour and depth and the target's category alone.
MASK_SOURCES = ("gt", "segment", "detect")

#: Detection outcomes of a ``masks="detect"`` episode (:func:`detection_outcome`), by the object
#: most of the chosen mask lies on: the target ("ok") or another object of its category
#: ("other_instance", which the environment's category task accepts), each with mask IoU >= 0.5;
#: none of the category detected; an object of another category or a distractor ("wrong_class");
#: nothing ("background"); or an object of the category covered with IoU < 0.5 ("bad_mask").
DETECTION_OUTCOMES = ("ok", "other_instance", "none_detected", "wrong_class", "background", "bad_mask")
#: The outcomes that are not detection failures.
DETECTION_OK = ("ok", "other_instance")


def detection_outcome(obs: dict, mask: np.ndarray, class_of: dict) -> dict:
    """How the chosen mask relates to the simulator's (evaluation only; the policy never reads the
    privileged mask to act): ``outcome`` (``DETECTION_OUTCOMES``), ``covers`` (the instance id most
    of the mask lies on, 0 = none) and ``iou`` with that object's mask. ``class_of``: instance id
    -> class id (0 = distractor)."""
    if not mask.any():
        return {"outcome": "none_detected", "iou": 0.0, "covers": 0}
    ids, counts = np.unique(obs["mask"][mask], return_counts=True)
    covers = int(ids[np.argmax(counts)])
    obj = obs["mask"] == covers
    iou = float((mask & obj).sum() / max(1, (mask | obj).sum())) if covers else 0.0
    if covers == 0:
        outcome = "background"
    elif class_of.get(covers) != int(obs["target_class_id"]):
        outcome = "wrong_class"
    elif iou < 0.5:
        outcome = "bad_mask"
    else:
        outcome = "ok" if covers == int(obs["target_id"]) else "other_instance"
    return {"outcome": outcome, "iou": iou, "covers": covers}


class _PlannerPolicy:
    """Shared part: plan on a world-frame (R, t, size) and fall back to the best candidate."""

    def __init__(self, planner: GraspPlanner | None = None):
        self.planner = planner

    def _plan(self, info, category, R, t, size, obstacles) -> tuple[np.ndarray, dict]:
        if self.planner is None:
            self.planner = GraspPlanner.for_env(info)
        result: PlanResult = self.planner.plan(category, R, t, size, obstacles)
        meta = {"planner": result.reason, "num_candidates": result.num_candidates,
                "num_checked": len(result.evaluated), "pose_R": np.asarray(R), "pose_t": np.asarray(t),
                "pose_size": np.asarray(size)}
        grasp = result.grasp
        if grasp is None:
            cands = self.planner.candidates(category, R, t, size)
            fitting = [g for g in cands if g.width_m <= MAX_OPENING_M] or cands
            grasp = fitting[0]
        meta.update(template=grasp.template, part=grasp.part)
        action = grasp.action()
        action[:3] = np.clip(action[:3], WORKSPACE_LOW, WORKSPACE_HIGH)  # keep inside the action space
        return action, meta

    def reset(self, seed: int) -> None:
        """Start an episode: policies with randomness re-seed it from ``seed``, so an episode's
        outcome depends on its seed alone (not on the episodes before it)."""

    def close(self):
        if self.planner is not None:
            self.planner.close()


def gt_target_and_obstacles(info: dict):
    """Ground-truth boxes from an environment ``info``: the target's (R (3, 3), t (3,), size (3,)),
    world frame, metres, and the list of the other objects' boxes."""
    target, obstacles = None, []
    for o in info["objects"]:
        T = np.asarray(o["pose_world"])
        box = (T[:3, :3], T[:3, 3], np.asarray(o["size_m"]))
        if o["instance_id"] == info["target_id"]:
            target = box
        else:
            obstacles.append(box)
    return target, obstacles


class GroundTruthPolicy(_PlannerPolicy):
    """Plans on the simulator's ground-truth pose and size of the target."""

    def act(self, obs: dict, info: dict):
        (R, t, size), obstacles = gt_target_and_obstacles(info)
        return self._plan(info, info["target_category"], R, t, size, obstacles)


#: Axes a rotation error can be drawn about: a uniformly random one, or one of the object's own.
NOISE_AXES = ("random", "x", "y", "z")


def perturb_pose(R, t, size, rot_deg: float, trans_m: float, size_frac: float, rng: np.random.Generator,
                 axis: str = "random"):
    """GT pose with controlled errors: rotation by exactly ``rot_deg`` about a uniformly random
    axis (``axis="random"``) or about the object's own x, y or z axis (random sign), translation by
    exactly ``trans_m`` in a uniformly random direction, size scaled by 1 + f or 1 - f (random sign,
    one factor for all three axes)."""
    for name, v in (("rot_deg", rot_deg), ("trans_m", trans_m), ("size_frac", size_frac)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a non-negative number, got {v!r}")
    if size_frac >= 1:
        raise ValueError(f"size_frac must be < 1, got {size_frac!r}")
    if axis not in NOISE_AXES:
        raise ValueError(f"axis must be one of {NOISE_AXES}, got {axis!r}")
    if axis == "random":
        axis_w = rng.normal(size=3)
        axis_w /= np.linalg.norm(axis_w)
    else:
        axis_w = np.asarray(R, dtype=np.float64)[:, "xyz".index(axis)] * (1.0 if rng.uniform() < 0.5 else -1.0)
    dR = Rotation.from_rotvec(np.deg2rad(rot_deg) * axis_w).as_matrix()
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    scale = 1.0 + size_frac * (1.0 if rng.uniform() < 0.5 else -1.0)
    return dR @ np.asarray(R), np.asarray(t) + trans_m * d, np.asarray(size) * scale


class NoisyPolicy(_PlannerPolicy):
    """Ground truth with controlled errors (see :func:`perturb_pose`).

    Args:
        rot_deg: rotation error (degrees); trans_cm: translation error (cm); size_frac: size error.
        seed: seed of the error directions (reproducible); :meth:`reset` re-seeds from (seed,
            episode seed), so an episode's errors depend on that episode alone.
        axis: ``"random"`` or the object axis the rotation error is about (:func:`perturb_pose`).
    """

    def __init__(self, rot_deg: float = 0.0, trans_cm: float = 0.0, size_frac: float = 0.0, seed: int = 0,
                 planner: GraspPlanner | None = None, axis: str = "random"):
        super().__init__(planner)
        self.rot_deg, self.trans_m, self.size_frac = float(rot_deg), float(trans_cm) / 100.0, float(size_frac)
        self.axis = axis
        perturb_pose(np.eye(3), np.zeros(3), np.ones(3), self.rot_deg, self.trans_m, self.size_frac,
                     np.random.default_rng(0), axis)  # validates the arguments
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([self.seed, int(seed)])

    def act(self, obs: dict, info: dict):
        (R, t, size), obstacles = gt_target_and_obstacles(info)
        R, t, size = perturb_pose(R, t, size, self.rot_deg, self.trans_m, self.size_frac, self.rng, self.axis)
        return self._plan(info, info["target_category"], R, t, size, obstacles)


def observed_points_world(obs: dict, mask) -> np.ndarray:
    """(N, 3) world points of ``mask`` ((H, W) bool, or an instance id of ``obs["mask"]``) from the
    observation's depth."""
    if not isinstance(mask, np.ndarray) or mask.dtype != bool:
        mask = obs["mask"] == int(mask)
    depth_m = obs["depth_mm"].astype(np.float64) / 1000.0
    pts = backproject(depth_m, obs["K"], mask=mask)
    T = obs["camera_pose"]
    return pts @ T[:3, :3].T + T[:3, 3]


def detect_target(obs: dict, detector) -> tuple[np.ndarray, list[np.ndarray], dict]:
    """The target's (H, W) bool mask found by ``detector`` (:class:`ssp_pose.detect.Detector`)
    from the colour, depth and intrinsics and the category ``obs["target_class_id"]`` alone: the
    highest-scoring detection of that category (an empty mask when there is none). Also the
    other segmenter regions (the obstacles, distractors included) and ``{"score", "n_of_class"}``
    (the chosen detection's score, how many of the category were detected)."""
    det, labels = detector.detect(obs["rgb"], obs["depth_mm"], obs["K"], return_labels=True)
    mine = np.flatnonzero(np.asarray(det["class_ids"]) == int(obs["target_class_id"]))
    if len(mine) == 0:
        target_mask, found = np.zeros(labels.shape, bool), {"score": 0.0, "n_of_class": 0}
    else:
        best = mine[int(np.argmax(np.asarray(det["scores"])[mine]))]
        target_mask = det["masks"][best]
        found = {"score": float(det["scores"][best]), "n_of_class": int(len(mine))}
    mine_regions = set(np.unique(labels[target_mask]).tolist())  # a detection may join two regions
    others = [labels == v for v in np.unique(labels) if v != 0 and v not in mine_regions]
    return target_mask, others, found


def observed_masks(obs: dict, masks: str = "gt", detector=None) -> tuple[np.ndarray, list[np.ndarray]]:
    """The target's (H, W) bool mask and the other objects' masks, from the simulator's instance
    mask (``"gt"``), from the depth image alone (``"segment"``: the tabletop segmentation and the
    segment under ``obs["target_pixel"]``) or from ``detector`` and the target's category
    (``"detect"``, :func:`detect_target`)."""
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
    if masks == "detect":
        if detector is None:
            raise ValueError('masks="detect" needs a detector (ssp_pose.detect.Detector)')
        return detect_target(obs, detector)[:2]
    if masks == "gt":
        labels, target = obs["mask"], int(obs["target_id"])
        target_mask = labels == target
    else:
        from ssp_pose.detect import mask_at_pixel, segment_tabletop

        labels = segment_tabletop(obs["depth_mm"].astype(np.float64) / 1000.0, obs["K"])
        target_mask = mask_at_pixel(labels, obs["target_pixel"])
        target = int(labels[target_mask][0]) if target_mask.any() else -1
    others = [labels == v for v in np.unique(labels) if v != 0 and v != target]
    return target_mask, others


def _observed_obstacles(obs: dict, table_z: float, others: list[np.ndarray]) -> list:
    """Axis-aligned world boxes (down to the table) of the other objects' masks."""
    out = []
    for m in others:
        pts = observed_points_world(obs, m)
        if len(pts) < 10:
            continue
        lo, hi = pts.min(0), pts.max(0)
        lo[2] = min(lo[2], table_z + 0.001)
        out.append((np.eye(3), (lo + hi) / 2, np.maximum(hi - lo, 0.005)))
    return out


def _detector_for(masks: str, detector):
    """The detector a policy with mask source ``masks`` uses (None unless ``"detect"``)."""
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
    if masks != "detect":
        return None
    if detector is None:
        from ssp_pose.detect import Detector
        detector = Detector.from_checkpoint()
    return detector


class HeuristicPolicy:
    """No pose: top-down at the target's observed centroid, closing across its narrower
    horizontal principal axis, 2 cm below its highest observed point (not below the centroid).

    Args:
        masks: where the target's mask comes from (``MASK_SOURCES``, :func:`observed_masks`).
        detector: with ``masks="detect"``: a :class:`ssp_pose.detect.Detector` (default the shipped one).
    """

    def __init__(self, masks: str = "gt", detector=None):
        self.masks = masks
        self.detector = _detector_for(masks, detector)

    def reset(self, seed: int) -> None:
        """No randomness: nothing to re-seed."""

    def act(self, obs: dict, info: dict, target_mask: np.ndarray | None = None):
        if target_mask is None:
            target_mask, _ = observed_masks(obs, self.masks, self.detector)
        pts = observed_points_world(obs, target_mask)
        if len(pts) < 3:
            centre, closing = np.array([0.0, 0.0, 0.05]), np.array([0.0, 1.0, 0.0])
        else:
            centre = pts.mean(0)
            xy = pts[:, :2] - centre[:2]
            evals, evecs = np.linalg.eigh(xy.T @ xy)
            closing = np.array([evecs[0, 0], evecs[1, 0], 0.0])
            centre[2] = max(min(pts[:, 2].max() - 0.02, centre[2] + 0.03), info["table_top_z_m"] + 0.015)
        approach = np.array([0.0, 0.0, -1.0])
        x = np.cross(closing, approach)
        quat = matrix_to_quat(np.stack([x, closing, approach], axis=1))
        action = np.concatenate([np.clip(centre, WORKSPACE_LOW, WORKSPACE_HIGH), quat, [MAX_OPENING_M]]).astype(np.float32)
        return action, {"planner": "heuristic", "num_points": len(pts)}

    def close(self):
        pass


class SSPPosePolicy(_PlannerPolicy):
    """SSP-Pose estimates on the rendered frame (the environment's instance mask as the mask).

    An invalid estimate (too few mask pixels with depth) falls back to :class:`HeuristicPolicy`,
    reported as ``meta["planner"] == "no_estimate"``.

    Args:
        checkpoint: path of an ``ssp_pose`` checkpoint (``ssp_pose.Predictor.from_checkpoint``).
        predictor: an already built predictor instead of a checkpoint.
        device: torch device string.
        mug_frame: ``"body"`` if the estimator returns SPD's body-centred mug poses (the contract
            of ssp_pose's training data), ``"box"`` if box-centred.
        refine: ``"icp"`` (the default: on 144 fresh episodes it grasped 0.812 against the
            network alone's 0.778) or ``"none"``: the estimate refined on the target's depth points before
            planning, the Predictor's own stage (``ssp_pose.Predictor(..., refine="icp")``, the
            table plane from the depth image; needs ``mug_frame="body"``). A given ``predictor``
            that does not refine itself gets the same stage (``ssp_pose.infer.refine_predictions``).
        masks: where the masks come from (``MASK_SOURCES``, :func:`observed_masks`).
        rotation_search: the checkpoint's predictor searches the rotation of unsure estimates
            (``ssp_pose.search``; None: the Predictor's default, on with the pose head); with
            ``predictor``, set it on the predictor instead (an error here).
        resamples: the checkpoint's predictor averages this many point draws per instance
            (``ssp_pose.ensemble``); with ``predictor``, likewise set it on the predictor.
        detector: with ``masks="detect"``: a :class:`ssp_pose.detect.Detector` (default the
            shipped one). The meta then holds ``detection`` (:func:`detect_target`'s score and
            count); no detection of the category falls back to the heuristic ("no_detection").
    """

    def __init__(self, checkpoint: str | None = None, device: str = "cpu", mug_frame: str = "body",
                 planner: GraspPlanner | None = None, predictor=None, refine: str = "icp", masks: str = "gt",
                 rotation_search: bool | None = None, resamples: int = 1, detector=None):
        super().__init__(planner)
        self.masks = masks
        self.detector = _detector_for(masks, detector)
        if mug_frame not in ("body", "box"):
            raise ValueError(f"mug_frame must be 'body' or 'box', got {mug_frame!r}")
        if refine not in REFINE_MODES:
            raise ValueError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
        if refine == "icp" and mug_frame != "body":
            raise ValueError("refine='icp' fits the shipped prior, whose mugs are body-centred: it needs "
                             "mug_frame='body'")
        self.refine = refine
        self._prior = None
        if predictor is not None and (rotation_search is not None or resamples != 1):
            what = "rotation_search" if rotation_search is not None else "resamples"
            raise ValueError(f"{what}: applies to a checkpoint's predictor; with predictor=..., "
                             f"build it with ssp_pose.Predictor(..., {what}=...) instead")
        if predictor is None:
            if checkpoint is None:
                raise ValueError("SSPPosePolicy needs a checkpoint (or a predictor)")
            import ssp_pose

            predictor = ssp_pose.Predictor.from_checkpoint(checkpoint, device=device, refine=refine,
                                                           rotation_search=rotation_search, resamples=resamples)
        elif refine == "icp" and getattr(predictor, "refine", "none") != "icp":
            self._prior = load_prior()  # the policy refines the given predictor's results itself
        self.predictor = predictor  # anything with ssp_pose.Predictor's predict()
        self.mug_frame = mug_frame

    def act(self, obs: dict, info: dict):
        class_id = int(obs["target_class_id"])
        found = None
        if self.masks == "detect":
            mask, others, found = detect_target(obs, self.detector)
            # for the report only: how the chosen mask relates to the simulator's
            found.update(detection_outcome(obs, mask, {o["instance_id"]: o.get("class_id")
                                                       for o in info["objects"]}))
        else:
            mask, others = observed_masks(obs, self.masks)
        category = categories.get(class_id).name
        obstacles = _observed_obstacles(obs, info["table_top_z_m"], others)
        preds = self.predictor.predict(obs["rgb"], obs["depth_mm"], mask[None], np.array([class_id]), obs["K"]) \
            if mask.sum() >= 3 else []
        if not preds or not preds[0].get("valid", True) or not np.all(np.isfinite(preds[0]["R"])):
            # no estimate: fall back to the point-cloud heuristic, and say so
            action, meta = HeuristicPolicy().act(obs, info, target_mask=mask)
            meta["planner"] = "no_detection" if found is not None and not mask.any() else "no_estimate"
            if found is not None:
                meta["detection"] = found
            return action, meta
        if self._prior is not None:
            from ssp_pose.infer import refine_predictions

            preds = [{**preds[0], "class_id": class_id}]
            refine_predictions(preds, obs["depth_mm"], mask[None], obs["K"], self._prior)
        pred = preds[0]
        T = obs["camera_pose"]

        def to_world_box(R, t, size):  # camera -> world, and the planner's mug frame
            R = Rotation.from_matrix(T[:3, :3] @ np.asarray(R, dtype=np.float64)).as_matrix()
            t = T[:3, :3] @ np.asarray(t, dtype=np.float64) + T[:3, 3]
            size = np.asarray(size, dtype=np.float64)
            return mug_body_to_box(R, t, size) if category == "mug" and self.mug_frame == "body" else (R, t, size)

        R, t, size = to_world_box(pred["R"], pred["t"], pred["size"])
        initial = pred.get("refine", {}).get("initial")
        R_est, t_est, size_est = (R, t, size) if initial is None else \
            to_world_box(initial["R"], initial["t"], initial["size"])
        action, meta = self._plan(info, category, R, t, size, obstacles)
        meta["score"] = float(pred.get("score", 1.0))
        if found is not None:
            meta["detection"] = found
        meta["estimate_R"], meta["estimate_t"], meta["estimate_size"] = R_est, t_est, size_est
        if "refine" in pred:
            meta["refine"] = {k: v for k, v in pred["refine"].items() if k != "initial"}
        return action, meta


class _CameraEstimatePolicy(_PlannerPolicy):
    """Shared part of the policies planning on a camera-frame estimate of the target
    (:mod:`grasp_env.exchange`'s contract): the estimate goes to the world (mugs from SPD's body
    frame to the box), the other objects' observed boxes are the obstacles. When the estimate
    cannot be had (the estimator raised, no pose on file, an answer breaking the contract) the
    episode still runs: the point-cloud heuristic acts, ``meta["planner"]`` is
    ``"estimator_error"`` and ``meta["estimator_error"]`` says why."""

    def __init__(self, masks: str = "gt", planner: GraspPlanner | None = None):
        super().__init__(planner)
        if masks not in MASK_SOURCES:
            raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
        self.masks = masks
        self.seed = 0

    def reset(self, seed: int) -> None:
        self.seed = int(seed)

    def estimate(self, obs: dict, info: dict, mask: np.ndarray, category: str) -> dict:
        raise NotImplementedError

    def act(self, obs: dict, info: dict):
        from grasp_env.exchange import check_estimate

        mask, others = observed_masks(obs, self.masks)
        category = categories.get(int(obs["target_class_id"])).name
        try:
            R_c, t_c, size = check_estimate(self.estimate(obs, info, mask, category))
        except Exception as e:  # whatever the estimator raises is the episode's record, not a crash
            action, meta = HeuristicPolicy().act(obs, info, target_mask=mask)
            meta.update(planner="estimator_error", estimator_error=f"{type(e).__name__}: {e}"[:300])
            return action, meta
        T = obs["camera_pose"]
        R = Rotation.from_matrix(T[:3, :3] @ R_c).as_matrix()
        t = T[:3, :3] @ t_c + T[:3, 3]
        if category == "mug":
            R, t, size = mug_body_to_box(R, t, size)
        obstacles = _observed_obstacles(obs, info["table_top_z_m"], others)
        return self._plan(info, category, R, t, size, obstacles)


class EstimatorPolicy(_CameraEstimatePolicy):
    """Any pose estimator, live: ``estimator(rgb, depth_m, K, mask, category)`` returns the target's
    ``{"R", "t_m", "size_m"}`` in the camera frame (:mod:`grasp_env.exchange`).

    Args:
        estimator: the callable, or ``"MODULE:NAME"`` (:func:`grasp_env.exchange.load_estimator`).
        masks: where the target's mask comes from (``MASK_SOURCES``).
    """

    def __init__(self, estimator, masks: str = "gt", planner: GraspPlanner | None = None):
        super().__init__(masks, planner)
        if isinstance(estimator, str):
            from grasp_env.exchange import load_estimator

            estimator = load_estimator(estimator)
        if not callable(estimator):
            raise ValueError(f"estimator must be callable or MODULE:NAME, got {type(estimator).__name__}")
        self.estimator = estimator

    def estimate(self, obs, info, mask, category):
        depth_m = np.asarray(obs["depth_mm"], dtype=np.float32) / np.float32(1000.0)
        return self.estimator(obs["rgb"], depth_m, np.asarray(obs["K"], dtype=np.float64).copy(), mask, category)


class ReplayPolicy(_CameraEstimatePolicy):
    """Poses computed elsewhere, offline: each episode's target estimate is read from
    ``poses_dir`` (:func:`grasp_env.exchange.read_episode_pose`: ``poses.json`` or a NOCS / SPD
    results pickle of the episode's exported frame)."""

    def __init__(self, poses_dir: str, masks: str = "gt", planner: GraspPlanner | None = None):
        super().__init__(masks, planner)
        from pathlib import Path

        if not Path(poses_dir).is_dir():
            raise ValueError(f"--poses {poses_dir}: no such folder")
        self.poses_dir = poses_dir

    def estimate(self, obs, info, mask, category):
        from grasp_env.exchange import read_episode_pose

        return read_episode_pose(self.poses_dir, category, self.seed, int(obs["target_id"]),
                                 int(obs["target_class_id"]), mask)


POLICIES = ("gt", "ssp", "heuristic", "noisy", "estimator", "replay")


def make_policy(name: str, checkpoint: str | None = None, noise_rot_deg: float = 0.0, noise_trans_cm: float = 0.0,
                noise_size_frac: float = 0.0, seed: int = 0, device: str = "cpu", refine: str = "icp",
                masks: str = "gt", noise_axis: str = "random", rotation_search: bool | None = None,
                resamples: int = 1, estimator=None, poses: str | None = None):
    """A policy by name (``POLICIES``); ``masks`` applies to the vision policies (ssp, heuristic,
    estimator, replay), ``refine``, ``rotation_search`` and ``resamples`` to ssp, ``estimator`` (a
    callable or ``"MODULE:NAME"``) to estimator, ``poses`` (a folder) to replay."""
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
    if name == "gt":
        return GroundTruthPolicy()
    if name == "noisy":
        return NoisyPolicy(noise_rot_deg, noise_trans_cm, noise_size_frac, seed, axis=noise_axis)
    if name == "heuristic":
        return HeuristicPolicy(masks)
    if name == "ssp":
        if not checkpoint:
            raise ValueError("the ssp policy needs a checkpoint (--checkpoint)")
        return SSPPosePolicy(checkpoint, device=device, refine=refine, masks=masks, rotation_search=rotation_search,
                             resamples=resamples)
    if name == "estimator":
        if estimator is None:
            raise ValueError("the estimator policy needs an estimator (--estimator MODULE:NAME)")
        return EstimatorPolicy(estimator, masks=masks)
    if name == "replay":
        if not poses:
            raise ValueError("the replay policy needs a poses folder (--poses DIR)")
        return ReplayPolicy(poses, masks=masks)
    raise ValueError(f"unknown policy {name!r}: expected one of {POLICIES}")
