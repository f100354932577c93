"""How far an object is toppled: the tilt of its up axis (ground-truth NOCS y) from its frame's
support normal, estimated from the frame's objects (most stand upright). ``scripts/pose_by_tilt.py``
splits evaluation results into upright and toppled objects with it.
"""
from __future__ import annotations

import numpy as np


def support_tilts(ups: np.ndarray) -> np.ndarray:
    """Degrees between each of one frame's (n, 3) unit object up axes (ground-truth NOCS y) and the
    frame's support normal, estimated as their normalised median (most objects stand upright; use
    it on frames with several objects). Returns (n,), the arccos clipped to [-1, 1]."""
    ups = np.asarray(ups, dtype=np.float64)
    normal = np.median(ups, axis=0)
    normal /= np.linalg.norm(normal)
    return np.degrees(np.arccos(np.clip(ups @ normal, -1.0, 1.0)))


#: Degrees of tilt from the support normal above which an object counts as toppled (the default of
#: ``scripts/pose_by_tilt.py --tilt-deg``).
TOPPLED_DEG = 20.0
#: The fewest objects of a frame whose median up axis is taken as its support normal (the default of
#: :func:`frame_tilts`, ``ssp_pose.train.topple_weights`` and ``pose_by_tilt.py --min-objects``).
SUPPORT_MIN_OBJECTS = 3


def frame_tilts(frames: np.ndarray, ups: np.ndarray, min_objects: int = SUPPORT_MIN_OBJECTS) -> np.ndarray:
    """:func:`support_tilts` of many frames' objects at once: (n,) degrees for the (n,) frame
    indices and (n, 3) unit up axes; NaN for the objects of a frame with fewer than
    ``min_objects`` objects (too few for the median to find the support; NaN compares False
    with any threshold)."""
    frames, ups = np.asarray(frames), np.asarray(ups, dtype=np.float64)
    out = np.full(len(frames), np.nan)
    order = np.argsort(frames, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(frames[order]) != 0])
    for members in np.split(order, starts[1:]):
        if members.size >= min_objects:
            out[members] = support_tilts(ups[members])
    return out
