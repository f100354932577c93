"""Many episodes in one environment leave nothing behind in pybullet (bodies, collision shapes)."""
import gymnasium as gym

import grasp_env
from grasp_env import benchmark
from grasp_env.policies import GroundTruthPolicy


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
