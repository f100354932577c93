"""Detector-like degradation of perfect instance masks, for training and evaluation.

:func:`perturb_mask` turns a perfect instance mask into a detector-like one (Mask R-CNN's 28 x 28
mask head, dilated into the background, eroded, shifted) so that back-projected points include
table and background, as in the real pipeline.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from simdata.utils.config import bounded, check_bounds, from_dict

__all__ = ["MaskPerturbConfig", "perturb_mask"]


@dataclass(frozen=True)
class MaskPerturbConfig:
    """How a perfect instance mask is degraded into a detector-like one.

    Each step happens with its probability (0 switches it off), in this order:

    * ``lowres``: the mask is resampled through a ``lowres_size`` x ``lowres_size`` grid over its
      box and pasted back with bilinear interpolation and a threshold drawn from
      ``lowres_threshold`` (Mask R-CNN's 28 x 28 mask head): corners round off, thin parts
      (handles) thin out or vanish, the boundary moves by up to a box-size / 28;
    * ``dilate``: grown into the background by a radius drawn from ``dilate_radius_px``; the local
      radius varies smoothly along the boundary (``boundary_irregularity`` in [0, 1]: 0 = uniform,
      1 = from 0 to the full radius), so the leak is irregular, never beyond the drawn radius;
    * ``erode``: shrunk likewise by a radius from ``erode_radius_px`` (never to nothing);
    * ``shift``: translated by integer pixels, each axis uniform in [-max_shift_px, max_shift_px].
    """

    lowres_prob: float = bounded(0.5, lo=0.0, hi=1.0)
    lowres_size: int = bounded(28, lo=2, integer=True)
    lowres_threshold: tuple[float, float] = bounded((0.4, 0.6), lo=0.0, hi=1.0, pair=True)
    dilate_prob: float = bounded(0.5, lo=0.0, hi=1.0)
    dilate_radius_px: tuple[float, float] = bounded((2.0, 8.0), lo=0.0, pair=True)
    erode_prob: float = bounded(0.2, lo=0.0, hi=1.0)
    erode_radius_px: tuple[float, float] = bounded((1.0, 3.0), lo=0.0, pair=True)
    boundary_irregularity: float = bounded(0.7, lo=0.0, hi=1.0)
    boundary_noise_sigma_px: float = bounded(6.0, lo=0.0, lo_open=True)
    shift_prob: float = bounded(0.3, lo=0.0, hi=1.0)
    max_shift_px: int = bounded(3, lo=0, integer=True)

    def __post_init__(self):
        check_bounds(self)
        if not (0.0 < self.lowres_threshold[0] and self.lowres_threshold[1] < 1.0):
            raise ValueError(f"lowres_threshold must lie strictly inside (0, 1), got {self.lowres_threshold!r}")

    @classmethod
    def from_dict(cls, values: dict) -> "MaskPerturbConfig":
        """Build from a (YAML) dict; unknown keys raise ValueError naming them."""
        return from_dict(cls, values, cls.__name__)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _smooth_unit_field(shape, rng, sigma):
    """A smooth random field rescaled to [0, 1] (the boundary irregularity)."""
    f = ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="reflect")
    lo, hi = f.min(), f.max()
    return (f - lo) / (hi - lo) if hi > lo else np.zeros(shape)


def _lowres(mask, rng, config):
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    y1, y2 = max(ys.min() - 1, 0), min(ys.max() + 2, h)
    x1, x2 = max(xs.min() - 1, 0), min(xs.max() + 2, w)
    crop = mask[y1:y2, x1:x2].astype(np.float32)
    s = int(config.lowres_size)
    small = cv2.resize(crop, (s, s), interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (x2 - x1, y2 - y1), interpolation=cv2.INTER_LINEAR)
    thr = rng.uniform(*config.lowres_threshold)
    out = np.zeros_like(mask)
    out[y1:y2, x1:x2] = back > thr
    return out if out.any() else mask


def perturb_mask(mask, rng: np.random.Generator, config: MaskPerturbConfig | None = None) -> np.ndarray:
    """A detector-like version of a perfect instance mask.

    Args:
        mask: (H, W) bool (or 0/1 integer) instance mask.
        rng: numpy Generator (the only randomness).
        config: :class:`MaskPerturbConfig` (default: typical Mask R-CNN errors).

    Returns:
        (H, W) bool mask; an empty input returns an empty mask.
    """
    config = config or MaskPerturbConfig()
    if not isinstance(config, MaskPerturbConfig):
        raise ValueError(f"config must be a MaskPerturbConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.integer) or not np.isin(m, (0, 1)).all():
            raise ValueError(f"mask must be bool or 0/1 integers, got dtype {m.dtype}")
        m = m.astype(bool)
    out = m.copy()
    if not out.any():
        return out
    # Fixed number of draws per step whatever is enabled, for reproducible ablations.
    u = rng.random(4)
    streams = [np.random.default_rng(s) for s in rng.integers(0, 2**63 - 1, size=4)]

    if u[0] < config.lowres_prob:
        out = _lowres(out, streams[0], config)
    if u[1] < config.dilate_prob:
        radius = streams[1].uniform(*config.dilate_radius_px)
        local = radius * (1.0 - config.boundary_irregularity
                          * _smooth_unit_field(out.shape, streams[1], config.boundary_noise_sigma_px))
        dist_out = ndimage.distance_transform_edt(~out)
        out = out | (dist_out <= local)
    if u[2] < config.erode_prob:
        radius = streams[2].uniform(*config.erode_radius_px)
        local = radius * (1.0 - config.boundary_irregularity
                          * _smooth_unit_field(out.shape, streams[2], config.boundary_noise_sigma_px))
        dist_in = ndimage.distance_transform_edt(out)
        eroded = out & (dist_in > local)
        if eroded.any():
            out = eroded
    if u[3] < config.shift_prob and config.max_shift_px > 0:
        dy, dx = streams[3].integers(-config.max_shift_px, config.max_shift_px + 1, size=2)
        shifted = np.zeros_like(out)
        h, w = out.shape
        shifted[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
            out[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
        if shifted.any():
            out = shifted
    return out
