"""Frames from a camera estimate to a robot: camera (OpenCV) -> world -> Panda base, and
NOCS -> object -> gripper.

All poses are (4, 4) rigid transforms ``T_a_b`` that map coordinates in frame b to frame a
(``p_a = T_a_b @ p_b``), metres:

* camera frame: OpenCV (x right, y down, z forward), the frame of an estimator's ``R, t``
  (``ssp_pose.Predictor``: ``p_cam = s R c + t``);
* world frame: the environment's (z up, table top z = 0); ``obs["camera_pose"]`` is
  ``T_world_cam``;
* base frame: the Panda's ``panda_link0`` frame, ``T_world_base`` from ``info["robot_base_position"]``
  (the base stands upright, yawed by ``base_yaw_rad`` about world z);
* object frame: the metric NOCS frame (box centred, y up): ``p_obj = s c`` for a NOCS coordinate
  c in [-0.5, 0.5]^3 and scale s (box diagonal); mugs from an SPD-trained estimator are
  body-centred and go through :func:`grasp_env.planner.mug_body_to_box` first;
* grasp frame: the Panda's link 11 (z = approach, y = closing axis), ``T_obj_grasp`` the grasp a
  planner template puts on the object, ``T_base_grasp`` the pose to command the arm with.

>>> T_world_obj = camera_to_world(T_cam_obj, obs["camera_pose"])           # doctest: +SKIP
>>> T_base_obj = world_to_base(T_world_obj, info["robot_base_position"])    # doctest: +SKIP
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _check_T(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} is not a rigid transform (rotation block not orthonormal or bottom row not 0 0 0 1)")
    return T


def rigid(R, t) -> np.ndarray:
    """(4, 4) transform of a rotation (3, 3) and translation (3,) (metres)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    T = _check_T(T, "T")
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def base_pose(robot_base_position, base_yaw_rad: float = 0.0) -> np.ndarray:
    """``T_world_base`` of the Panda: its link-0 frame at ``robot_base_position`` (3,), yawed about z."""
    pos = np.asarray(robot_base_position, dtype=np.float64).reshape(-1)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"robot_base_position must be three finite numbers, got {pos.tolist()}")
    return rigid(Rotation.from_euler("z", float(base_yaw_rad)).as_matrix(), pos)


def camera_to_world(T_cam_x, camera_pose) -> np.ndarray:
    """``T_world_x`` of a camera-frame pose ``T_cam_x`` (4, 4); ``camera_pose`` = ``T_world_cam``."""
    return _check_T(camera_pose, "camera_pose") @ _check_T(T_cam_x, "T_cam_x")


def world_to_base(T_world_x, robot_base_position, base_yaw_rad: float = 0.0) -> np.ndarray:
    """``T_base_x`` of a world-frame pose: what to send to the Panda's controller."""
    return invert(base_pose(robot_base_position, base_yaw_rad)) @ _check_T(T_world_x, "T_world_x")


def camera_to_base(T_cam_x, camera_pose, robot_base_position, base_yaw_rad: float = 0.0) -> np.ndarray:
    """``T_base_x`` of a camera-frame pose: camera (OpenCV) -> world -> robot base."""
    return world_to_base(camera_to_world(T_cam_x, camera_pose), robot_base_position, base_yaw_rad)


def world_to_camera_points(points_world, camera_pose) -> np.ndarray:
    """(N, 3) world points in the camera (OpenCV) frame."""
    T = invert(camera_pose)
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    return pts @ T[:3, :3].T + T[:3, 3]


def estimate_to_world(R_cam, t_cam, camera_pose) -> np.ndarray:
    """``T_world_obj`` of an estimator's camera-frame rotation (3, 3) and translation (3,) m.

    The rotation is re-orthonormalised (an estimator's R may be off by rounding)."""
    R = np.asarray(R_cam, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(np.asarray(t_cam, dtype=np.float64))):
        raise ValueError("R_cam and t_cam must be finite")
    return camera_to_world(rigid(Rotation.from_matrix(R).as_matrix(), t_cam), camera_pose)


def nocs_to_frame(nocs, scale_m: float, T_frame_obj) -> np.ndarray:
    """(N, 3) NOCS coordinates (in [-0.5, 0.5], box centred) -> points in the frame of ``T_frame_obj``
    (``p = T @ (s c)``: the NOCS -> object -> camera/world/base chain)."""
    c = np.asarray(nocs, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(scale_m) or scale_m <= 0:
        raise ValueError(f"scale_m must be a positive number, got {scale_m!r}")
    T = _check_T(T_frame_obj, "T_frame_obj")
    return (scale_m * c) @ T[:3, :3].T + T[:3, 3]


def grasp_to_base(grasp_position, grasp_quat, robot_base_position, base_yaw_rad: float = 0.0) -> np.ndarray:
    """``T_base_grasp`` of a world-frame grasp (link-11 position (3,), quaternion (x, y, z, w)), e.g.
    a :class:`grasp_env.planner.Grasp` or the first seven numbers of an environment action."""
    q = np.asarray(grasp_quat, dtype=np.float64).reshape(4)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
        raise ValueError(f"grasp_quat must be a finite non-zero quaternion, got {q.tolist()}")
    return world_to_base(rigid(Rotation.from_quat(q).as_matrix(), grasp_position), robot_base_position,
                         base_yaw_rad)


def object_to_grasp(T_world_obj, T_world_grasp) -> np.ndarray:
    """``T_obj_grasp``: where a world grasp sits on the object (the planner's template frame)."""
    return invert(T_world_obj) @ _check_T(T_world_grasp, "T_world_grasp")
