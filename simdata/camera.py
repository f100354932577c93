"""Pinhole camera model of the NOCS data: intrinsics, back-projection, camera poses.

Conventions (docs/CONVENTIONS.md, "Camera"):

* camera frame x right, y down, z forward (OpenCV); metres;
* pixel (u, v) = (column, row), pixel centres at integer coordinates, so a 640 x 480 image has its
  centre at (319.5, 239.5) (CAMERA25's cx, cy);
* a camera pose is a (4, 4) rigid transform from the OpenCV camera frame to the world frame
  (``p_world = T @ p_cam``). OpenGL renderers look down -z with y up; :func:`opencv_to_opengl` is
  the one place that converts.
"""
from __future__ import annotations

import numpy as np

from simdata.utils.checks import check_array, check_number, check_shape

WIDTH, HEIGHT = 640, 480

#: CAMERA25 (synthetic) intrinsics, 640 x 480.
CAMERA25_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
#: REAL275 intrinsics, 640 x 480.
REAL275_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
CAMERA25_K.setflags(write=False)
REAL275_K.setflags(write=False)

#: Right-multiplying a camera-to-world pose by this flips the camera's y and z axes:
#: OpenCV (x right, y down, z forward) <-> OpenGL (x right, y up, looking down -z).
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


#: The largest focal length or principal-point coordinate (pixels) :func:`check_intrinsics` takes:
#: beyond it projections overflow the image arithmetic (OpenCV's int coordinates) long before any
#: camera is that narrow.
MAX_INTRINSIC_PX = 1e6


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` as a (3, 3) float64 array; ``ValueError`` if it is not a pinhole matrix."""
    K = check_array(K, name, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name} must have positive focal lengths, got {K.tolist()}")
    if K[0, 1] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise ValueError(f"{name} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if max(K[0, 0], K[1, 1], abs(K[0, 2]), abs(K[1, 2])) > MAX_INTRINSIC_PX:
        raise ValueError(f"{name}: fx, fy, cx, cy must be at most {MAX_INTRINSIC_PX:g} pixels (a real camera's "
                         f"are thousands at most), got {K[0, 0]:g}, {K[1, 1]:g}, {K[0, 2]:g}, {K[1, 2]:g}")
    return K


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics of the same camera with the image resized by (sx, sy).

    Pixel centres sit at integer coordinates, so the principal point maps as
    ``c' = (c + 0.5) * s - 0.5`` (640 -> 160: 319.5 -> 79.5, the new image centre).
    """
    K = check_intrinsics(K)
    sy = sx if sy is None else sy
    sx = check_number(sx, "sx", 0.0, lo_open=True)
    sy = check_number(sy, "sy", 0.0, lo_open=True)
    out = K.copy()
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def backproject_pixels(us, vs, zs, K: np.ndarray) -> np.ndarray:
    """Back-project pixels to camera-frame points.

    Args:
        us, vs: (N,) pixel column / row coordinates (integer = pixel centre).
        zs: (N,) z-depth in metres.
        K: (3, 3) intrinsics.

    Returns:
        (N, 3) float64 points, OpenCV camera frame: x = (u - cx) z / fx, y = (v - cy) z / fy.
    """
    K = check_intrinsics(K)
    us, vs, zs = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (us, vs, zs))
    if not (len(us) == len(vs) == len(zs)):
        raise ValueError(f"us, vs, zs must have equal lengths, got {len(us)}, {len(vs)}, {len(zs)}")
    x = (us - K[0, 2]) * zs / K[0, 0]
    y = (vs - K[1, 2]) * zs / K[1, 1]
    return np.stack([x, y, zs], axis=1)


def observed_pixels(depth_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Flat (row-major) indices of the mask's pixels with depth > 0: (M,) int64."""
    return np.flatnonzero(mask & (depth_mm > 0))


def sample_points(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, n_points: int,
                  rng: np.random.Generator, pixels: np.ndarray | None = None, origin=(0, 0),
                  dtype=np.float32, return_pixels: bool = False):
    """The observed points of one instance: the one sampling rule of training and inference.

    ``ssp_pose.data.dataset.PoseDataset`` (training) and ``ssp_pose.infer.Predictor`` (inference) both
    draw through this function, so a network sees the same kind of cloud in both.

    Args:
        depth_mm: (H, W) depth in mm (0 = none); mask: (H, W) bool instance mask. Both may be a
            window of the image whose top-left pixel is ``origin`` = (x0, y0): the draw is the
            same as on the whole image (row-major order is kept inside a window).
        K: (3, 3) intrinsics of the whole image. n_points: points to draw. rng: the only randomness.
        pixels: :func:`observed_pixels` of (depth_mm, mask) when already computed.
        dtype: of the returned points. return_pixels: also return the drawn (rows, cols) in the
            window's coordinates.
    Returns:
        (n_points, 3) camera-frame points in metres (and ``(rows, cols)``): the candidate pixels
        are the mask's pixels with depth in row-major order; ``rng.choice(M, n_points,
        replace=M < n_points)`` picks them, so the same generator state gives the same points.
    Raises ValueError when the mask has no pixel with depth.
    """
    cand = observed_pixels(depth_mm, mask) if pixels is None else pixels
    if cand.size == 0:
        raise ValueError("mask: no pixel of the mask has depth > 0")
    choose = cand[rng.choice(cand.size, n_points, replace=cand.size < n_points)]
    rows, cols = np.unravel_index(choose, mask.shape)
    x0, y0 = origin
    pts = backproject_pixels(cols + x0, rows + y0, depth_mm[rows, cols] / 1000.0, K).astype(dtype)
    return (pts, rows, cols) if return_pixels else pts


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth image.

    Args:
        depth_m: (H, W) z-depth in metres; 0 (or non-finite) = no measurement.
        K: (3, 3) intrinsics.
        mask: optional (H, W) bool; only these pixels are used.

    Returns:
        (N, 3) float64 camera-frame points of the valid pixels, in row-major pixel order.
    """
    depth_m = check_array(depth_m, "depth_m", ("H", "W"), finite=False)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if mask is not None:
        valid &= check_shape(np.asarray(mask, dtype=bool), "mask", depth_m.shape)
    vs, us = np.nonzero(valid)
    return backproject_pixels(us, vs, depth_m[vs, us], K)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project (N, 3) camera-frame points (z > 0) to (N, 2) pixel coordinates (u, v)."""
    K = check_intrinsics(K)
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = pts[:, 2]
    return np.stack([K[0, 0] * pts[:, 0] / z + K[0, 2], K[1, 1] * pts[:, 1] / z + K[1, 2]], axis=1)


def opencv_to_opengl(T_cam_to_world: np.ndarray) -> np.ndarray:
    """Convert a camera-to-world pose between the OpenCV and OpenGL camera conventions.

    The conversion is its own inverse (it flips the camera's y and z axes), so the same call maps
    an OpenGL pose back to OpenCV.
    """
    return check_array(T_cam_to_world, "T_cam_to_world", (4, 4), finite=False) @ _FLIP_YZ


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll_rad: float = 0.0) -> np.ndarray:
    """OpenCV camera-to-world pose of a camera at ``eye`` looking at ``target``.

    Args:
        eye, target: (3,) world positions (m).
        up: (3,) world direction that appears up in the image (image -y); default world +z.
        roll_rad: rotation of the camera about its viewing axis; the camera's x axis turns
            towards its y axis by this angle (the image content turns counter-clockwise).

    Returns:
        (4, 4) float64 pose with z = viewing direction, x = image right, y = image down.
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    z = target - eye
    norm = np.linalg.norm(z)
    if not norm > 0:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform (rotation + translation)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
