"""Speed of ``grasp_env/CategoryGrasp-v0``: physics steps per second and the gt policy's episode time.

    python bench/env_speed.py [--episodes 4] [--categories bottle,...] [--image-size 640x480]

Steps/s: ``stepSimulation`` calls per wall second in a settled episode's client (robot, table,
objects; gravity and contacts on). Episode time: reset (scene sampling, settling, target check,
rendering) + planning + one grasp execution, with the ground-truth policy, as
``scripts/rollout.py`` runs it (``grasp_env.benchmark.run_episode``); the first episode of a
category (shape generation and convex decomposition) is timed separately as the cold start.
The median over every category is the figure the benchmark's target (<= 1.0 s) is about.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pybullet as p  # noqa: E402

import grasp_env  # noqa: E402
from grasp_env.benchmark import run_episode  # noqa: E402
from grasp_env.policies import GroundTruthPolicy  # noqa: E402
from simdata import categories  # noqa: E402
from simdata.utils.cli import OneLineParser, image_size  # noqa: E402


def main(argv=None):
    ap = OneLineParser(description=__doc__.split("\n\n")[0], error_prefix="env_speed.py: ")
    ap.add_argument("--episodes", type=int, default=4, help="timed episodes per category (>= 1)")
    ap.add_argument("--categories", default=",".join(categories.NAMES))
    ap.add_argument("--image-size", type=image_size, default="640x480", help="WxH")
    ap.add_argument("--seed", type=int, default=100, help=">= 1 (the cold start uses SEED - 1)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {a.episodes}")
    if a.seed < 1:
        ap.error(f"--seed must be >= 1, got {a.seed}")
    w, h = a.image_size
    try:
        cats = [categories.get(c).name for c in a.categories.split(",") if c]
    except ValueError as e:
        ap.error(f"--categories: {e}")
    all_times = []
    for cat in cats:
        # as `scripts/rollout.py --failure-images 0` runs the gt policy: no visual meshes (render_mode
        # None, which pybullet would never free), a planner built for this environment
        env = gym.make(grasp_env.ENV_ID, categories=(cat,), num_objects=(1, 3), image_width=w, image_height=h)
        policy = GroundTruthPolicy()
        t0 = time.perf_counter()
        run_episode(env, policy, cat, a.seed - 1)
        cold = time.perf_counter() - t0
        client = env.unwrapped.physics_client
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            p.stepSimulation(physicsClientId=client)
        steps_per_s = n / (time.perf_counter() - t0)
        recs = [run_episode(env, policy, cat, a.seed + i) for i in range(a.episodes)]
        times = [r["wall_s"] for r in recs]
        all_times += times
        print(f"{cat:7s} sim {steps_per_s:8.0f} steps/s ({steps_per_s * env.unwrapped.dt:5.1f}x real time), "
              f"median episode {np.median(times):5.2f} s ({w}x{h}, gt policy, "
              f"{sum(r['success'] for r in recs)}/{a.episodes} succeeded), cold first episode {cold:.1f} s")
        env.close()
        policy.close()
    print(f"median gt episode time over {len(all_times)} episodes: {np.median(all_times):.2f} s (target <= 1.0 s)")


if __name__ == "__main__":
    main()
