"""Speed of ``grasp_env/CategoryGrasp-v0``: physics steps per second and gt-policy episodes per minute.

    python bench/env_speed.py [--episodes 4] [--categories can,mug] [--image-size 160x120]

Steps/s: ``stepSimulation`` calls per wall second in a settled episode's client (robot, table,
objects; gravity and contacts on). Episodes/min: reset (scene sampling, settling, rendering) +
planning + one grasp execution, with the ground-truth policy; the first episode of a category
(shape generation and convex decomposition) is timed separately as the cold start.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import pybullet as p  # noqa: E402

import grasp_env  # noqa: E402
from grasp_env.policies import GroundTruthPolicy  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--categories", default="can,mug")
    ap.add_argument("--image-size", default="160x120")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.image_size.split("x"))
    for cat in a.categories.split(","):
        env = gym.make(grasp_env.ENV_ID, categories=(cat,), num_objects=(1, 3), image_width=w, image_height=h)
        policy = GroundTruthPolicy()
        t0 = time.perf_counter()
        obs, info = env.reset(seed=0)
        cold = time.perf_counter() - t0
        client = env.unwrapped._client
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            p.stepSimulation(physicsClientId=client)
        steps_per_s = n / (time.perf_counter() - t0)
        times, successes = [], 0
        for i in range(a.episodes):
            t0 = time.perf_counter()
            obs, info = env.reset(seed=100 + i)
            action, _ = policy.act(obs, info)
            _, reward, _, _, info = env.step(action)
            times.append(time.perf_counter() - t0)
            successes += int(reward > 0)
        print(f"{cat:7s} sim {steps_per_s:8.0f} steps/s ({steps_per_s * env.unwrapped.dt:5.1f}x real time), "
              f"{60.0 / (sum(times) / len(times)):5.1f} episodes/min ({w}x{h}, gt policy, "
              f"{successes}/{a.episodes} succeeded), cold first reset {cold:.1f} s")
        policy.close()
        env.close()


if __name__ == "__main__":
    main()
