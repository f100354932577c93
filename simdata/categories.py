"""The NOCS category table: the single source of truth for ids, names, symmetry and sizes.

Every module (shapes, renderer, dataset, network, evaluation, grasp environment) imports this
table instead of repeating it. Values follow docs/CONVENTIONS.md ("Categories"):

* ids 1..6 in NOCS order (0 is background / distractor, never evaluated);
* ShapeNet synsets as used by CAMERA25's ``obj_models/{subset}/{synset}/{model_id}``;
* symmetry: ``rotational`` (continuous about y), ``reflection`` (z -> -z), ``none``, and the mug,
  which is ``reflection`` when its handle is visible and ``rotational`` when it is not;
* mean sizes (x, y, z) in metres, REAL275 training set.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SYMMETRY_TYPES = ("none", "rotational", "reflection")

#: Symmetry mirror map of SSP-Pose Eq. 5, as a per-axis sign in the canonical frame.
MIRROR_SIGNS: dict[str, tuple[float, float, float]] = {
    "none": (1.0, 1.0, 1.0),
    "rotational": (-1.0, 1.0, -1.0),
    "reflection": (1.0, 1.0, -1.0),
}


@dataclass(frozen=True)
class Category:
    """One NOCS category.

    ``symmetry`` is the category's own symmetry; for the mug it is ``"mug"`` and the per-frame
    type comes from :func:`symmetry_type` with the frame's handle visibility.
    ``diag_range_m`` bounds the metric bounding-box diagonal of generated instances.
    """

    class_id: int
    name: str
    synset: str
    symmetry: str
    mean_size_m: tuple[float, float, float]
    diag_range_m: tuple[float, float]

    @property
    def mean_diag_m(self) -> float:
        return float(np.linalg.norm(self.mean_size_m))


CATEGORIES: tuple[Category, ...] = (
    Category(1, "bottle", "02876657", "rotational", (0.087, 0.220, 0.089), (0.12, 0.40)),
    Category(2, "bowl", "02880940", "rotational", (0.165, 0.080, 0.165), (0.12, 0.40)),
    Category(3, "camera", "02942699", "none", (0.088, 0.128, 0.156), (0.12, 0.34)),
    Category(4, "can", "02946921", "rotational", (0.068, 0.146, 0.072), (0.10, 0.28)),
    Category(5, "laptop", "03642806", "reflection", (0.346, 0.200, 0.335), (0.33, 0.72)),
    Category(6, "mug", "03797390", "mug", (0.146, 0.083, 0.114), (0.12, 0.30)),
)

NAMES: tuple[str, ...] = tuple(c.name for c in CATEGORIES)
BY_NAME: dict[str, Category] = {c.name: c for c in CATEGORIES}
BY_ID: dict[int, Category] = {c.class_id: c for c in CATEGORIES}
NUM_CATEGORIES = len(CATEGORIES)
BACKGROUND_ID = 0

#: (6, 3) mean sizes in metres, row i = class id i + 1.
MEAN_SIZES_M = np.array([c.mean_size_m for c in CATEGORIES], dtype=np.float64)


def get(category: str | int) -> Category:
    """Look a category up by name (``"mug"``) or class id (``6``); ``ValueError`` otherwise."""
    if isinstance(category, (int, np.integer)) and not isinstance(category, bool):
        if int(category) in BY_ID:
            return BY_ID[int(category)]
        raise ValueError(f"unknown class id {category!r}: expected one of {sorted(BY_ID)}")
    if isinstance(category, str) and category in BY_NAME:
        return BY_NAME[category]
    raise ValueError(f"unknown category {category!r}: expected one of {list(NAMES)}")


def symmetry_type(category: str | int, handle_visible: bool = True) -> str:
    """Per-frame symmetry type: ``"none"``, ``"rotational"`` or ``"reflection"``.

    A mug is reflection-symmetric when its handle is visible and rotational when it is not
    (NOCS evaluation's ``handle_visibility`` rule).
    """
    cat = get(category)
    if cat.symmetry == "mug":
        return "reflection" if handle_visible else "rotational"
    return cat.symmetry


def is_y_symmetric(category: str | int, handle_visible: bool = True) -> bool:
    """Whether only the y axis of the rotation is defined (rotational symmetry about y)."""
    return symmetry_type(category, handle_visible) == "rotational"


def mirror(points: np.ndarray, sym_type: str) -> np.ndarray:
    """Apply the symmetry mirror map F_mir (SSP-Pose Eq. 5) to (..., 3) canonical-frame points."""
    if sym_type not in MIRROR_SIGNS:
        raise ValueError(f"unknown symmetry type {sym_type!r}: expected one of {SYMMETRY_TYPES}")
    return np.asarray(points) * np.asarray(MIRROR_SIGNS[sym_type], dtype=np.float64)
