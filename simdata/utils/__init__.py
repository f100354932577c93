"""Public, dependency-free utilities every package imports (atomic writers, config loading, checks, safe pickles).

Nothing here imports cv2, torch, pybullet or another module of this project, so any package can use it.
"""
