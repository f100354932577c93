"""Frames to a robot (grasp_env.frames): a perfect camera-frame estimate sent through camera ->
world -> base lands on the object as pybullet has it, within a millimetre."""
import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

import grasp_env
from grasp_env import frames
from simdata.camera import backproject, project


def _link_frame_of_base(body, client):
    """World pose of a body's base link frame from pybullet alone (its inertial frame and the
    local inertial offset), independent of the environment's bookkeeping."""
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    info = p.getDynamicsInfo(body, -1, physicsClientId=client)
    T_world_com = frames.rigid(Rotation.from_quat(quat).as_matrix(), pos)
    T_link_com = frames.rigid(Rotation.from_quat(info[4]).as_matrix(), info[3])
    return T_world_com @ frames.invert(T_link_com)


@pytest.mark.parametrize("category", ["camera", "mug"])
def test_perfect_estimate_lands_on_the_object(category):
    e = gym.make(grasp_env.ENV_ID, categories=(category,), image_width=160, image_height=120, shadows=False,
                 depth_noise=False)  # exact depth: the points lie on the mesh
    try:
        obs, info = e.reset(seed=3)
        u = e.unwrapped
        client = u.physics_client
        tgt = next(o for o in info["objects"] if o["instance_id"] == info["target_id"])
        T_world_obj_pb = _link_frame_of_base(u.body_of(info["target_id"]), client)
        # a perfect estimator's answer in the camera (OpenCV) frame
        T_cam_obj = frames.invert(obs["camera_pose"]) @ T_world_obj_pb
        # ... agrees with the image: the target's depth points lie on the mesh under that pose,
        # and the mesh projects (OpenCV intrinsics) onto the target's pixels
        shape = u.scene.objects[[o.instance_id for o in u.scene.objects].index(info["target_id"])].shape
        verts_cam = frames.nocs_to_frame(shape.mesh.vertices, shape.scale_m, T_cam_obj)
        uv = np.round(project(verts_cam, obs["K"])).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
        mask = obs["mask"] == info["target_id"]
        assert inside.any() and mask[uv[inside, 1], uv[inside, 0]].mean() > 0.6
        pts_cam = backproject(obs["depth_mm"] / 1000.0, obs["K"], mask=mask)
        import trimesh

        mesh = trimesh.Trimesh(verts_cam, shape.mesh.faces, process=False)
        dist = np.abs(trimesh.proximity.signed_distance(mesh, pts_cam[::5]))
        assert np.median(dist) < 0.002
        # camera -> world: the pose pybullet holds, within a millimetre
        T_world = frames.estimate_to_world(T_cam_obj[:3, :3], T_cam_obj[:3, 3], obs["camera_pose"])
        assert np.linalg.norm(T_world[:3, 3] - T_world_obj_pb[:3, 3]) < 1e-3
        assert np.allclose(T_world[:3, :3], T_world_obj_pb[:3, :3], atol=1e-6)
        assert np.allclose(T_world, tgt["pose_world"], atol=1e-6)  # the env reports the same pose
        # NOCS -> world: the mesh's corner points where pybullet has them
        c = shape.mesh.vertices[:50]
        assert np.abs(frames.nocs_to_frame(c, shape.scale_m, T_world) -
                      frames.nocs_to_frame(c, shape.scale_m, T_world_obj_pb)).max() < 1e-3
        # world -> robot base: the pose relative to the Panda's link-0 frame as pybullet has it
        T_world_base_pb = _link_frame_of_base(u.robot.body, client)
        T_base_obj = frames.camera_to_base(T_cam_obj, obs["camera_pose"], info["robot_base_position"])
        expected = frames.invert(T_world_base_pb) @ T_world_obj_pb
        assert np.linalg.norm(T_base_obj[:3, 3] - expected[:3, 3]) < 1e-3
        assert np.allclose(T_base_obj[:3, :3], expected[:3, :3], atol=1e-6)
    finally:
        e.close()


def test_grasp_in_the_base_frame_matches_forward_kinematics():
    """The hand's pose in the base frame from grasp_to_base equals pybullet's link-11 pose
    relative to link 0 (the robot's own kinematic chain)."""
    e = gym.make(grasp_env.ENV_ID, categories=("can",), image_width=160, image_height=120, shadows=False)
    try:
        _, info = e.reset(seed=0)
        u = e.unwrapped
        pos, quat = u.robot.grasp_pose()
        T_base_grasp = frames.grasp_to_base(pos, quat, info["robot_base_position"])
        T_world_base = _link_frame_of_base(u.robot.body, u.physics_client)
        expected = frames.invert(T_world_base) @ frames.rigid(Rotation.from_quat(quat).as_matrix(), pos)
        assert np.allclose(T_base_grasp, expected, atol=1e-6)
        # the chain back: object -> grasp -> world
        T_obj = np.asarray(next(o for o in info["objects"] if o["instance_id"] == info["target_id"])["pose_world"])
        T_obj_grasp = frames.object_to_grasp(T_obj, frames.rigid(Rotation.from_quat(quat).as_matrix(), pos))
        assert np.allclose(T_obj @ T_obj_grasp, frames.rigid(Rotation.from_quat(quat).as_matrix(), pos), atol=1e-9)
    finally:
        e.close()


def test_bad_transforms():
    with pytest.raises(ValueError, match="camera_pose"):
        frames.camera_to_world(np.eye(4), np.ones((4, 4)))
    with pytest.raises(ValueError, match="T_cam_x"):
        frames.camera_to_world(np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="robot_base_position"):
        frames.base_pose([0, np.nan, 0])
    with pytest.raises(ValueError, match="grasp_quat"):
        frames.grasp_to_base([0, 0, 0], [0, 0, 0, 0], [0, 0, 0])
