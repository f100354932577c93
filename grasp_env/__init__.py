"""Grasping environment: a Franka Panda grasping simdata objects from estimated poses.

``gymnasium.make("grasp_env/CategoryGrasp-v0", categories=("can",), ...)`` builds a
:class:`grasp_env.env.CategoryGraspEnv`; :mod:`grasp_env.planner` turns a category-level pose
(R, t, size) into a grasp action and :mod:`grasp_env.policies` wraps it into policies.
"""
import gymnasium as gym

ENV_ID = "grasp_env/CategoryGrasp-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="grasp_env.env:CategoryGraspEnv")
