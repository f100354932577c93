#!/usr/bin/env python
"""Generate CAMERA25-style synthetic RGB-D scenes in the NOCS / SPD file layout.

    python scripts/generate_scenes.py --out DIR --num-scenes N --frames-per-scene F --seed S \
        --split {train,val,test} [--workers W] [--resume] [--ray ADDRESS] [--config FILE] \
        [--meshes DIR] [--mix procedural:P] [--preview N]

Same seed -> identical files. ``--resume`` completes a killed run (partial frames are removed and
redone, complete ones kept). ``--ray local`` starts a local Ray instance; ``--ray HOST:PORT`` joins
a cluster. ``--config`` is a YAML file with ``scene:`` and ``noise:`` sections (docs/simdata.md).
``--meshes DIR`` draws the objects from your own meshes, ``DIR/<category>/<name>.{obj,ply,glb,stl}``
with optional ``<name>.json`` sidecars (``simdata.meshes``); ``--mix procedural:0.5`` makes half the
objects procedural. Both override the config file's ``meshes`` / ``mix``. ``--preview N`` writes
``DIR/preview.png``, a contact sheet of the split's first N frames (colour, depth, mask, NOCS).

Bad input (a missing or unwritable --out, a bad config file, a bad meshes folder) ends with one
line ``error: ...`` naming the argument or file, exit status 2, and nothing written.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from simdata.generate import MAX_FRAMES_PER_SCENE, GenerateConfig, run
from simdata.utils.checks import check_integer
from simdata.utils.cli import OneLineParser, fail


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="dataset root folder")
    ap.add_argument("--num-scenes", type=int, required=True)
    ap.add_argument("--frames-per-scene", type=int, required=True, help=f"1..{MAX_FRAMES_PER_SCENE}")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--split", required=True, choices=["train", "val", "test"])
    ap.add_argument("--workers", type=int, default=1, help="local worker processes")
    ap.add_argument("--resume", action="store_true", help="complete an interrupted run")
    ap.add_argument("--ray", metavar="ADDRESS", default=None, help="run on Ray ('local' or HOST:PORT)")
    ap.add_argument("--config", default=None, help="YAML with 'scene' and 'noise' sections")
    ap.add_argument("--meshes", metavar="DIR", default=None,
                    help="folder of your own meshes: DIR/<category>/<name>.{obj,ply,glb,stl} (+ <name>.json)")
    ap.add_argument("--mix", metavar="procedural:P", default=None,
                    help="with --meshes: draw each object procedurally with probability P (default 0)")
    ap.add_argument("--preview", metavar="N", type=int, default=None,
                    help="write DIR/preview.png: colour, depth, mask and NOCS of the first N frames")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        if args.preview is not None:
            check_integer(args.preview, "--preview", 1)
        config = GenerateConfig.from_yaml(args.config) if args.config else GenerateConfig()
        overrides = {k: v for k, v in (("meshes", args.meshes), ("mix", args.mix)) if v is not None}
        if overrides:
            try:
                config.scene = dataclasses.replace(config.scene, **overrides)
            except ValueError as e:  # "meshes: ... is not a folder" -> "--meshes: ..."
                raise ValueError(f"--{e}") from None
        print("config:", json.dumps(config.to_dict(), sort_keys=True), flush=True)
        result = run(args.out, args.num_scenes, args.frames_per_scene, args.seed, args.split,
                     workers=args.workers, resume=args.resume, ray_address=args.ray, config=config,
                     progress=not args.quiet)
    except ValueError as e:
        return fail(e)  # one line, even for YAML errors
    except RuntimeError as e:  # a scene the config cannot make (no object settles, no camera sees one)
        return fail(f"{e}: the scene settings cannot make this scene (a table too small for the objects? a "
                    f"camera too far for the image?): change them in --config and write to a new --out "
                    f"(--resume keeps a run's config)")
    if args.preview is not None:
        from simdata.preview import write_preview

        result["preview"] = str(write_preview(args.out, args.split, args.preview))
    print(json.dumps(result, indent=1))
    print(f"wrote {result['frames']} frames ({result['models']} models) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
