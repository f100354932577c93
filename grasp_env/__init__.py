"""Grasping environment: a Franka Panda grasping simdata objects from estimated poses."""
