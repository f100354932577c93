"""Soak of ``grasp_env/CategoryGrasp-v0``: many episodes in one environment instance with ``reset``.

    python bench/env_soak.py [--episodes 500] [--category can] [--image-size 160x120] [--render-mode none]

The environment is made with ``render_mode="rgb_array"`` (visual meshes in pybullet, as a user who
watches has them; ``--render-mode none`` without) and each episode's last view is rendered. Prints the process's resident memory after the warm-up episodes and at the end (target: growth
< 50 MB over 500 episodes) and, for every pybullet client (the environment's, its target check's,
the gt policy's planner), the most bodies and the highest collision-shape id seen (bounded: no
body or shape left behind), and the bodies the environment held beyond its table, robot and
objects (target: 0). ``grasp_env.benchmark.soak`` does the work.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402

import grasp_env  # noqa: E402
from grasp_env.benchmark import soak  # noqa: E402
from grasp_env.policies import GroundTruthPolicy  # noqa: E402
from simdata.utils.cli import OneLineParser, image_size  # noqa: E402


def main(argv=None):
    ap = OneLineParser(description=__doc__.split("\n\n")[0], error_prefix="env_soak.py: ")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--category", default="can")
    ap.add_argument("--image-size", type=image_size, default="160x120", help="WxH")
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--render-mode", default="rgb_array", choices=["rgb_array", "none"],
                    help="the environment's render_mode (default rgb_array: visual meshes made every episode)")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.warmup < 0:
        ap.error(f"--episodes must be >= 1 and --warmup >= 0, got {a.episodes} and {a.warmup}")
    w, h = a.image_size
    env = gym.make(grasp_env.ENV_ID, categories=(a.category,), num_objects=(1, 3), image_width=w, image_height=h,
                   render_mode=None if a.render_mode == "none" else a.render_mode)
    policy = GroundTruthPolicy()
    try:
        report = soak(env, policy, a.episodes, a.seed, warmup=a.warmup, log=print)
    finally:
        policy.close()
        env.close()
    print(json.dumps(report, indent=1))
    print(f"RSS growth after warm-up: {report['rss_growth_mb']:.1f} MB over {a.episodes} episodes (target < 50 MB, render_mode {a.render_mode}); "
          f"bodies beyond the scene: {report['env_bodies_beyond_scene']}")


if __name__ == "__main__":
    main()
