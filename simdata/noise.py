"""Depth-sensor noise and segmentation-boundary outliers for rendered (clean) depth maps.

The rendered depth of a synthetic frame is exact; a real RGB-D camera's is not. The model here
combines published components, each one switchable and configured in :class:`DepthNoiseConfig`:

* **axial noise** (Nguyen, Izadi & Lovell 2012, "Modeling Kinect sensor noise for improved 3D
  reconstruction and tracking", Eq. for sigma_z)::

      sigma_z(z, theta) = 0.0012 + 0.0019 (z - 0.4)^2  +  0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2   [m]

  z in metres, theta the angle between the surface normal and the viewing ray (the grazing term;
  Nguyen fit it for 10 deg < theta < 60 deg, so theta is clamped at ``theta_max_deg``);
* **lateral noise** (same paper): sigma_L = 0.8 + 0.035 theta / (pi/2 - theta) [px]. Implemented as
  each pixel reading the depth of a pixel displaced by (du, dv) ~ N(0, sigma_L^2) (nearest pixel, so
  no depths are invented here): silhouettes become ragged, slanted surfaces shift along the ray;
* **disparity quantisation** of a structured-light / stereo sensor: d = f b / z is measured in
  1/k pixel steps (simkinect, ankurhanda/simkinect: b = 0.075 m, k = 8), z_q = k f b / round(k d);
* **missing depth at grazing angles**: the dropout probability ramps linearly from 0 at
  ``grazing_start_deg`` to ``grazing_max_prob`` at ``grazing_full_deg``;
* **random holes**: irregular blobs (a thresholded, Gaussian-smoothed white-noise field) covering
  ``hole_fraction`` of the image (specular patches, IR interference, dark materials);
* **flying pixels** at depth discontinuities: pixels within ``flying_width_px`` of a jump larger
  than ``flying_min_jump_m`` take, with probability ``flying_prob``, a foreground/background mixture
  alpha z_fg + (1 - alpha) z_bg, alpha ~ U(0, 1) (z_fg / z_bg: the nearest / farthest valid depth in
  the pixel's neighbourhood);
* **range limits**: depths outside [min_depth_m, max_depth_m] read 0.

The incidence angle theta comes from :func:`estimate_normals` on the clean depth (the geometry the
sensor sees). Components are applied in sensor order: lateral resampling, flying pixels, axial
noise, quantisation, dropouts (grazing, holes), range limits. Each component draws from its own
child generator, so switching one off does not change the noise of the others.

"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from simdata.utils.checks import check_bool
from simdata.utils.config import bounded, check_bounds, from_dict
from scipy import ndimage

__all__ = [
    "DepthNoiseConfig",
    "estimate_normals",
    "incidence_angle",
    "axial_sigma_m",
    "lateral_sigma_px",
    "add_depth_noise",
]

_DEPTH_COMPONENTS = (
    "axial_noise",
    "lateral_jitter",
    "quantisation",
    "grazing_dropout",
    "holes",
    "flying_pixels",
    "range_limits",
)


def _from_dict(cls, values: dict):
    return from_dict(cls, values, cls.__name__)


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Depth-noise model parameters (metres, pixels, degrees). Validated on construction.

    Booleans switch the components; the default values are the published models'.
    """

    # --- switches
    axial_noise: bool = True
    lateral_jitter: bool = True
    quantisation: bool = True
    grazing_dropout: bool = True
    holes: bool = True
    flying_pixels: bool = True
    range_limits: bool = True
    # --- axial noise, Nguyen et al. 2012: base + quad (z - z0)^2 + angle / sqrt(z) th^2/(pi/2-th)^2
    axial_base_m: float = bounded(0.0012, lo=0.0)
    axial_quad_m: float = bounded(0.0019, lo=0.0)
    axial_z0_m: float = bounded(0.4)
    axial_angle_m: float = bounded(0.0001, lo=0.0)
    axial_scale: float = bounded(1.0, lo=0.0)  # multiplies sigma_z (a sensor noisier or cleaner than a Kinect)
    # clamp of theta in both angle terms (they diverge at 90 deg)
    theta_max_deg: float = bounded(80.0, lo=0.0, hi=90.0, hi_open=True)
    # --- lateral noise, Nguyen et al. 2012: sigma_L = base + angle * th / (pi/2 - th)  [px]
    lateral_base_px: float = bounded(0.8, lo=0.0)
    lateral_angle_px: float = bounded(0.035, lo=0.0)
    # --- disparity quantisation: d = f b / z in steps of 1 / subpixel px (simkinect)
    baseline_m: float = bounded(0.075, lo=0.0, lo_open=True)
    subpixel: int = bounded(8, lo=1, integer=True)
    # --- missing depth at grazing angles: probability ramps start -> full
    grazing_start_deg: float = bounded(70.0, lo=0.0, hi=90.0)
    grazing_full_deg: float = bounded(85.0, lo=0.0, hi=90.0)
    grazing_max_prob: float = bounded(1.0, lo=0.0, hi=1.0)
    # --- random holes: fraction of the image, blob size (Gaussian smoothing sigma of the field)
    hole_fraction: float = bounded(0.01, lo=0.0, hi=1.0, hi_open=True)
    hole_blob_sigma_px: float = bounded(3.0, lo=0.0, lo_open=True)
    # --- flying pixels at depth jumps
    flying_min_jump_m: float = bounded(0.04, lo=0.0, lo_open=True)
    flying_width_px: int = bounded(1, lo=1, integer=True)
    flying_prob: float = bounded(0.5, lo=0.0, hi=1.0)
    # --- range
    min_depth_m: float = bounded(0.2, lo=0.0)
    max_depth_m: float = bounded(5.0, lo=0.0, lo_open=True)

    def __post_init__(self):
        for name in _DEPTH_COMPONENTS:
            check_bool(getattr(self, name), name)
        check_bounds(self)
        if not self.grazing_start_deg < self.grazing_full_deg:
            raise ValueError(
                f"grazing_start_deg ({self.grazing_start_deg}) must be < grazing_full_deg ({self.grazing_full_deg})"
            )
        if not self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m ({self.min_depth_m}) must be < max_depth_m ({self.max_depth_m})")

    @classmethod
    def from_dict(cls, values: dict) -> "DepthNoiseConfig":
        """Build from a (YAML) dict; unknown keys raise ValueError naming them."""
        return _from_dict(cls, values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def only(cls, *components: str, **overrides) -> "DepthNoiseConfig":
        """A config with only the named components switched on (e.g. ``only("axial_noise")``)."""
        bad = sorted(set(components) - set(_DEPTH_COMPONENTS))
        if bad:
            raise ValueError(f"unknown component(s) {bad}; known: {list(_DEPTH_COMPONENTS)}")
        switches = {name: name in components for name in _DEPTH_COMPONENTS}
        switches.update(overrides)
        return cls(**switches)


def _check_depth_k(depth_m, K):
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth_m must be float metres, got dtype {depth.dtype} (convert mm with / 1000)")
    if not np.all(np.isfinite(depth)):
        raise ValueError("depth_m contains NaN or inf (use 0 for missing depth)")
    if np.any(depth < 0):
        raise ValueError("depth_m contains negative values (use 0 for missing depth)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must be a (3, 3) intrinsic matrix with fx, fy > 0, got {K!r}")
    return depth.astype(np.float64), K


def _one_sided_diff(z: np.ndarray, valid: np.ndarray, axis: int):
    """Per pixel, the forward or backward depth difference along ``axis``, whichever has the
    smaller |dz|, and the depth of the neighbour it was taken to.

    Taking the smoother side keeps normals correct up to a depth discontinuity instead of
    mixing foreground and background (a central difference would). Returns (dz, z_other, ok).
    """
    pad = [(0, 0), (0, 0)]
    pad[axis] = (1, 1)
    zp = np.pad(z, pad)  # zero = no depth beyond the border
    n = z.shape[axis]
    nxt = zp[(slice(None),) * axis + (slice(2, n + 2),)]
    prv = zp[(slice(None),) * axis + (slice(0, n),)]
    fwd, bwd = nxt - z, z - prv
    ok_f, ok_b = valid & (nxt > 0), valid & (prv > 0)
    use_fwd = np.where(ok_f, np.abs(fwd), np.inf) <= np.where(ok_b, np.abs(bwd), np.inf)
    return np.where(use_fwd, fwd, bwd), np.where(use_fwd, nxt, prv), ok_f | ok_b


def _normal_terms(depth: np.ndarray, K: np.ndarray):
    """Un-normalised normal n (three (H, W) components), n . ray, |ray| and has_normal.

    The back-projected point is P = z r with r = ((u - cx)/fx, (v - cy)/fy, 1). A one-sided
    difference of P along u is exactly dz_u r + (z_u' / fx) e_x (z_u' the neighbour's depth),
    along v dz_v r + (z_v' / fy) e_y, with r of the pixel itself. Their cross product, written
    out, is n = (-dz_u B, -A dz_v, dz_u B r_x + A dz_v r_y + A B) with A = z_u'/fx, B = z_v'/fy,
    and n . r = A B: the same normal as crossing the difference vectors of the (H, W, 3) point
    cloud, computed on (H, W) arrays only (several times faster).
    """
    h, w = depth.shape
    # float32 is ample for an incidence angle and halves the memory traffic of this hot path
    z = depth.astype(np.float32)
    valid = z > 0
    dz_u, z_u, ok_u = _one_sided_diff(z, valid, axis=1)
    dz_v, z_v, ok_v = _one_sided_diff(z, valid, axis=0)
    rx = ((np.arange(w) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    ry = ((np.arange(h) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    A = z_u / np.float32(K[0, 0])
    B = z_v / np.float32(K[1, 1])
    nx = -dz_u * B
    ny = -A * dz_v
    n_dot_r = A * B
    nz = -(nx * rx + ny * ry) + n_dot_r
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    ok = valid & ok_u & ok_v & (norm > 0)
    ray_len = np.sqrt(rx * rx + ry * ry + 1.0)
    return (nx, ny, nz), n_dot_r, norm, ray_len, ok


def _normals(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals (H, W, 3), has_normal (H, W)) of validated inputs."""
    (nx, ny, nz), n_dot_r, norm, _, ok = _normal_terms(depth, K)
    # unit length, zero where undefined, facing the camera (n . p < 0; p = z r with z > 0)
    scale = np.where(ok, np.where(n_dot_r > 0, -1.0, 1.0) / np.where(ok, norm, 1.0), 0.0)
    return np.stack([nx * scale, ny * scale, nz * scale], axis=-1), ok


def estimate_normals(depth_m, K) -> np.ndarray:
    """Surface normals of a depth map, camera frame (x right, y down, z forward).

    Args:
        depth_m: (H, W) float depth in metres, 0 = missing.
        K: (3, 3) intrinsics.

    Returns:
        (H, W, 3) float64 unit normals facing the camera (n . p < 0 for the pixel's point p);
        zero where the depth or both neighbours along an image axis are missing.
    """
    depth, K = _check_depth_k(depth_m, K)
    return _normals(depth, K)[0].astype(np.float64)


def incidence_angle(depth_m, K) -> np.ndarray:
    """(H, W) angle in radians between the surface normal and the viewing ray, in [0, pi/2].

    Pixels without a normal get pi/2 (treated as fully grazing).
    """
    depth, K = _check_depth_k(depth_m, K)
    return _incidence(depth, K)


def _incidence(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    _, n_dot_r, norm, ray_len, ok = _normal_terms(depth, K)
    cos = np.abs(n_dot_r) / np.where(ok, norm * ray_len, 1.0)
    return np.where(ok, np.arccos(np.clip(cos, 0.0, 1.0)), np.pi / 2)


def _angle_ratio(theta, config: DepthNoiseConfig):
    theta = np.asarray(theta)
    t = theta.dtype.type if theta.dtype.kind == "f" else np.float64  # float32 stays float32
    th = np.minimum(theta, t(np.radians(config.theta_max_deg)))
    return th / (t(np.pi / 2) - th)


def axial_sigma_m(z_m, theta_rad, config: DepthNoiseConfig | None = None) -> np.ndarray:
    """Nguyen et al.'s axial standard deviation sigma_z(z, theta) in metres (times axial_scale)."""
    config = config or DepthNoiseConfig()
    z = np.asarray(z_m, dtype=np.float64)
    ratio = _angle_ratio(np.asarray(theta_rad, dtype=np.float64), config)
    sigma = config.axial_base_m + config.axial_quad_m * (z - config.axial_z0_m) ** 2
    sigma = sigma + config.axial_angle_m / np.sqrt(np.maximum(z, 1e-6)) * ratio**2
    return config.axial_scale * sigma


def _axial_sigma(z: np.ndarray, theta: np.ndarray, config: DepthNoiseConfig) -> np.ndarray:
    """:func:`axial_sigma_m` in the dtype of ``z`` (float32 on the hot path)."""
    ratio = _angle_ratio(theta, config)
    sigma = config.axial_base_m + config.axial_quad_m * (z - np.float32(config.axial_z0_m)) ** 2
    sigma = sigma + config.axial_angle_m / np.sqrt(np.maximum(z, np.float32(1e-6))) * ratio**2
    return (config.axial_scale * sigma).astype(z.dtype, copy=False)


def lateral_sigma_px(theta_rad, config: DepthNoiseConfig | None = None) -> np.ndarray:
    """Nguyen et al.'s lateral standard deviation sigma_L(theta) in pixels."""
    config = config or DepthNoiseConfig()
    return config.lateral_base_px + config.lateral_angle_px * _angle_ratio(np.asarray(theta_rad, float), config)


def _lateral(z, theta, rng, config):
    h, w = z.shape
    sigma = (config.lateral_base_px + config.lateral_angle_px * _angle_ratio(theta, config)).astype(np.float32)
    su = np.clip(np.rint(rng.standard_normal((h, w), dtype=np.float32) * sigma + np.arange(w, dtype=np.float32)),
                 0, w - 1).astype(np.intp)
    sv = np.clip(np.rint(rng.standard_normal((h, w), dtype=np.float32) * sigma
                         + np.arange(h, dtype=np.float32)[:, None]), 0, h - 1).astype(np.intp)
    flat = sv * w + su  # one flat gather is cheaper than 2-D fancy indexing
    return z.ravel().take(flat), theta.ravel().take(flat)


def _jump_mask(z: np.ndarray, min_jump: float) -> np.ndarray:
    """Pixels with a 4-neighbour (both valid) whose depth differs by more than ``min_jump``."""
    valid = z > 0
    jump = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        big = (np.abs(z[tuple(a)] - z[tuple(b)]) > min_jump) & valid[tuple(a)] & valid[tuple(b)]
        jump[tuple(a)] |= big
        jump[tuple(b)] |= big
    return jump


def _flying(z, rng, config):
    valid = z > 0
    jump = _jump_mask(z, config.flying_min_jump_m)
    w = int(config.flying_width_px)
    near = ndimage.binary_dilation(jump, iterations=w - 1) if w > 1 else jump
    pick = near & valid & (rng.random(z.shape, dtype=np.float32) < config.flying_prob)
    alpha = rng.random(z.shape, dtype=np.float32)
    # nearest (foreground) and farthest (background) valid depth in the (2w+1)^2 window, borders
    # repeated, computed at the picked pixels only (a few percent of the image)
    vs, us = np.nonzero(pick)
    fg = np.pad(np.where(valid, z, np.inf), w, mode="edge")
    bg = np.pad(np.where(valid, z, -np.inf), w, mode="edge")
    offsets = np.arange(2 * w + 1)
    rows = (vs[:, None] + offsets)[:, :, None]
    cols = (us[:, None] + offsets)[:, None, :]
    window = (2 * w + 1) ** 2
    z_fg = fg[rows, cols].reshape(len(vs), window).min(axis=1)
    z_bg = bg[rows, cols].reshape(len(vs), window).max(axis=1)
    out = z.copy()
    out[vs, us] = alpha[vs, us] * z_fg + (1.0 - alpha[vs, us]) * z_bg
    return out


def _quantise(z, fx, config):
    fb = fx * config.baseline_m
    out = np.zeros_like(z)
    ok = z > 0
    steps = np.rint(fb / z[ok] * config.subpixel)  # disparity in 1/k px
    with np.errstate(divide="ignore"):
        out[ok] = np.where(steps > 0, fb * config.subpixel / steps, 0.0)
    return out


def _hole_mask(shape, rng, config):
    if config.hole_fraction <= 0:
        return np.zeros(shape, dtype=bool)
    field_ = ndimage.gaussian_filter(rng.standard_normal(shape, dtype=np.float32), config.hole_blob_sigma_px,
                                     mode="reflect")
    k = min(field_.size - 1, int(round((1.0 - config.hole_fraction) * (field_.size - 1))))
    return field_ > np.partition(field_.ravel(), k)[k]


def add_depth_noise(depth_m, K, rng: np.random.Generator, config: DepthNoiseConfig | None = None) -> np.ndarray:
    """A clean depth map as a structured-light / stereo RGB-D sensor would measure it.

    Args:
        depth_m: (H, W) float depth in metres, 0 = missing (not modified).
        K: (3, 3) intrinsics (fx is the disparity focal length).
        rng: numpy Generator; the same seed and config give the same output.
        config: :class:`DepthNoiseConfig` (default: all components, published parameters).

    Returns:
        (H, W) float32 depth in metres, 0 = missing.
    """
    config = config or DepthNoiseConfig()
    if not isinstance(config, DepthNoiseConfig):
        raise ValueError(f"config must be a DepthNoiseConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    z, K = _check_depth_k(depth_m, K)
    # float32 throughout: ample for depth noise (1e-7 m at 1 m), half the memory traffic of float64
    z = z.astype(np.float32)
    # One child stream per component: toggling one leaves the others' draws unchanged.
    streams = [np.random.default_rng(s) for s in rng.integers(0, 2**63 - 1, size=6)]
    needs_theta = config.axial_noise or config.lateral_jitter or config.grazing_dropout
    theta = _incidence(z, K).astype(np.float32) if needs_theta else None

    if config.lateral_jitter:
        z, theta = _lateral(z, theta, streams[0], config)
    if config.flying_pixels:
        z = _flying(z, streams[1], config)
    if config.axial_noise:
        valid = z > 0
        noisy = z + streams[2].standard_normal(z.shape, dtype=np.float32) * _axial_sigma(z, theta, config)
        # A Gaussian tail can cross zero near the camera; a sensor reports nothing there.
        z = np.where(valid & (noisy > 0), noisy, 0.0)
    if config.quantisation:
        z = _quantise(z, K[0, 0], config)
    if config.grazing_dropout:
        ramp = (np.degrees(theta) - config.grazing_start_deg) / (config.grazing_full_deg - config.grazing_start_deg)
        p_drop = np.clip(ramp, 0.0, 1.0) * config.grazing_max_prob
        z = np.where(streams[3].random(z.shape, dtype=np.float32) < p_drop, np.float32(0.0), z)
    if config.holes:
        z = np.where(_hole_mask(z.shape, streams[4], config), np.float32(0.0), z)
    if config.range_limits:
        z = np.where((z < config.min_depth_m) | (z > config.max_depth_m), np.float32(0.0), z)
    return z.astype(np.float32)
