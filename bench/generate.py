#!/usr/bin/env python
"""Scene-generation speed: frames per second for full 640x480 output, one worker and two, with the
time breakdown (physics, render, noise, encoding + writing), summed over workers.

    python bench/generate.py [--scenes 4] [--frames 5] [--shadows]

Shapes are generated (and their convex pieces built) once per worker process and cached, as in a
real run; the first scenes of a run pay for that, so use several scenes.
"""
from __future__ import annotations

import argparse
import tempfile

from simdata.generate import GenerateConfig, run


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--shadows", action="store_true", help="render shadow maps (off by default)")
    args = ap.parse_args()
    config = GenerateConfig.from_dict({"scene": {"shadows": args.shadows}})
    print(f"{args.scenes} scenes x {args.frames} frames, 640x480, shadows={'on' if args.shadows else 'off'}")
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            r = run(d, args.scenes, args.frames, seed=0, split="train", workers=workers, config=config, progress=False)
        b = r["breakdown_s"]
        total = sum(b.values()) or 1.0
        parts = ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in b.items())
        print(f"workers={workers}: {r['frames_written']} frames in {r['wall_s']:.1f} s = {r['fps']:.2f} frames/s; {parts}")


if __name__ == "__main__":
    main()
