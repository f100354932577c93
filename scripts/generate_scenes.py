#!/usr/bin/env python
"""Generate CAMERA25-style synthetic RGB-D scenes in the NOCS / SPD file layout.

    python scripts/generate_scenes.py --out DIR --num-scenes N --frames-per-scene F --seed S \
        --split {train,val,test} [--workers W] [--resume] [--ray ADDRESS] [--config FILE]

Same seed -> identical files. ``--resume`` completes a killed run (partial frames are removed and
redone, complete ones kept). ``--ray local`` starts a local Ray instance; ``--ray HOST:PORT`` joins
a cluster. ``--config`` is a YAML file with ``scene:`` and ``noise:`` sections (see README).
"""
from __future__ import annotations

import argparse
import json
import sys

from simdata.generate import MAX_FRAMES_PER_SCENE, GenerateConfig, run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="dataset root folder")
    ap.add_argument("--num-scenes", type=int, required=True)
    ap.add_argument("--frames-per-scene", type=int, required=True, help=f"1..{MAX_FRAMES_PER_SCENE}")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--split", required=True, choices=["train", "val", "test"])
    ap.add_argument("--workers", type=int, default=1, help="local worker processes")
    ap.add_argument("--resume", action="store_true", help="complete an interrupted run")
    ap.add_argument("--ray", metavar="ADDRESS", default=None, help="run on Ray ('local' or HOST:PORT)")
    ap.add_argument("--config", default=None, help="YAML with 'scene' and 'noise' sections")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        config = GenerateConfig.from_yaml(args.config) if args.config else GenerateConfig()
        print("config:", json.dumps(config.to_dict(), sort_keys=True), flush=True)
        result = run(args.out, args.num_scenes, args.frames_per_scene, args.seed, args.split,
                     workers=args.workers, resume=args.resume, ray_address=args.ray, config=config,
                     progress=not args.quiet)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1))
    print(f"wrote {result['frames']} frames ({result['models']} models) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
