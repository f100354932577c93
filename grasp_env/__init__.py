"""Grasping environment: a Franka Panda grasping simdata objects from estimated poses.

``gymnasium.make("grasp_env/CategoryGrasp-v0", categories=("can",), ...)`` builds a
:class:`grasp_env.env.CategoryGraspEnv` (the task), whose actions :mod:`grasp_env.execution` runs;
:mod:`grasp_env.planner` turns a category-level pose (R, t, size) into a grasp action,
:mod:`grasp_env.policies` wraps it into policies, :mod:`grasp_env.exchange` plugs in any estimator
(live or from files) and :mod:`grasp_env.benchmark` runs the episodes.
"""
import gymnasium as gym

ENV_ID = "grasp_env/CategoryGrasp-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="grasp_env.env:CategoryGraspEnv")
