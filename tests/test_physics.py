"""simdata.physics.PhysicsWorld: bodies from shapes, pose read-out in the NOCS frame, settling,
contacts, an existing client, and the hemisphere camera sampler."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from simdata import shapes
from simdata.physics import MAX_COMPOUND_CHILDREN, PhysicsWorld, mass_properties, sample_hemisphere_pose


@pytest.fixture(scope="module")
def can():
    return shapes.generate("can", 1, "train")


def _upright(yaw_deg: float = 0.0) -> Rotation:
    return Rotation.from_euler("z", yaw_deg, degrees=True) * Rotation.from_euler("x", 90, degrees=True)


def test_pose_round_trips_through_the_inertial_frame(can):
    """object_pose returns the NOCS frame handed to add_shape, not pybullet's COM frame."""
    rot = Rotation.from_euler("xyz", [20, -35, 70], degrees=True)
    with PhysicsWorld(gravity=(0, 0, 0)) as world:
        body = world.add_shape(can, rot, [0.1, -0.2, 0.3])
        T = world.object_pose(body)
        np.testing.assert_allclose(T[:3, :3], rot.as_matrix(), atol=1e-6)
        np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3], atol=1e-6)
        # pybullet's base position is the centre of mass: the NOCS-frame COM mapped by the pose
        _, com, _ = mass_properties(can)
        pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=world.client)
        np.testing.assert_allclose(pos, T[:3, :3] @ com + T[:3, 3], atol=1e-6)
        # set_object_pose is the inverse of object_pose
        goal = np.eye(4)
        goal[:3, :3] = Rotation.from_euler("y", 40, degrees=True).as_matrix()
        goal[:3, 3] = [0.0, 0.5, 0.2]
        world.set_object_pose(body, goal)
        np.testing.assert_allclose(world.object_pose(body), goal, atol=1e-6)
        # the render mesh in the world is the NOCS mesh through that pose
        v = world.world_vertices(body)
        np.testing.assert_allclose(v, can.mesh.vertices * can.scale_m @ goal[:3, :3].T + goal[:3, 3], atol=1e-9)


def test_a_can_settles_upright_on_the_table(can):
    with PhysicsWorld() as world:
        table = world.add_table((1.0, 1.0), 0.04, top_z_m=0.0, friction=0.6, restitution=0.1)
        lowest = (_upright().apply(can.mesh.vertices * can.scale_m))[:, 2].min()
        body = world.add_shape(can, _upright(30), [0.05, 0.0, -lowest + 0.02])
        t = world.settle(0.3, 2.0)
        assert 0.3 <= t < 2.0 and world.at_rest(body)
        T = world.object_pose(body)
        assert T[2, 1] > np.cos(np.deg2rad(2))  # NOCS y still along world z
        # resting on the table: within Bullet's collision margin of the top face
        assert abs(world.world_vertices(body)[:, 2].min()) < 0.004
        assert world.in_contact(body, table, 0.004)
        assert world.min_distance(body, table, 0.01) > -0.002


def test_penetration_is_negative_distance_and_remove_forgets_the_body(can):
    with PhysicsWorld(gravity=(0, 0, 0)) as world:
        a = world.add_shape(can, _upright(), [0.0, 0.0, 0.1])
        b = world.add_shape(can, _upright(), [0.01, 0.0, 0.1])  # 1 cm apart: overlapping
        c = world.add_shape(can, _upright(), [1.0, 0.0, 0.1])
        assert world.min_distance(a, b) < -0.01
        assert world.min_distance(a, c, 0.05) == 0.05 and not world.in_contact(a, c)
        world.remove(b)
        assert set(world.shapes) == {a, c}
        with pytest.raises(KeyError):
            world.object_pose(b)


def test_mass_override_scales_the_inertia_and_many_pieces_are_kept():
    bowl = shapes.generate("bowl", 0)
    assert len(bowl.collision_parts) > MAX_COMPOUND_CHILDREN
    with PhysicsWorld(gravity=(0, 0, 0)) as world:
        body = world.add_shape(bowl, Rotation.identity(), [0, 0, 0.5], mass=0.7)
        info = p.getDynamicsInfo(body, -1, physicsClientId=world.client)
        assert info[0] == pytest.approx(0.7)
        m, _, inertia = mass_properties(bowl)
        np.testing.assert_allclose(sorted(info[2]), sorted(np.linalg.eigvalsh(inertia) * 0.7 / m), rtol=1e-5)
        links = range(-1, p.getNumJoints(body, physicsClientId=world.client))
        kept = sum(len(p.getCollisionShapeData(body, k, physicsClientId=world.client)) for k in links)
        assert kept == len(bowl.collision_parts)


def test_an_existing_client_is_reset_not_disconnected(can):
    cid = p.connect(p.DIRECT)
    try:
        world = PhysicsWorld(client=cid, time_step=1 / 120, deterministic_overlapping_pairs=True)
        world.add_table((2.0, 2.0), 0.1, rgba=(0.5, 0.5, 0.5, 1.0))
        world.add_shape(can, _upright(), [0, 0, 0.2], visual=True)
        assert p.getNumBodies(physicsClientId=cid) == 2
        world.reset()
        assert p.getNumBodies(physicsClientId=cid) == 0 and not world.shapes
        body = world.add_shape(can, _upright(), [0, 0, 0.2])  # piece files are reused after reset
        assert world.object_pose(body)[2, 3] == pytest.approx(0.2, abs=1e-6)
        world.close()
        assert p.isConnected(physicsClientId=cid)
    finally:
        p.disconnect(cid)


def test_runs_are_reproducible(can):
    def run_once():
        with PhysicsWorld() as world:
            world.add_table((1.0, 1.0), 0.04)
            body = world.add_shape(can, Rotation.from_euler("xy", [70, 20], degrees=True), [0, 0, 0.15])
            world.settle(0.5, 1.0)
            return world.object_pose(body)

    np.testing.assert_array_equal(run_once(), run_once())


def test_hemisphere_pose_looks_at_the_centre_from_the_sampled_range():
    rng = np.random.default_rng(0)
    centre = np.array([0.1, 0.2, 0.05])
    for _ in range(50):
        T = sample_hemisphere_pose(rng, centre, (0.5, 1.0), (20.0, 60.0), azimuth_deg=(90.0, 180.0))
        eye = T[:3, 3]
        d = eye - centre
        dist = np.linalg.norm(d)
        assert 0.5 <= dist <= 1.0
        elevation = np.degrees(np.arcsin(d[2] / dist))
        azimuth = np.degrees(np.arctan2(d[1], d[0]))
        assert 20.0 - 1e-9 <= elevation <= 60.0 + 1e-9 and 90.0 - 1e-9 <= azimuth <= 180.0 + 1e-9
        np.testing.assert_allclose(T[:3, 2], -d / dist, atol=1e-12)  # optical axis onto the centre
        assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0  # image down points down in the world (no roll)
    # jitter and roll: the optical axis passes within the jitter radius of the centre
    for _ in range(50):
        T = sample_hemisphere_pose(rng, centre, (0.5, 1.0), (20.0, 60.0), lookat_jitter_m=0.05, roll_deg=10.0)
        eye, z = T[:3, 3], T[:3, 2]
        miss = np.linalg.norm(np.cross(centre - eye, z))
        assert miss <= 0.05 + 1e-9
