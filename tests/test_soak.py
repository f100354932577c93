"""Many episodes in one environment leave nothing behind in pybullet (bodies, collision shapes)."""
import os

import gymnasium as gym
import numpy as np

import grasp_env
from grasp_env import benchmark
from grasp_env.policies import GroundTruthPolicy
from simdata import shapes
from simdata.physics import PhysicsWorld, visual_mesh_args


def test_episodes_leave_no_pybullet_bodies_or_shapes_behind():
    env = gym.make(grasp_env.ENV_ID, categories=("can",), num_objects=(2, 3), image_width=64, image_height=48,
                   shadows=False)
    policy = GroundTruthPolicy()
    try:
        benchmark.run_episode(env, policy, "can", 9)
        policy.planner.max_scratch_shapes = 8  # rebuild the scratch world often
        env.unwrapped.target_planner.max_scratch_shapes = 8
        report = benchmark.soak(env, policy, episodes=6, seed=10, warmup=2)
    finally:
        policy.close()
        env.close()
    assert report["episodes"] == 6
    # the environment holds its table, robot and objects and nothing else after every episode
    assert report["env_bodies_beyond_scene"] == 0
    # the planners' scratch worlds: the robot, the table, at most a target and two obstacle boxes;
    # collision shapes bounded by the rebuild limit (+ robot's, table's and the census probe)
    for name in ("env_target_check", "policy_planner"):
        bodies, shape_id = report["max_bodies_and_shape_id"][name]
        assert bodies <= 5 and shape_id <= 8 + 3 + 20, report


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_visual_meshes_do_not_grow_memory_over_resets():
    """pybullet keeps the vertex lists a visual shape is made from: the world builds them once per
    mesh (and one visual shape per mesh and reset), so resets with visual bodies stay flat. The
    uncached build grew ~0.6 MB a reset here (three cans)."""
    shape = shapes.generate("can", seed=0, split="test")
    again = shapes.generate("can", seed=0, split="test")  # the same mesh, another object
    assert visual_mesh_args(shape) is visual_mesh_args(again)
    with PhysicsWorld() as world:
        for i in range(70):
            world.reset()
            bodies = [world.add_shape(s, np.eye(3), [0.2 * k, 0.0, 0.1], visual=True)
                      for k, s in enumerate((shape, again, shape))]
            if i == 9:
                before = _rss_mb()
        # one visual shape for the three bodies, and it is drawn
        assert len({world.p.getVisualShapeData(b, physicsClientId=world.client)[0][1] for b in bodies}) == 1
    assert (_rss_mb() - before) / 60 < 0.1, f"{_rss_mb() - before:.1f} MB over 60 resets"


def test_rendering_episodes_keep_memory_flat():
    """The soak with render_mode="rgb_array" (visual meshes made every episode) at a CI count:
    the growth per episode after the warm-up stays far below the ~1.2 MB of the uncached build (three
    cans an episode; measured 0.2 MB with the cache, in this file's order)."""
    env = gym.make(grasp_env.ENV_ID, categories=("can",), num_objects=(3, 3), image_width=64, image_height=48,
                   shadows=False, render_mode="rgb_array", render_width=64, render_height=48)
    try:
        for i in range(30):
            env.reset(seed=i)
            assert env.render().shape == (48, 64, 3)
            if i == 7:
                before = _rss_mb()
    finally:
        env.close()
    assert (_rss_mb() - before) / 22 < 0.4, f"{_rss_mb() - before:.1f} MB over 22 episodes"
