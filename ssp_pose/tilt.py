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
#: ``pose_by_tilt.py --min-objects``).
SUPPORT_MIN_OBJECTS = 3
